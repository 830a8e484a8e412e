"""Decoders from tri-plane features to density, colour features and semantics.

`OSGDecoder` is EG3D's: the mean over the three planes -> FC(32, 64) -> softplus -> FC(64, 1 + 32).
`DisentangledDecoder` is NeRFFaceEditing's (Sec. 3.2): `geo_net` maps normalised features to density
and 15 semantic logits (Psi_geo), `app_net` maps de-normalised features to 32 colour features
(Psi_app). Attribute names follow the authors' code (`decoder.geo_net.*`, `decoder.app_net.*`).
Colour features pass through EG3D's sigmoid(x) * 1.002 - 0.001; density and logits stay raw.
"""

from __future__ import annotations

import torch
from torch import nn

from .config import PLANE_CHANNELS
from .labels import NUM_LABELS
from .networks.layers import FullyConnectedLayer


def _mlp(in_features: int, hidden: int, out_features: int, lr_multiplier: float) -> nn.Sequential:
    return nn.Sequential(
        FullyConnectedLayer(in_features, hidden, lr_multiplier=lr_multiplier),
        nn.Softplus(),
        FullyConnectedLayer(hidden, out_features, lr_multiplier=lr_multiplier),
    )


def colour_activation(x: torch.Tensor) -> torch.Tensor:
    return torch.sigmoid(x) * (1 + 2 * 0.001) - 0.001


class OSGDecoder(nn.Module):
    """EG3D's decoder. forward: mean plane features (..., 32) -> sigma (..., 1), colour features (..., 32)."""

    def __init__(self, hidden: int = 64, lr_multiplier: float = 1.0):
        super().__init__()
        self.net = _mlp(PLANE_CHANNELS, hidden, 1 + PLANE_CHANNELS, lr_multiplier)

    def forward(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = self.net(features)
        return x[..., :1], colour_activation(x[..., 1:])


class DisentangledDecoder(nn.Module):
    """Psi_geo and Psi_app. geometry: (..., 32) -> sigma (..., 1), logits (..., 15); appearance: (..., 32) -> (..., 32)."""

    def __init__(self, hidden: int = 64, lr_multiplier: float = 1.0):
        super().__init__()
        self.geo_net = _mlp(PLANE_CHANNELS, hidden, 1 + NUM_LABELS, lr_multiplier)
        self.app_net = _mlp(PLANE_CHANNELS, hidden, PLANE_CHANNELS, lr_multiplier)

    def geometry(self, normalised_features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = self.geo_net(normalised_features)
        return x[..., :1], x[..., 1:]

    def appearance(self, features: torch.Tensor) -> torch.Tensor:
        return colour_activation(self.app_net(features))

    @torch.no_grad()
    def init_from(self, base: OSGDecoder) -> "DisentangledDecoder":
        """Initialise as the official code does: both first layers copy EG3D's, Psi_geo's density row copies
        EG3D's density row (semantic rows keep their random init), Psi_app's output copies EG3D's colour rows."""
        for net in (self.geo_net, self.app_net):
            net[0].weight.copy_(base.net[0].weight)
            net[0].bias.copy_(base.net[0].bias)
        self.geo_net[2].weight[:1].copy_(base.net[2].weight[:1])
        self.geo_net[2].bias[:1].copy_(base.net[2].bias[:1])
        self.app_net[2].weight.copy_(base.net[2].weight[1:])
        self.app_net[2].bias.copy_(base.net[2].bias[1:])
        return self
