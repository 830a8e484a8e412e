"""Typed configuration of the tri-plane generator, with named presets.

`ffhq512` is the official EG3D FFHQ-512 generator (ffhq512-128.pkl) shape for shape; `nfe_ffhq64` is
the authors' released NeRFFaceEditing model (EG3D's layout, neural rendering at 64, disentangled
decoders); `tiny` has the same structure, sized to train and render on two CPU cores.
Configs are plain dataclasses so they round-trip through JSON inside checkpoints.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field

from ..errors import CheckpointError

PRECISIONS = ("auto", "fp32", "bf16")  # what networks compute in (model/precision.py)

PLANE_CHANNELS = 32  # channels of each of the three planes; the decoders' input width
# the labelled decoders (decoders.py): the paper's, and its two editing ablations
DECODER_VARIANTS = ("disentangled", "shared", "label-branch")


@dataclass(frozen=True)
class MappingConfig:
    """StyleGAN2 mapping network: z (+ embedded camera label c) -> w, broadcast to num_ws."""

    z_dim: int = 512
    c_dim: int = 25
    w_dim: int = 512
    num_layers: int = 2
    lr_multiplier: float = 0.01
    w_avg_beta: float = 0.998
    c_scale: float = 1.0  # EG3D multiplies the conditioning label by this (0 = unconditioned)


@dataclass(frozen=True)
class SynthesisConfig:
    """StyleGAN2 synthesis network producing 3*32 plane channels at `resolution`."""

    resolution: int = 256
    channel_base: int = 32768
    channel_max: int = 512
    conv_clamp: float | None = None

    @property
    def block_resolutions(self) -> list[int]:
        return [2**i for i in range(2, self.resolution.bit_length())]

    def channels(self, res: int) -> int:
        return min(self.channel_base // res, self.channel_max)


@dataclass(frozen=True)
class SuperresolutionConfig:
    """EG3D's SuperresolutionHybrid: two StyleGAN2 blocks, each doubling the resolution.

    The low-resolution feature image is first resized (bilinear, antialiased) to `input_resolution`
    when the neural rendering resolution differs, as EG3D does.
    """

    input_resolution: int = 128
    block_channels: tuple[int, int] = (256, 128)
    conv_clamp: float | None = 256.0  # EG3D enables fp16 in its SR blocks, hence clamp 256
    antialias: bool = True
    noise_mode: str = "none"

    @property
    def output_resolution(self) -> int:
        return self.input_resolution * 4


@dataclass(frozen=True)
class RenderingConfig:
    """Ray marching settings (EG3D's rendering_kwargs)."""

    neural_rendering_resolution: int = 128
    depth_resolution: int = 48
    depth_resolution_importance: int = 48
    ray_start: float = 2.25
    ray_end: float = 3.3
    box_warp: float = 1.0
    camera_radius: float = 2.7
    camera_pivot: tuple[float, float, float] = (0.0, 0.0, 0.2)
    focal: float = 4.2647  # normalised by image size, as in EG3D's FFHQ labels
    white_back: bool = False
    # the labels' background logit gains 10 x the light a ray leaves unabsorbed (TriPlaneGenerator.render_field):
    # on for the models trained here, whose rays leave the synthetic head into empty space and whose label loss
    # was taken on logits with this vote; off for the authors' NeRFFaceEditing models (the plain argmax of the
    # rendered logits, as their code labels pixels; FFHQ's backdrop is opaque)
    background_vote: bool = True


@dataclass(frozen=True)
class GeneratorConfig:
    """The whole tri-plane generator.

    `disentangled` adds the NeRFFaceEditing geometry and appearance decoders beside EG3D's decoder;
    `decoder_variant` picks which labelled decoder (DECODER_VARIANTS; the paper's by default).
    """

    name: str = "ffhq512"
    mapping: MappingConfig = field(default_factory=MappingConfig)
    synthesis: SynthesisConfig = field(default_factory=SynthesisConfig)
    superresolution: SuperresolutionConfig = field(default_factory=SuperresolutionConfig)
    rendering: RenderingConfig = field(default_factory=RenderingConfig)
    decoder_hidden: int = 64
    decoder_lr_multiplier: float = 1.0
    disentangled: bool = True
    decoder_variant: str = "disentangled"

    def __post_init__(self):
        if self.decoder_variant not in DECODER_VARIANTS:
            raise CheckpointError(
                f"unknown decoder variant {self.decoder_variant!r}; accepted: {', '.join(DECODER_VARIANTS)}"
            )

    @property
    def num_ws(self) -> int:
        # b4 uses 1 conv, every later block 2; the last ToRGB takes one more w.
        return 1 + 2 * (len(self.synthesis.block_resolutions) - 1) + 1

    @property
    def image_resolution(self) -> int:
        return self.superresolution.output_resolution

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> GeneratorConfig:
        """The config in `text`, typed and bounded (config_limits.check_config) before anything is built."""
        from .config_limits import check_config

        try:
            raw = json.loads(text)
            cfg = cls(
                name=raw["name"],
                mapping=MappingConfig(**raw["mapping"]),
                synthesis=SynthesisConfig(**raw["synthesis"]),
                superresolution=SuperresolutionConfig(
                    **{**raw["superresolution"], "block_channels": tuple(raw["superresolution"]["block_channels"])}
                ),
                rendering=RenderingConfig(
                    **{**raw["rendering"], "camera_pivot": tuple(raw["rendering"]["camera_pivot"])}
                ),
                decoder_hidden=raw["decoder_hidden"],
                decoder_lr_multiplier=raw["decoder_lr_multiplier"],
                disentangled=raw["disentangled"],
                decoder_variant=raw.get("decoder_variant", "disentangled"),  # files from before the ablations
            )
            return check_config(cfg)
        except KeyError as exc:
            raise CheckpointError(f"model config is not valid: it lacks {exc}") from exc
        except (TypeError, ValueError, AttributeError) as exc:
            raise CheckpointError(f"model config is not valid: {exc}") from exc


def _tiny() -> GeneratorConfig:
    return GeneratorConfig(
        name="tiny",
        mapping=MappingConfig(z_dim=128, w_dim=128, num_layers=2),
        synthesis=SynthesisConfig(resolution=64, channel_base=4096, channel_max=128),
        superresolution=SuperresolutionConfig(input_resolution=32, block_channels=(64, 32)),
        rendering=RenderingConfig(neural_rendering_resolution=32, depth_resolution=24, depth_resolution_importance=24),
    )


PRESETS: dict[str, GeneratorConfig] = {
    "ffhq512": GeneratorConfig(name="ffhq512", disentangled=False),
    "ffhq512_nfe": GeneratorConfig(name="ffhq512_nfe", disentangled=True),
    "nfe_ffhq64": GeneratorConfig(
        name="nfe_ffhq64",
        rendering=RenderingConfig(neural_rendering_resolution=64, background_vote=False),
        disentangled=True,
    ),
    "tiny": _tiny(),
}


def preset(name: str) -> GeneratorConfig:
    """The named preset; raises NFEError listing the accepted names."""
    try:
        return PRESETS[name]
    except KeyError:
        raise CheckpointError(f"unknown preset {name!r}; accepted: {', '.join(sorted(PRESETS))}") from None
