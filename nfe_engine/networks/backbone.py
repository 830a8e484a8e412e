"""EG3D's StyleGAN2 backbone: the mapping network (z, c -> W+) and the synthesis network (W+ -> planes)."""

from __future__ import annotations

import torch
from torch import nn

from ..model.config import PLANE_CHANNELS, MappingConfig, SynthesisConfig
from ..model.precision import full_precision
from .layers import FullyConnectedLayer, SynthesisBlock


def normalize_2nd_moment(x: torch.Tensor, eps: float = 1e-8) -> torch.Tensor:
    return x * (x.square().mean(dim=1, keepdim=True) + eps).rsqrt()


class MappingNetwork(nn.Module):
    """z (N, z_dim) and camera label c (N, 25) -> ws (N, num_ws, w_dim), with truncation towards w_avg."""

    def __init__(self, cfg: MappingConfig, num_ws: int):
        super().__init__()
        self.cfg = cfg
        self.num_ws = num_ws
        self.embed = FullyConnectedLayer(cfg.c_dim, cfg.w_dim)
        widths = [cfg.z_dim + cfg.w_dim] + [cfg.w_dim] * cfg.num_layers
        for i in range(cfg.num_layers):
            setattr(
                self,
                f"fc{i}",
                FullyConnectedLayer(widths[i], widths[i + 1], activation="lrelu", lr_multiplier=cfg.lr_multiplier),
            )
        self.register_buffer("w_avg", torch.zeros(cfg.w_dim))

    def forward(
        self,
        z: torch.Tensor,
        c: torch.Tensor,
        truncation_psi: float = 1.0,
        truncation_cutoff: int | None = None,
        update_w_avg: bool = False,
    ) -> torch.Tensor:
        with full_precision(z.device):  # ws float32 also under training's autocast (it costs nothing)
            return self._forward(z, c, truncation_psi, truncation_cutoff, update_w_avg)

    def _forward(self, z, c, truncation_psi, truncation_cutoff, update_w_avg) -> torch.Tensor:
        x = normalize_2nd_moment(z.to(torch.float32))
        y = normalize_2nd_moment(self.embed((c * self.cfg.c_scale).to(torch.float32)))
        x = torch.cat([x, y], dim=1)
        for i in range(self.cfg.num_layers):
            x = getattr(self, f"fc{i}")(x)
        if update_w_avg:
            self.w_avg.copy_(x.detach().mean(0).lerp(self.w_avg, self.cfg.w_avg_beta))
        ws = x.unsqueeze(1).repeat(1, self.num_ws, 1)
        if truncation_psi != 1:
            cutoff = self.num_ws if truncation_cutoff is None else truncation_cutoff
            ws[:, :cutoff] = self.w_avg.lerp(ws[:, :cutoff], truncation_psi)
        return ws


class SynthesisNetwork(nn.Module):
    """ws (N, num_ws, w_dim) -> raw planes (N, 96, R, R): blocks b4 ... bR with ToRGB skips."""

    def __init__(self, cfg: SynthesisConfig, w_dim: int):
        super().__init__()
        self.cfg = cfg
        self.block_resolutions = cfg.block_resolutions
        for res in self.block_resolutions:
            in_ch = cfg.channels(res // 2) if res > 4 else 0
            block = SynthesisBlock(in_ch, cfg.channels(res), w_dim, res, 3 * PLANE_CHANNELS, conv_clamp=cfg.conv_clamp)
            setattr(self, f"b{res}", block)
        self.num_ws = sum(getattr(self, f"b{r}").num_conv for r in self.block_resolutions) + 1

    def forward(self, ws: torch.Tensor, noise_mode: str = "const", reference: bool = False) -> torch.Tensor:
        x = img = None
        w_idx = 0
        for res in self.block_resolutions:
            block = getattr(self, f"b{res}")
            x, img = block(x, img, ws[:, w_idx : w_idx + block.num_conv + block.num_torgb], noise_mode, reference)
            w_idx += block.num_conv
        return img


class Backbone(nn.Module):
    """EG3D's `backbone` (a StyleGAN2 Generator): `mapping` and `synthesis` under those names."""

    def __init__(self, mapping: MappingConfig, synthesis: SynthesisConfig):
        super().__init__()
        self.synthesis = SynthesisNetwork(synthesis, mapping.w_dim)
        self.mapping = MappingNetwork(mapping, self.synthesis.num_ws)
