"""What a generator config may ask for: each field's type and range, and the memory it implies.

A model file or a pickle carries its config; a few bytes of JSON can ask for terabytes (channels, a
super-resolution of 2^20, ten thousand depth samples), and a negative, string or float size makes a
traceback deep in the network's constructor. `check_config` runs before anything is built: every
field typed and bounded (a stated maximum for each size), then `estimated_bytes` (the parameters at
4 bytes each plus the largest activations of one image) held to `MEMORY_BUDGET`. The maxima are far
above any EG3D model (FFHQ-512: 512 channels, 128² neural rendering, 48 + 48 depth samples).
"""

from __future__ import annotations

import math

from ..errors import CheckpointError
from .config import DECODER_VARIANTS, PLANE_CHANNELS, GeneratorConfig

MEMORY_BUDGET = 24 * 2**30  # bytes a config may imply (the FFHQ-512 presets imply 2 to 7 GiB)
NOISE_MODES = ("none", "const", "random")

# field -> (type, lowest, highest); sizes are ints, a float range is open at 0 where it says "> 0"
INT, FLOAT = "an integer", "a number"
LIMITS: dict[str, tuple[str, float, float]] = {
    "mapping.z_dim": (INT, 1, 4096),
    "mapping.c_dim": (INT, 0, 1024),
    "mapping.w_dim": (INT, 1, 4096),
    "mapping.num_layers": (INT, 1, 32),
    "mapping.lr_multiplier": (FLOAT, 1e-6, 100.0),
    "mapping.w_avg_beta": (FLOAT, 0.0, 1.0),
    "mapping.c_scale": (FLOAT, -1e3, 1e3),
    "synthesis.resolution": (INT, 4, 2048),
    "synthesis.channel_base": (INT, 1, 2**20),
    "synthesis.channel_max": (INT, 1, 2048),
    "synthesis.conv_clamp": (FLOAT, 1e-3, 1e6),
    "superresolution.input_resolution": (INT, 4, 1024),
    "superresolution.block_channels.0": (INT, 1, 2048),
    "superresolution.block_channels.1": (INT, 1, 2048),
    "superresolution.conv_clamp": (FLOAT, 1e-3, 1e6),
    "rendering.neural_rendering_resolution": (INT, 4, 512),
    "rendering.depth_resolution": (INT, 1, 512),
    "rendering.depth_resolution_importance": (INT, 0, 512),
    "rendering.ray_start": (FLOAT, 1e-3, 1e3),
    "rendering.ray_end": (FLOAT, 1e-3, 1e3),
    "rendering.box_warp": (FLOAT, 1e-3, 1e3),
    "rendering.camera_radius": (FLOAT, 1e-3, 1e3),
    "rendering.camera_pivot.0": (FLOAT, -1e3, 1e3),
    "rendering.camera_pivot.1": (FLOAT, -1e3, 1e3),
    "rendering.camera_pivot.2": (FLOAT, -1e3, 1e3),
    "rendering.focal": (FLOAT, 1e-3, 1e3),
    "decoder_hidden": (INT, 1, 4096),
    "decoder_lr_multiplier": (FLOAT, 1e-6, 100.0),
}
OPTIONAL = {"synthesis.conv_clamp", "superresolution.conv_clamp"}  # None: no clamp
FLAGS = ("superresolution.antialias", "rendering.white_back", "rendering.background_vote", "disentangled")


def _field(cfg, dotted: str):
    value = cfg
    for part in dotted.split("."):
        value = value[int(part)] if part.isdigit() else getattr(value, part)
    return value


def _refuse(dotted: str, value, accepted: str) -> CheckpointError:
    shown = repr(value) if len(repr(value)) <= 40 else repr(value)[:40] + "…"
    return CheckpointError(f"model config {dotted} is {shown}; accepted: {accepted}")


def _check_value(dotted: str, value) -> None:
    kind, low, high = LIMITS[dotted]
    if value is None and dotted in OPTIONAL:
        return
    accepted = f"{kind} from {low:g} to {high:g}" + (" or null" if dotted in OPTIONAL else "")
    numeric = isinstance(value, (int, float)) and not isinstance(value, bool)
    if not numeric or (kind == INT and not isinstance(value, int)):
        raise _refuse(dotted, value, accepted)
    if not (math.isfinite(value) and low <= value <= high):
        raise _refuse(dotted, value, accepted)


