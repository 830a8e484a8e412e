"""StyleGAN2 layers as EG3D defines them: equalised-lr FC, modulated convolution, synthesis layer/block.

Attribute names (`affine`, `weight`, `bias`, `noise_const`, `noise_strength`, `resample_filter`,
`const`, `conv0`, `conv1`, `torgb`) are EG3D's, so its state dicts load key for key.

Three formulations of the modulated convolution are kept, equal up to float rounding (tests hold them so):
- `modulated_conv2d_reference`: StyleGAN2's fused form (per-sample weights, one grouped convolution);
- `modulated_conv2d` with `modulate="weights"`: each sample's modulated, demodulated weights in a plain
  convolution of its own;
- `modulated_conv2d` with `modulate="activations"`: the activations scaled by the styles, one convolution
  of the whole batch with the shared weight, the output scaled by the demodulation coefficients. Its
  backward needs no gradient of the convolution's weight unless the weight itself is trained, so an edit's
  or an inversion's latent optimisation saves a weight-gradient convolution at every layer.
`SynthesisLayer.modulate` / `ToRGBLayer.modulate` (or `set_modulation` on a whole network) picks the form;
their default "auto" takes the activation form where a gradient is recorded and the weight form elsewhere
(a render: there the activation form's two passes over the activations cost more than they save).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from .fir import setup_filter, upfirdn2d, upfirdn2d_reference

LRELU_GAIN = math.sqrt(2.0)


class FullyConnectedLayer(nn.Module):
    """Equalised learning rate FC: weights stored / lr_multiplier, scaled by lr_multiplier/sqrt(fan_in) at run time."""

    def __init__(
        self,
        in_features: int,
        out_features: int,
        activation: str = "linear",
        lr_multiplier: float = 1.0,
        bias_init: float = 0.0,
    ):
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


def _bias_lrelu_reference(x: torch.Tensor, bias: torch.Tensor, clamp: float | None) -> torch.Tensor:
    """EG3D's bias_act('lrelu'): add bias, leaky ReLU (0.2), gain sqrt(2), clamp."""
    x = F.leaky_relu(x + bias.reshape(1, -1, 1, 1), 0.2) * LRELU_GAIN
    return x.clamp(-clamp, clamp) if clamp is not None else x


