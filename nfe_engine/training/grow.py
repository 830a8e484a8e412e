"""A trained generator with finer tri-planes: new synthesis blocks that start as an upsampling of its planes.

The planes' resolution bounds the detail a field can hold (the tiny preset's 64² planes give a head
about 16 texels across, an eye two). Growing keeps every trained layer and adds StyleGAN2 blocks up
to the new resolution; their ToRGB starts at zero, so the grown generator's planes are exactly its
own planes upsampled (the skip architecture's [1, 3, 3, 1] filter) and training starts where the
smaller model stood, as progressive growing does.
"""

from __future__ import annotations

import dataclasses

import torch

from ..errors import NFEError
from ..model.generator import TriPlaneGenerator


def grow_planes(G: TriPlaneGenerator, resolution: int) -> TriPlaneGenerator:
    """A copy of G whose planes are (N, 3, 32, resolution, resolution); `resolution` a power of two
    above G's. Its images and fields equal G's up to the upsampling of the planes."""
    old = G.cfg.synthesis.resolution
    if resolution <= old or resolution & (resolution - 1):
        raise NFEError(f"planes can grow from {old} to a larger power of two, not to {resolution}")
    cfg = dataclasses.replace(G.cfg, synthesis=dataclasses.replace(G.cfg.synthesis, resolution=resolution))
    grown = TriPlaneGenerator(cfg)
    state = grown.state_dict()
    kept = {k: v for k, v in G.state_dict().items() if k in state and state[k].shape == v.shape}
    missing = [k for k in G.state_dict() if k not in kept]
    if missing:
        raise NFEError(f"cannot grow this generator: {len(missing)} of its weights have no place, e.g. {missing[0]}")
    grown.load_state_dict(kept, strict=False)
    with torch.no_grad():
        for res in grown.backbone.synthesis.block_resolutions:
            if res > old:
                torgb = getattr(grown.backbone.synthesis, f"b{res}").torgb
                torgb.weight.zero_()
                torgb.bias.zero_()
    return grown