def check_config(cfg: GeneratorConfig) -> GeneratorConfig:
    """Raise CheckpointError naming the first field out of its type or range, or a config whose estimated
    memory is over `MEMORY_BUDGET`; returns `cfg`. Nothing is allocated."""
    for dotted in LIMITS:
        try:
            value = _field(cfg, dotted)
        except (IndexError, TypeError, AttributeError):
            listed = dotted.rsplit(".", 1)[0]
            raise _refuse(listed, _field(cfg, listed), "a list of numbers") from None
        _check_value(dotted, value)
    for dotted in FLAGS:
        if not isinstance(_field(cfg, dotted), bool):
            raise _refuse(dotted, _field(cfg, dotted), "true or false")
    if len(cfg.superresolution.block_channels) != 2 or len(cfg.rendering.camera_pivot) != 3:
        raise CheckpointError("model config: superresolution.block_channels holds 2 numbers, camera_pivot 3")
    resolution = cfg.synthesis.resolution
    if resolution & (resolution - 1):
        raise _refuse("synthesis.resolution", resolution, "a power of two from 4 to 2048")
    if cfg.superresolution.noise_mode not in NOISE_MODES:
        raise _refuse("superresolution.noise_mode", cfg.superresolution.noise_mode, ", ".join(NOISE_MODES))
    if not isinstance(cfg.name, str) or len(cfg.name) > 200:
        raise _refuse("name", cfg.name, "a name of at most 200 characters")
    if cfg.decoder_variant not in DECODER_VARIANTS:
        raise _refuse("decoder_variant", cfg.decoder_variant, ", ".join(DECODER_VARIANTS))
    if cfg.rendering.ray_start >= cfg.rendering.ray_end:
        raise CheckpointError(
            f"model config rendering.ray_start ({cfg.rendering.ray_start:g}) is not before ray_end "
            f"({cfg.rendering.ray_end:g}); accepted: ray_start < ray_end"
        )
    need = estimated_bytes(cfg)
    if need > MEMORY_BUDGET:
        raise CheckpointError(
            f"model config {cfg.name!r} implies about {need / 2**30:.1f} GiB (parameters and one image's "
            f"activations); accepted: at most {MEMORY_BUDGET / 2**30:.0f} GiB"
        )
    return cfg


def estimated_bytes(cfg: GeneratorConfig) -> int:
    """Parameters × 4 bytes plus 4 × the largest activation of one image (float32): an estimate that errs
    high, made from the config's numbers only."""
    m, s, sr, r = cfg.mapping, cfg.synthesis, cfg.superresolution, cfg.rendering
    params = (m.z_dim + m.c_dim) * m.w_dim + m.num_layers * m.w_dim * m.w_dim
    activations = [m.w_dim * (m.num_layers + 1)]
    previous = s.channels(4)
    for res in s.block_resolutions:
        channels = s.channels(res)
        params += 9 * channels * (previous + channels) + m.w_dim * (previous + 2 * channels)
        params += channels * 3 * PLANE_CHANNELS  # ToRGB: the planes
        activations.append(res * res * max(channels, 3 * PLANE_CHANNELS))
        previous = channels
    previous = PLANE_CHANNELS
    for block, channels in enumerate(sr.block_channels):
        params += 9 * channels * (previous + channels) + m.w_dim * (previous + 2 * channels)
        activations.append((sr.input_resolution * 2 ** (block + 1)) ** 2 * channels)
        previous = channels
    decoders = 3 if cfg.disentangled else 1
    params += decoders * cfg.decoder_hidden * (PLANE_CHANNELS + cfg.decoder_hidden + PLANE_CHANNELS + 1)
    samples = r.neural_rendering_resolution**2 * (r.depth_resolution + r.depth_resolution_importance)
    activations.append(samples * (3 * PLANE_CHANNELS + decoders * cfg.decoder_hidden))
    return 4 * params + 4 * 4 * max(activations)
