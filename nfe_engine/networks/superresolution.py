"""EG3D's SuperresolutionHybrid8XDC: two synthesis blocks, each x2, from the neural feature image to RGB.

The 32-channel feature image (its first 3 channels are the raw RGB) is resized to `input_resolution`
(bilinear, antialiased) when neural rendering ran at another resolution; every block takes the last w.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from ..model.config import PLANE_CHANNELS, SuperresolutionConfig
from .layers import SynthesisBlock

# input pixels a window's output (`Superresolution.forward(window=...)`) may differ from the whole image's within,
# near a window edge inside the image: the reach of the two blocks' convolutions and up-sampling filters
WINDOW_MARGIN = 4
UPSCALE = 4  # output pixels a side per input pixel: two blocks, each x2


class Superresolution(nn.Module):
    def __init__(self, cfg: SuperresolutionConfig, w_dim: int):
        super().__init__()
        self.cfg = cfg
        c0, c1 = cfg.block_channels
        r = cfg.input_resolution
        self.block0 = SynthesisBlock(PLANE_CHANNELS, c0, w_dim, 2 * r, 3, conv_clamp=cfg.conv_clamp)
        self.block1 = SynthesisBlock(c0, c1, w_dim, 4 * r, 3, conv_clamp=cfg.conv_clamp)

    def forward(
        self, feature_image: torch.Tensor, ws: torch.Tensor, reference: bool = False, window: tuple | None = None
    ) -> torch.Tensor:
        """feature_image: (N, 32, r, r) with RGB in [-1, 1] in channels 0..2; ws: (N, num_ws, w_dim)
        -> (N, 3, 4R, 4R). `window` (top, bottom, left, right) in pixels of the resized input: only that part
        is upsampled -> (N, 3, 4 (bottom - top), 4 (right - left)), equal to the whole image's there but within
        `WINDOW_MARGIN` input pixels of a window edge that is not the image's (every layer is local)."""
        x = feature_image
        size = self.cfg.input_resolution
        if x.shape[-1] != size:
            resize = dict(size=(size, size), mode="bilinear", align_corners=False, antialias=self.cfg.antialias)
            x = F.interpolate(x, **resize)
        if window is not None:
            top, bottom, left, right = window
            x = x[:, :, top:bottom, left:right]
        rgb = x[:, :3]
        ws = ws[:, -1:].expand(-1, 3, -1)
        noise = self.cfg.noise_mode
        x, rgb = self.block0(x, rgb, ws, noise, reference)
        _, rgb = self.block1(x, rgb, ws, noise, reference)
        return rgb
