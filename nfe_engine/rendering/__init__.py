"""Volume rendering: rays from cameras, stratified + importance sampling, MipRayMarcher2 compositing."""