def _conv_up2_reference(x: torch.Tensor, w: torch.Tensor, f: torch.Tensor, groups: int) -> torch.Tensor:
    """StyleGAN2's conv2d_resample for up=2, 3x3 kernel, padding 1: transposed conv then FIR blur."""
    out_ch, in_per_group, kh, kw = w.shape
    w = w.reshape(groups, out_ch // groups, in_per_group, kh, kw).transpose(1, 2)
    w = w.reshape(groups * in_per_group, out_ch // groups, kh, kw)
    x = F.conv_transpose2d(x, w, stride=2, groups=groups)
    return upfirdn2d_reference(x, f, padding=(1, 1, 1, 1), gain=4)


def modulated_conv2d_reference(
    x: torch.Tensor,
    weight: torch.Tensor,
    styles: torch.Tensor,
    up: int = 1,
    demodulate: bool = True,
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


MODULATIONS = ("activations", "weights")


def modulated_conv2d(
    x: torch.Tensor,
    weight: torch.Tensor,
    styles: torch.Tensor,
    up: int = 1,
    demodulate: bool = True,
    resample_filter: torch.Tensor | None = None,
    bias: torch.Tensor | None = None,
    gain: float = 1.0,
    modulate: str = "weights",
) -> torch.Tensor:
    """Same result as `modulated_conv2d_reference` (times `gain`, plus `bias` (O,) when given); runs in x's dtype.

    `modulate="weights"`: each sample's modulated, demodulated and gain-scaled weights feed one plain
    convolution, so no pass over the activations is spent on styles, demodulation, gain or bias.
    `modulate="activations"`: conv(x * styles, weight) * demodulation * gain + bias, one convolution for the
    batch; two passes over the activations more, but a backward without the weight's gradient.
    """
    if modulate == "activations":
        return _modulated_conv2d_activations(x, weight, styles, up, demodulate, resample_filter, bias, gain)
    if modulate != "weights":
        raise ValueError(f"modulate must be one of {MODULATIONS}, got {modulate!r}")
    n = x.shape[0]
    w = weight.unsqueeze(0) * styles.reshape(n, 1, -1, 1, 1)
    if demodulate:
        w = w * (w.square().sum(dim=[2, 3, 4]) + 1e-8).rsqrt().reshape(n, -1, 1, 1, 1)
    w = (w * gain).to(x.dtype)
    b = None if bias is None else bias.to(x.dtype)
    pad = weight.shape[-1] // 2
    outs = []
    for i in range(n):
        if up == 2:
            y = F.conv_transpose2d(x[i : i + 1], w[i].transpose(0, 1), stride=2)
            y = upfirdn2d(y, resample_filter, padding=(1, 1, 1, 1), gain=4, bias=b)
        else:
            y = F.conv2d(x[i : i + 1], w[i], bias=b, padding=pad)
        outs.append(y)
    return outs[0] if n == 1 else torch.cat(outs)


def _modulated_conv2d_activations(x, weight, styles, up, demodulate, resample_filter, bias, gain) -> torch.Tensor:
    """`modulated_conv2d(..., modulate="activations")`: the styles scale the input channels, the demodulation
    coefficients (and the gain) the output channels, around one convolution with the shared weight. Per-channel
    scales commute with the up-sampling's FIR blur (one filter per channel), so they are applied before it."""
    n = x.shape[0]
    scale = None  # per sample and output channel: demodulation times gain (None: nothing to scale)
    if demodulate:  # rsqrt(sum_{i,k} (W_oik s_i)^2 + 1e-8), as the weight form's per-output norm
        scale = (styles.square() @ weight.square().sum(dim=[2, 3]).t() + 1e-8).rsqrt() * gain
    elif gain != 1.0:
        scale = torch.full((n, weight.shape[0]), float(gain), dtype=styles.dtype, device=styles.device)
    xs = x * styles.to(x.dtype).reshape(n, -1, 1, 1)
    w = weight.to(x.dtype)
    scale = None if scale is None else scale.to(x.dtype).reshape(n, -1, 1, 1)
    b = None if bias is None else bias.to(x.dtype)
    if up == 2:
        y = F.conv_transpose2d(xs, w.transpose(0, 1), stride=2)
        y = y if scale is None else y * scale
        return upfirdn2d(y, resample_filter, padding=(1, 1, 1, 1), gain=4, bias=b)
    y = F.conv2d(xs, w, bias=b if scale is None else None, padding=weight.shape[-1] // 2)
    if scale is None:
        return y
    return y * scale if b is None else torch.addcmul(b.reshape(1, -1, 1, 1), y, scale)


def set_modulation(module: nn.Module, modulate: str) -> None:
    """Every synthesis and to-RGB layer under `module` (a generator, a backbone) takes the given form of
    the modulated convolution (`MODULATIONS`, or "auto", the default: the activation form where a gradient is
    recorded); the reference path (`reference=True`) is StyleGAN2's either way."""
    if modulate not in (*MODULATIONS, "auto"):
        raise ValueError(f"modulate must be one of {(*MODULATIONS, 'auto')}, got {modulate!r}")
    for m in module.modules():
        if isinstance(m, SynthesisLayer | ToRGBLayer):
            m.modulate = modulate


def _modulation(modulate: str, x: torch.Tensor, styles: torch.Tensor) -> str:
    """The form a layer set to `modulate` takes for this call ("auto": activations where a gradient is recorded)."""
    if modulate != "auto":
        return modulate
    return "activations" if torch.is_grad_enabled() and (x.requires_grad or styles.requires_grad) else "weights"


def _lrelu_clamp(x: torch.Tensor, clamp: float | None) -> torch.Tensor:
    """leaky ReLU then clamp; in place when no gradient is recorded (saves passes over the activations)."""
    if torch.is_grad_enabled() and x.requires_grad:
        x = F.leaky_relu(x, 0.2)
        return x.clamp(-clamp, clamp) if clamp is not None else x
    F.leaky_relu_(x, 0.2)
    return x.clamp_(-clamp, clamp) if clamp is not None else x


class SynthesisLayer(nn.Module):
    """Modulated 3x3 convolution (optionally up-sampling x2), noise input, bias and leaky ReLU."""

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        w_dim: int,
        resolution: int,
        up: int = 1,
        conv_clamp: float | None = None,
    ):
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
        self.modulate = "auto"  # the fast path's form of the modulated convolution (`set_modulation`)

    def forward(
        self, x: torch.Tensor, w: torch.Tensor, noise_mode: str = "const", reference: bool = False
    ) -> torch.Tensor:
        """x: (N, I, R/up, R/up); w: (N, w_dim) -> (N, O, R, R)."""
        styles = self.affine(w)
        if reference:
            x = modulated_conv2d_reference(x, self.weight, styles, up=self.up, resample_filter=self.resample_filter)
            noise = self._noise(x, noise_mode, 1.0)
            if noise is not None:
                x = x + noise
            return _bias_lrelu_reference(x, self.bias, self.conv_clamp)
        # lrelu(y) * g == lrelu(g * y) for g > 0: the gain goes into weights, bias and noise.
        g = LRELU_GAIN
        x = modulated_conv2d(
            x,
            self.weight,
            styles,
            self.up,
            True,
            self.resample_filter,
            self.bias * g,
            g,
            _modulation(self.modulate, x, styles),
        )
        noise = self._noise(x, noise_mode, g)
        if noise is not None:
            x = x + noise if torch.is_grad_enabled() and x.requires_grad else x.add_(noise)
        return _lrelu_clamp(x, self.conv_clamp)

    def _noise(self, x: torch.Tensor, noise_mode: str, gain: float) -> torch.Tensor | None:
        strength = self.noise_strength * gain
        if noise_mode == "random":
            shape = (x.shape[0], 1, self.resolution, self.resolution)
            return (torch.randn(shape, device=x.device) * strength).to(x.dtype)
        if noise_mode == "const":
            return (self.noise_const * strength).to(x.dtype)
        return None


class ToRGBLayer(nn.Module):
    """Modulated 1x1 convolution without demodulation; in the backbone its 'RGB' is the 96 plane channels."""

    def __init__(self, in_channels: int, out_channels: int, w_dim: int, conv_clamp: float | None = None):
        super().__init__()
        self.conv_clamp = conv_clamp
        self.affine = FullyConnectedLayer(w_dim, in_channels, bias_init=1)
        self.weight = nn.Parameter(torch.randn(out_channels, in_channels, 1, 1))
        self.bias = nn.Parameter(torch.zeros(out_channels))
        self.weight_gain = 1 / math.sqrt(in_channels)
        self.modulate = "auto"  # the fast path's form of the modulated convolution (`set_modulation`)

    def forward(self, x: torch.Tensor, w: torch.Tensor, reference: bool = False) -> torch.Tensor:
        """x: (N, I, H, W); w: (N, w_dim) -> (N, O, H, W)."""
        styles = self.affine(w) * self.weight_gain
        if reference:
            x = modulated_conv2d_reference(x, self.weight, styles, demodulate=False) + self.bias.reshape(1, -1, 1, 1)
        else:
            x = modulated_conv2d(
                x, self.weight, styles, demodulate=False, bias=self.bias, modulate=_modulation(self.modulate, x, styles)
            )
        return x.clamp(-self.conv_clamp, self.conv_clamp) if self.conv_clamp is not None else x


class SynthesisBlock(nn.Module):
    """One resolution of the skip-architecture synthesis: (const | conv0 up x2), conv1, torgb added to the
    up-sampled image."""

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        w_dim: int,
        resolution: int,
        img_channels: int,
        conv_clamp: float | None = None,
    ):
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
        # Activations' dtype on the fast path: float32, or bfloat16 where the caller accepts its rounding
        # (as EG3D runs its top blocks in fp16 on GPUs). The reference path always runs float32.
        self.compute_dtype = torch.float32

    def forward(
        self,
        x: torch.Tensor | None,
        img: torch.Tensor | None,
        ws: torch.Tensor,
        noise_mode: str = "const",
        reference: bool = False,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """x: (N, I, R/2, R/2) or None; img: (N, C, R/2, R/2) or None; ws: (N, num_conv+1, w_dim) -> x, img at R."""
        ws = ws.to(torch.float32)
        if self.in_channels == 0:
            x = self.const.unsqueeze(0).expand(ws.shape[0], -1, -1, -1)
        if not reference:  # channels-last activations: oneDNN's fast layout for these convolutions
            x = x.to(self.compute_dtype, memory_format=torch.channels_last)
        if self.in_channels == 0:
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
