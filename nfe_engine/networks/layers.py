"""StyleGAN2 layers as EG3D defines them: equalised-lr FC, modulated convolution, synthesis layer/block.

Attribute names (`affine`, `weight`, `bias`, `noise_const`, `noise_strength`, `resample_filter`,
`const`, `conv0`, `conv1`, `torgb`) are EG3D's, so its state dicts load key for key.

Two formulations of the modulated convolution are kept: `modulated_conv2d_reference` is StyleGAN2's
fused form (per-sample weights, grouped convolution); `modulated_conv2d` scales activations instead
(style before, demodulation after a plain convolution), which oneDNN runs much faster on the CPU.
They are equal up to float rounding; tests hold them so.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from .fir import setup_filter, upfirdn2d, upfirdn2d_reference

LRELU_GAIN = math.sqrt(2.0)
NOISE_MODES = ("random", "const", "none")


class FullyConnectedLayer(nn.Module):
    """Equalised learning rate FC: weights stored / lr_multiplier, scaled by lr_multiplier/sqrt(fan_in) at run time."""

    def __init__(self, in_features: int, out_features: int, activation: str = "linear", lr_multiplier: float = 1.0, bias_init: float = 0.0):
        super().__init__()
        self.activation = activation
        self.weight = nn.Parameter(torch.randn(out_features, in_features) / lr_multiplier)
        self.bias = nn.Parameter(torch.full([out_features], float(bias_init)))
        self.weight_gain = lr_multiplier / math.sqrt(in_features)
        self.bias_gain = lr_multiplier

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: (..., in_features) -> (..., out_features)."""
        x = F.linear(x, self.weight * self.weight_gain, self.bias * self.bias_gain)
        if self.activation == "lrelu":
            x = F.leaky_relu(x, 0.2) * LRELU_GAIN
        return x


def _bias_lrelu(x: torch.Tensor, bias: torch.Tensor, gain: float, clamp: float | None) -> torch.Tensor:
    x = F.leaky_relu(x + bias.reshape(1, -1, 1, 1), 0.2) * (LRELU_GAIN * gain)
    return x.clamp(-clamp, clamp) if clamp is not None else x


