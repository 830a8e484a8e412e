"""The tri-plane generator: EG3D's TriPlaneGenerator with NeRFFaceEditing's disentangled decoders.

Stages can be called one by one (mapping, synthesis, field, neural rendering, super-resolution) so
that the Engine caches planes per face and tools and tests can look inside. Submodule names are
EG3D's (`backbone.mapping`, `backbone.synthesis`, `superresolution`, `decoder`), so state dicts of
the official checkpoints map one to one.
"""

from __future__ import annotations

import torch
from torch import nn

from ..labels import NUM_LABELS
from ..networks.backbone import Backbone
from ..networks.superresolution import Superresolution
from ..rendering.occupancy import OccupancyGrid
from ..rendering.rays import pixel_rays
from ..rendering.renderer import render_rays
from .config import PLANE_CHANNELS, GeneratorConfig
from .decoders import LabelledDecoder, make_decoder
from .disentangle import AppearanceStats, denormalise, normalise
from .precision import full_precision
from .triplane import prepare_planes, sample_from_planes, sample_from_planes_reference

BACKGROUND_LOGIT = 10.0  # logit for "background" given to the transmittance left at the end of a ray


class TriPlaneField:
    """Planes of N faces ready to be queried at points: normalised planes with F_app through a decoder.

    `reference=True` samples the normalised and the de-normalised planes separately, as the authors'
    code does; the default samples once, with a constant channel that carries the bilinear coverage
    (zero padding) so that de-normalised features are recovered exactly as
    f_denorm = f_norm * std + mean * coverage.
    """

    def __init__(
        self,
        decoder: nn.Module,
        normalised: torch.Tensor,
        stats: AppearanceStats,
        box_warp: float,
        reference: bool = False,
    ):
        self.decoder = decoder
        self.stats = stats
        self.box_warp = box_warp
        self.reference = reference
        self.disentangled = isinstance(decoder, LabelledDecoder)  # has semantic labels
        if self.disentangled:
            if reference:
                self.normalised, self.planes = normalised, denormalise(normalised, stats)
            else:
                ones = torch.ones_like(normalised[:, :, :1])
                self.planes = prepare_planes(torch.cat([normalised, ones], dim=2))
        else:
            planes = denormalise(normalised, stats)
            self.planes = planes if reference else prepare_planes(planes)

    @property
    def feature_channels(self) -> int:
        return PLANE_CHANNELS + (NUM_LABELS if self.disentangled else 0)

    def __call__(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """points: (N, M, 3) -> raw density (N, M, 1), features (N, M, 32 [+ 15 logits])."""
        if not self.disentangled:
            return self.decoder(self._sample(points))
        geo_in, app_in = self._features(points, appearance=True)
        sigma, colour, logits = self.decoder.decode(geo_in, app_in)
        return sigma, torch.cat([colour, logits], dim=-1)

    def density(self, points: torch.Tensor) -> torch.Tensor:
        """points: (N, M, 3) -> raw density (N, M, 1) alone, as `__call__` gives it: a density grid needs
        neither colour nor labels (on NeRFFaceEditing's decoder that skips Psi_app: half the MLP)."""
        if not self.disentangled:
            return self.decoder.density(self._sample(points))
        return self.decoder.density(*self._features(points, appearance=not self.decoder.normalised_geometry))

    def _sample(self, points: torch.Tensor) -> torch.Tensor:
        sample = sample_from_planes_reference if self.reference else sample_from_planes
        return sample(self.planes, points, self.box_warp).mean(1)

    def _features(self, points: torch.Tensor, appearance: bool) -> tuple[torch.Tensor, torch.Tensor | None]:
        """(geometry features, appearance features or None), each (N, M, 32): the geometry side is the
        normalised planes' mean unless the decoder takes de-normalised ones (then the appearance side's)."""
        if self.reference:
            geo_in = sample_from_planes_reference(self.normalised, points, self.box_warp).mean(1)
            app_in = sample_from_planes_reference(self.planes, points, self.box_warp).mean(1) if appearance else None
        else:
            f = sample_from_planes(self.planes, points, self.box_warp)
            norm, coverage = f[..., :PLANE_CHANNELS], f[..., PLANE_CHANNELS:]
            geo_in = norm.mean(1)
            app_in = (
                (norm * self.stats.std[:, :, None] + self.stats.mean[:, :, None] * coverage).mean(1)
                if appearance
                else None
            )
        if not self.decoder.normalised_geometry:
            geo_in = app_in
        return geo_in, app_in


class TriPlaneGenerator(nn.Module):
    def __init__(self, cfg: GeneratorConfig):
        super().__init__()
        self.cfg = cfg
        self.backbone = Backbone(cfg.mapping, cfg.synthesis)
        self.superresolution = Superresolution(cfg.superresolution, cfg.mapping.w_dim)
        self.decoder = make_decoder(
            cfg.decoder_variant if cfg.disentangled else None, cfg.decoder_hidden, cfg.decoder_lr_multiplier
        )
        # EG3D keeps the std of its training labels (used only by its generator pose conditioning).
        self.register_buffer("dataset_label_std", torch.ones(cfg.mapping.c_dim))

    def set_precision(self, precision: str, synthesis_blocks: int = 2) -> TriPlaneGenerator:
        """Activation dtype of the convolutions on the fast path: "fp32", or "bf16" for the super-resolution
        blocks and the top `synthesis_blocks` synthesis blocks (where the pixels are; as EG3D's fp16)."""
        dtypes = {"fp32": torch.float32, "bf16": torch.bfloat16}
        if precision not in dtypes:
            raise ValueError(f"precision must be one of {', '.join(dtypes)}, got {precision!r}")
        top = self.backbone.synthesis.block_resolutions[-synthesis_blocks:] if synthesis_blocks else []
        blocks = [self.superresolution.block0, self.superresolution.block1] + [
            getattr(self.backbone.synthesis, f"b{r}") for r in top
        ]
        for block in blocks:
            block.compute_dtype = dtypes[precision]
        return self

    @property
    def disentangled(self) -> bool:
        return self.cfg.disentangled

    def mapping(
        self, z: torch.Tensor, c: torch.Tensor, truncation_psi: float = 1.0, truncation_cutoff: int | None = None
    ) -> torch.Tensor:
        """z: (N, z_dim); c: (N, 25) conditioning camera label -> ws (N, num_ws, w_dim)."""
        return self.backbone.mapping(z, c, truncation_psi, truncation_cutoff)

    def synthesis(self, ws: torch.Tensor, noise_mode: str = "const", reference: bool = False) -> torch.Tensor:
        """ws: (N, num_ws, w_dim) -> planes (N, 3, 32, R, R). Float32 but where `set_precision` says,
        also under training's autocast: bf16 styles in the low blocks would move the planes by 0.4 %."""
        with full_precision(ws.device):
            raw = self.backbone.synthesis(ws, noise_mode=noise_mode, reference=reference)
        return raw.reshape(raw.shape[0], 3, PLANE_CHANNELS, raw.shape[-2], raw.shape[-1])

    def normalised_planes(
        self, ws: torch.Tensor, noise_mode: str = "const", reference: bool = False
    ) -> tuple[torch.Tensor, AppearanceStats]:
        """ws -> normalised planes (N, 3, 32, R, R) and the face's own F_app (N, 3, 32)."""
        return normalise(self.synthesis(ws, noise_mode, reference))

    def field(self, normalised: torch.Tensor, stats: AppearanceStats, reference: bool = False) -> TriPlaneField:
        return TriPlaneField(self.decoder, normalised, stats, self.cfg.rendering.box_warp, reference)

    def occupancy_grid(self, field: TriPlaneField) -> OccupancyGrid:
        """Where `field` (N faces) has density a coarse ray sample would see (`rendering/occupancy.py`)."""
        r = self.cfg.rendering
        return OccupancyGrid.of_field(field, r.box_warp, (r.ray_end - r.ray_start) / r.depth_resolution)

    def render_field(
        self,
        field: TriPlaneField,
        cam2world: torch.Tensor,
        intrinsics: torch.Tensor,
        resolution: int | None = None,
        jitter: bool = True,
        generator: torch.Generator | None = None,
        ray_chunk: int | None = 4096,
    ) -> dict[str, torch.Tensor]:
        """Neural rendering at `resolution` (default: the model's). cam2world (N, 4, 4), intrinsics (N, 3, 3) ->
        feature_image (N, 32, r, r) with raw RGB in [-1, 1] in channels 0..2, rgb_raw (N, 3, r, r),
        depth (N, 1, r, r), opacity (N, 1, r, r) and, for a disentangled model, logits (N, 15, r, r)."""
        r = resolution or self.cfg.rendering.neural_rendering_resolution
        with full_precision(cam2world.device):  # bf16 ray directions would move opacity at edges by 0.3
            origins, dirs = pixel_rays(cam2world, intrinsics, r)
        feats, depth, opacity = render_rays(
            field, origins, dirs, self.cfg.rendering, jitter, generator, ray_chunk, field.reference
        )
        if self.cfg.rendering.white_back:
            feats = torch.cat([feats[..., :PLANE_CHANNELS] + 1 - opacity, feats[..., PLANE_CHANNELS:]], dim=-1)

        def image(t: torch.Tensor) -> torch.Tensor:
            return t.permute(0, 2, 1).reshape(t.shape[0], t.shape[-1], r, r)

        feature_image = image(feats[..., :PLANE_CHANNELS]) * 2 - 1
        out = {
            "feature_image": feature_image,
            "rgb_raw": feature_image[:, :3],
            "depth": image(depth),
            "opacity": image(opacity),
        }
        if field.disentangled:
            logits = image(feats[..., PLANE_CHANNELS:])
            if self.cfg.rendering.background_vote:  # models trained here: see RenderingConfig.background_vote
                # what the rays do not hit is background: the light left over after the march votes for it
                logits = torch.cat([logits[:, :1] + BACKGROUND_LOGIT * (1 - out["opacity"]), logits[:, 1:]], dim=1)
            out["logits"] = logits
        return out

    def superresolve(
        self, feature_image: torch.Tensor, ws: torch.Tensor, reference: bool = False, window: tuple | None = None
    ) -> torch.Tensor:
        """feature_image (N, 32, r, r), ws (N, num_ws, w_dim) -> RGB (N, 3, R, R) in about [-1, 1]; precision as
        `synthesis`. `window`: only that part of the image (`Superresolution.forward`)."""
        with full_precision(ws.device):
            return self.superresolution(feature_image, ws, reference, window)

    def forward(
        self, ws: torch.Tensor, c: torch.Tensor, noise_mode: str = "const", jitter: bool = True, generator=None
    ) -> dict[str, torch.Tensor]:
        """The whole pipeline for a batch rendered from cameras c (N, 25): EG3D's `synthesis` plus our extras."""
        normalised, stats = self.normalised_planes(ws, noise_mode)
        out = self.render_field(
            self.field(normalised, stats),
            c[:, :16].reshape(-1, 4, 4),
            c[:, 16:].reshape(-1, 3, 3),
            jitter=jitter,
            generator=generator,
        )
        out["image"] = self.superresolve(out["feature_image"], ws)
        return out
