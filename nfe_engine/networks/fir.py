"""FIR resampling (StyleGAN2's upfirdn2d): zero-insertion up-sampling, padding, FIR filter, down-sampling.

`upfirdn2d_reference` is the plain formulation (one depthwise 2-D convolution); `upfirdn2d` is the
fast path used at run time: the separable [1,3,3,1] filter applied as two 1-D depthwise convolutions.
Tests hold the two equal.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def setup_filter(taps: list[float]) -> torch.Tensor:
    """The normalised 2-D filter outer(taps, taps) / sum, shape (len, len), as EG3D stores it."""
    f = torch.as_tensor(taps, dtype=torch.float32)
    f = torch.outer(f, f)
    return f / f.sum()


def _zero_insert_and_pad(x: torch.Tensor, up: int, padding: tuple[int, int, int, int]) -> torch.Tensor:
    n, c, h, w = x.shape
    if up > 1:
        x = x.reshape(n, c, h, 1, w, 1)
        x = F.pad(x, [0, up - 1, 0, 0, 0, up - 1])
        x = x.reshape(n, c, h * up, w * up)
    px0, px1, py0, py1 = padding
    x = F.pad(x, [max(px0, 0), max(px1, 0), max(py0, 0), max(py1, 0)])
    return x[:, :, max(-py0, 0) : x.shape[2] - max(-py1, 0), max(-px0, 0) : x.shape[3] - max(-px1, 0)]


def upfirdn2d_reference(
    x: torch.Tensor, f: torch.Tensor, up: int = 1, down: int = 1, padding=(0, 0, 0, 0), gain: float = 1.0
) -> torch.Tensor:
    """Reference FIR resampling. x: (N, C, H, W); f: (fh, fw) non-flipped filter; padding (x0, x1, y0, y1)."""
    c = x.shape[1]
    x = _zero_insert_and_pad(x, up, padding)
    f = (f * gain).to(x.dtype).flip([0, 1])
    x = F.conv2d(x, f[None, None].repeat(c, 1, 1, 1), groups=c)
    return x[:, :, ::down, ::down]


def separable_taps(f: torch.Tensor) -> torch.Tensor | None:
    """The 1-D taps t with f == outer(t, t), or None when f is not such a symmetric rank-1 filter."""
    t = f.sum(dim=1)
    t = t / t.sum().sqrt()
    if torch.allclose(torch.outer(t, t), f, atol=1e-7):
        return t
    return None


def upfirdn2d(
    x: torch.Tensor,
    f: torch.Tensor,
    up: int = 1,
    down: int = 1,
    padding=(0, 0, 0, 0),
    gain: float = 1.0,
    bias: torch.Tensor | None = None,
) -> torch.Tensor:
    """Fast FIR resampling with the same arguments and result as `upfirdn2d_reference` (plus an optional
    per-channel `bias` (C,) added to the result, for free inside the last convolution)."""
    t = separable_taps(f)
    if t is None:
        y = upfirdn2d_reference(x, f, up, down, padding, gain)
        return y if bias is None else y + bias.reshape(1, -1, 1, 1)
    c = x.shape[1]
    px0, px1, py0, py1 = padding
    symmetric = up == 1 and px0 == px1 == py0 == py1 >= 0
    if not symmetric:
        x = _zero_insert_and_pad(x, up, padding)
    p = px0 if symmetric else 0
    t = (t * gain**0.5).to(x.dtype).flip([0])
    k = len(t)
    x = F.conv2d(x, t.reshape(1, 1, 1, k).expand(c, 1, 1, k), padding=(0, p), groups=c)
    b = None if bias is None or down > 1 else bias.to(x.dtype)
    x = F.conv2d(x, t.reshape(1, 1, k, 1).expand(c, 1, k, 1), bias=b, padding=(p, 0), groups=c)
    x = x[:, :, ::down, ::down]
    return x if bias is None or down == 1 else x + bias.reshape(1, -1, 1, 1)


def upsample2d(x: torch.Tensor, f: torch.Tensor, up: int = 2) -> torch.Tensor:
    """FIR up-sampling by `up` keeping the image centred: (N, C, H, W) -> (N, C, H*up, W*up)."""
    fw = f.shape[-1]
    p0, p1 = (fw + up - 1) // 2, (fw - up) // 2
    return upfirdn2d(x, f, up=up, padding=(p0, p1, p0, p1), gain=up * up)
