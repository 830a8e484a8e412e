"""Which floating-point precision the networks compute in, for rendering and for training.

On CPUs with native bfloat16 (AVX512-BF16 / AMX) oneDNN runs bf16 convolutions and matrix products
about 2x faster than float32. Two uses:
- rendering (`TriPlaneGenerator.set_precision`): bf16 activations in the super-resolution and the top
  synthesis blocks, everything else float32;
- training (`training_autocast`): torch.autocast over the forward pass (convolutions and linear layers
  in bf16, weights, gradients and optimiser state in float32), with the ray marching kept in float32
  (rendering/renderer.py) so opacity and depth are not rounded.
"""

from __future__ import annotations

import contextlib

import torch

from ..errors import NFEError
from .config import PRECISIONS


def resolve_precision(precision: str, device: torch.device | str) -> str:
    """ "auto": bf16 on CPUs with native bf16 (image PSNR against fp32: 49.8 dB ffhq512, 51.0 dB tiny;
    docs/benchmarks.md), else fp32."""
    device = torch.device(device)
    if precision == "auto":
        native = (
            device.type == "cpu"
            and torch.backends.mkldnn.is_available()
            and torch.ops.mkldnn._is_mkldnn_bf16_supported()
        )
        return "bf16" if native else "fp32"
    if precision not in PRECISIONS:
        raise NFEError(f"unknown precision {precision!r}; accepted: {', '.join(PRECISIONS)}")
    return precision


def training_autocast(device: torch.device | str, precision: str) -> contextlib.AbstractContextManager:
    """The context a training step's forward pass runs in (the backward follows the forward's dtypes)."""
    device = torch.device(device)
    if resolve_precision(precision, device) == "fp32":
        return contextlib.nullcontext()
    return torch.autocast(device.type, dtype=torch.bfloat16)


def full_precision(device: torch.device | str) -> contextlib.AbstractContextManager:
    """Float32 inside an autocast region (for numerics that bf16 would round away)."""
    return torch.autocast(torch.device(device).type, enabled=False)
