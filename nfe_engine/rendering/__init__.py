"""Rendering: rays from cameras, stratified + importance sampling, MipRayMarcher2 compositing (volume rendering),
and a batched triangle rasteriser for the synthetic world and mesh previews."""
