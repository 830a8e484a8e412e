"""Decoders from tri-plane features to density, colour features and semantics.

`OSGDecoder` is EG3D's: the mean over the three planes -> FC(32, 64) -> softplus -> FC(64, 1 + 32).
`DisentangledDecoder` is NeRFFaceEditing's (Sec. 3.2): `geo_net` maps normalised features to density
and 15 semantic logits (Psi_geo), `app_net` maps de-normalised features to 32 colour features
(Psi_app). Attribute names follow the authors' code (`decoder.geo_net.*`, `decoder.app_net.*`).
Colour features pass through EG3D's sigmoid(x) * 1.002 - 0.001; density and logits stay raw.

The paper's editing ablations, as the authors' code has them (`GeneratorConfig.decoder_variant`):
"shared" is `DisentangledDecoder` fed de-normalised features on both sides (their
`disable_disentangle`: appearance statistics reach the geometry); "label-branch" is
`LabelBranchDecoder`, EG3D's decoder plus a separate label MLP `seg_net` on the same features (their
`disable_alignment`: labels are not tied to the density's network).
"""

from __future__ import annotations

import torch
from torch import nn

from ..labels import NUM_LABELS
from ..networks.layers import FullyConnectedLayer
from .config import DECODER_VARIANTS, PLANE_CHANNELS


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

    def density(self, features: torch.Tensor) -> torch.Tensor:
        return self.net(features)[..., :1]


class LabelledDecoder(nn.Module):
    """A decoder with semantic labels. `decode(geometry_features, appearance_features)`, both (..., 32) ->
    sigma (..., 1), colour features (..., 32), logits (..., 15). `normalised_geometry`: whether the
    geometry side takes the normalised planes (else the de-normalised ones, as the appearance side)."""

    normalised_geometry = True

    def decode(self, geometry_features: torch.Tensor, appearance_features: torch.Tensor):
        raise NotImplementedError

    def density(self, geometry_features: torch.Tensor, appearance_features: torch.Tensor | None) -> torch.Tensor:
        """sigma (..., 1) alone (meshes need no colour); appearance features only where geometry is not normalised."""
        raise NotImplementedError


class DisentangledDecoder(LabelledDecoder):
    """Psi_geo and Psi_app.

    geometry: (..., 32) -> sigma (..., 1), logits (..., 15); appearance: (..., 32) -> (..., 32)."""

    def __init__(self, hidden: int = 64, lr_multiplier: float = 1.0, normalised_geometry: bool = True):
        super().__init__()
        self.normalised_geometry = normalised_geometry
        self.geo_net = _mlp(PLANE_CHANNELS, hidden, 1 + NUM_LABELS, lr_multiplier)
        self.app_net = _mlp(PLANE_CHANNELS, hidden, PLANE_CHANNELS, lr_multiplier)

    def decode(self, geometry_features: torch.Tensor, appearance_features: torch.Tensor):
        sigma, logits = self.geometry(geometry_features)
        return sigma, self.appearance(appearance_features), logits

    def density(self, geometry_features: torch.Tensor, appearance_features: torch.Tensor | None) -> torch.Tensor:
        return self.geo_net(geometry_features)[..., :1]

    def geometry(self, normalised_features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = self.geo_net(normalised_features)
        return x[..., :1], x[..., 1:]

    def appearance(self, features: torch.Tensor) -> torch.Tensor:
        return colour_activation(self.app_net(features))

    @torch.no_grad()
    def init_from(self, base: OSGDecoder) -> DisentangledDecoder:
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


class LabelBranchDecoder(LabelledDecoder):
    """The "separate label branch" ablation: EG3D's decoder `net` (density and colour) and a label MLP
    `seg_net`, both on de-normalised features (the authors' SegmentationOSGDecoder)."""

    normalised_geometry = False

    def __init__(self, hidden: int = 64, lr_multiplier: float = 1.0):
        super().__init__()
        self.net = _mlp(PLANE_CHANNELS, hidden, 1 + PLANE_CHANNELS, lr_multiplier)
        self.seg_net = _mlp(PLANE_CHANNELS, hidden, NUM_LABELS, lr_multiplier)

    def decode(self, geometry_features: torch.Tensor, appearance_features: torch.Tensor):
        x = self.net(appearance_features)
        return x[..., :1], colour_activation(x[..., 1:]), self.seg_net(appearance_features)

    def density(self, geometry_features: torch.Tensor, appearance_features: torch.Tensor | None) -> torch.Tensor:
        return self.net(appearance_features)[..., :1]

    @torch.no_grad()
    def init_from(self, base: OSGDecoder) -> LabelBranchDecoder:
        """`net` is EG3D's decoder; `seg_net`'s first layer copies it too (its output layer stays random)."""
        self.net.load_state_dict(base.net.state_dict())
        self.seg_net[0].weight.copy_(base.net[0].weight)
        self.seg_net[0].bias.copy_(base.net[0].bias)
        return self


def make_decoder(variant: str | None, hidden: int, lr_multiplier: float) -> nn.Module:
    """EG3D's decoder for variant None, else the labelled decoder of `GeneratorConfig.decoder_variant`."""
    if variant is None:
        return OSGDecoder(hidden, lr_multiplier)
    if variant == "disentangled":
        return DisentangledDecoder(hidden, lr_multiplier)
    if variant == "shared":
        return DisentangledDecoder(hidden, lr_multiplier, normalised_geometry=False)
    if variant == "label-branch":
        return LabelBranchDecoder(hidden, lr_multiplier)
    raise ValueError(f"unknown decoder variant {variant!r}; accepted: {', '.join(DECODER_VARIANTS)}")