def _conv_up2_reference(x: torch.Tensor, w: torch.Tensor, f: torch.Tensor, groups: int) -> torch.Tensor:
    """StyleGAN2's conv2d_resample for up=2, 3x3 kernel, padding 1: transposed conv then FIR blur."""
    out_ch, in_per_group, kh, kw = w.shape
    w = w.reshape(groups, out_ch // groups, in_per_group, kh, kw).transpose(1, 2)
    w = w.reshape(groups * in_per_group, out_ch // groups, kh, kw)
    x = F.conv_transpose2d(x, w, stride=2, groups=groups)
    return upfirdn2d_reference(x, f, padding=(1, 1, 1, 1), gain=4)


def modulated_conv2d_reference(
    x: torch.Tensor, weight: torch.Tensor, styles: torch.Tensor, up: int = 1, demodulate: bool = True,
    resample_filter: torch.Tensor | None = None,
) -> torch.Tensor:
    """Fused modulated convolution. x: (N, I, H, W); weight: (O, I, k, k); styles: (N, I) -> (N, O, H*up, W*up)."""
    n = x.shape[0]
    out_ch, in_ch, kh, kw = weight.shape
    w = weight.unsqueeze(0) * styles.reshape(n, 1, -1, 1, 1)
    if demodulate:
        w = w * (w.square().sum(dim=[2, 3, 4]) + 1e-8).rsqrt().reshape(n, -1, 1, 1, 1)
    x = x.reshape(1, -1, *x.shape[2:])
    w = w.reshape(-1, in_ch, kh, kw)
    if up == 2:
        x = _conv_up2_reference(x, w, resample_filter, groups=n)
    else:
        x = F.conv2d(x, w, padding=kh // 2, groups=n)
    return x.reshape(n, -1, *x.shape[2:])


def modulated_conv2d(
    x: torch.Tensor, weight: torch.Tensor, styles: torch.Tensor, up: int = 1, demodulate: bool = True,
    resample_filter: torch.Tensor | None = None,
) -> torch.Tensor:
    """Same result as `modulated_conv2d_reference`, computed with one shared-weight convolution."""
    n = x.shape[0]
    x = x * styles.to(x.dtype).reshape(n, -1, 1, 1)
    kh = weight.shape[-1]
    w = weight.to(x.dtype)
    if up == 2:
        x = F.conv_transpose2d(x, w.transpose(0, 1), stride=2)
        x = upfirdn2d(x, resample_filter, padding=(1, 1, 1, 1), gain=4)
    else:
        x = F.conv2d(x, w, padding=kh // 2)
    if demodulate:
        dcoefs = ((weight.unsqueeze(0) * styles.reshape(n, 1, -1, 1, 1)).square().sum(dim=[2, 3, 4]) + 1e-8).rsqrt()
        x = x * dcoefs.to(x.dtype).reshape(n, -1, 1, 1)
    return x


class SynthesisLayer(nn.Module):
    """Modulated 3x3 convolution (optionally up-sampling x2), noise input, bias and leaky ReLU."""

    def __init__(self, in_channels: int, out_channels: int, w_dim: int, resolution: int, up: int = 1, conv_clamp: float | None = None):
        super().__init__()
        self.resolution = resolution
        self.up = up
        self.conv_clamp = conv_clamp
        self.affine = FullyConnectedLayer(w_dim, in_channels, bias_init=1)
        self.register_buffer("resample_filter", setup_filter([1, 3, 3, 1]))
        self.weight = nn.Parameter(torch.randn(out_channels, in_channels, 3, 3))
        self.register_buffer("noise_const", torch.randn(resolution, resolution))
        self.noise_strength = nn.Parameter(torch.zeros([]))
        self.bias = nn.Parameter(torch.zeros(out_channels))

    def forward(self, x: torch.Tensor, w: torch.Tensor, noise_mode: str = "const", reference: bool = False) -> torch.Tensor:
        """x: (N, I, R/up, R/up); w: (N, w_dim) -> (N, O, R, R)."""
        styles = self.affine(w)
        conv = modulated_conv2d_reference if reference else modulated_conv2d
        x = conv(x, self.weight, styles, up=self.up, resample_filter=self.resample_filter)
        if noise_mode == "random":
            x = x + torch.randn(x.shape[0], 1, self.resolution, self.resolution, dtype=x.dtype, device=x.device) * self.noise_strength
        elif noise_mode == "const":
            x = x + (self.noise_const * self.noise_strength).to(x.dtype)
        return _bias_lrelu(x, self.bias.to(x.dtype), 1.0, self.conv_clamp)


class ToRGBLayer(nn.Module):
    """Modulated 1x1 convolution without demodulation; in the backbone its 'RGB' is the 96 plane channels."""

    def __init__(self, in_channels: int, out_channels: int, w_dim: int, conv_clamp: float | None = None):
        super().__init__()
        self.conv_clamp = conv_clamp
        self.affine = FullyConnectedLayer(w_dim, in_channels, bias_init=1)
        self.weight = nn.Parameter(torch.randn(out_channels, in_channels, 1, 1))
        self.bias = nn.Parameter(torch.zeros(out_channels))
        self.weight_gain = 1 / math.sqrt(in_channels)

    def forward(self, x: torch.Tensor, w: torch.Tensor, reference: bool = False) -> torch.Tensor:
        """x: (N, I, H, W); w: (N, w_dim) -> (N, O, H, W)."""
        styles = self.affine(w) * self.weight_gain
        conv = modulated_conv2d_reference if reference else modulated_conv2d
        x = conv(x, self.weight, styles, demodulate=False) + self.bias.to(x.dtype).reshape(1, -1, 1, 1)
        return x.clamp(-self.conv_clamp, self.conv_clamp) if self.conv_clamp is not None else x


class SynthesisBlock(nn.Module):
    """One resolution of the skip-architecture synthesis: (const | conv0 up x2), conv1, torgb added to the up-sampled image."""

    def __init__(self, in_channels: int, out_channels: int, w_dim: int, resolution: int, img_channels: int, conv_clamp: float | None = None):
        super().__init__()
        self.in_channels = in_channels
        self.resolution = resolution
        self.register_buffer("resample_filter", setup_filter([1, 3, 3, 1]))
        if in_channels == 0:
            self.const = nn.Parameter(torch.randn(out_channels, resolution, resolution))
        else:
            self.conv0 = SynthesisLayer(in_channels, out_channels, w_dim, resolution, up=2, conv_clamp=conv_clamp)
        self.conv1 = SynthesisLayer(out_channels, out_channels, w_dim, resolution, conv_clamp=conv_clamp)
        self.torgb = ToRGBLayer(out_channels, img_channels, w_dim, conv_clamp=conv_clamp)
        self.num_conv = 1 if in_channels == 0 else 2
        self.num_torgb = 1

    def forward(
        self, x: torch.Tensor | None, img: torch.Tensor | None, ws: torch.Tensor, noise_mode: str = "const", reference: bool = False
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """x: (N, I, R/2, R/2) or None; img: (N, C, R/2, R/2) or None; ws: (N, num_conv+1, w_dim) -> x, img at R."""
        ws = ws.to(torch.float32)
        if self.in_channels == 0:
            x = self.const.unsqueeze(0).expand(ws.shape[0], -1, -1, -1)
            x = self.conv1(x, ws[:, 0], noise_mode, reference)
        else:
            x = self.conv0(x, ws[:, 0], noise_mode, reference)
            x = self.conv1(x, ws[:, 1], noise_mode, reference)
        if img is not None:
            up = upfirdn2d_reference if reference else upfirdn2d
            p = (2, 1, 2, 1)
            img = up(img, self.resample_filter, up=2, padding=p, gain=4)
        y = self.torgb(x, ws[:, self.num_conv], reference).to(torch.float32)
        return x, (img + y if img is not None else y)
