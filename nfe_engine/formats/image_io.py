"""Image files through OpenImageIO, every output written atomically.

PNG (8 or 16 bit) and JPEG hold sRGB-encoded values, which is what the renderers produce; EXR holds
linear light for colour (`write_exr(..., srgb=True)` converts) and plain floats for depth. Label masks
are palette-coloured PNGs with the exact colours of `labels.PALETTE`; reading one snaps colours within
a small distance of a palette colour and refuses anything else with a list of what it found.
Every file goes through `atomic` (a temporary file beside the target, flushed, checked, renamed over it),
so a failed or cancelled job never leaves a half-written output.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..errors import NFEError, shortened
from ..labels import PALETTE
from .atomic import atomic_group, atomic_path, failed_write, output_of


def _write(path: Path, pixels: np.ndarray, type_desc: str) -> None:
    import OpenImageIO as oiio  # imported lazily: only writers need it

    pixels = np.ascontiguousarray(pixels)
    if pixels.ndim == 2:
        pixels = pixels[..., None]
    h, w, c = pixels.shape
    spec = oiio.ImageSpec(w, h, c, type_desc)
    if c == 4:
        spec.attribute("oiio:UnassociatedAlpha", 1)
    shown = shortened(output_of(path))
    with atomic_path(path) as tmp:
        out = oiio.ImageOutput.create(str(tmp))
        if out is None or not out.open(str(tmp), spec):
            problem = (out.geterror() if out is not None else "") or oiio.geterror()
            raise NFEError(f"cannot write image {shown}: {problem or 'unknown format'}")
        ok = out.write_image(pixels)
        ok = out.close() and ok
        # the writer's own error: OpenImageIO's PNG writer reports a short write here, not in its result
        problem = out.geterror() or oiio.geterror()
        if problem or not ok:
            raise failed_write(tmp, f"the image writer failed ({(problem or 'no reason given').splitlines()[0]})")


def as_uint8(image: np.ndarray) -> np.ndarray:
    """uint8 as it is; float in [0, 1] clipped and rounded to 0..255 (what 8-bit files hold)."""
    return image if image.dtype == np.uint8 else np.round(np.clip(image, 0.0, 1.0) * 255.0).astype(np.uint8)


def refuse_non_finite(path: str | os.PathLike, image: np.ndarray, infinity: bool = False) -> None:
    """NFEError when a float image holds NaN (or, unless `infinity`, infinite) values: clipped to 8 bits it
    would be written as black with exit 0. A depth map (EXR) may hold infinity where no surface is."""
    image = np.asarray(image)
    if image.dtype.kind != "f":
        return
    if (np.isnan(image) if infinity else ~np.isfinite(image)).any():
        raise NFEError(
            f"{shortened(output_of(Path(path)))} was not written: the image holds NaN or infinite values "
            "(the model or the face gave non-finite results)"
        )


def write_png(path: str | os.PathLike, image: np.ndarray, bits: int = 8) -> None:
    """image: (H, W[, C]) uint8, or float in [0, 1] (clipped and rounded to `bits` = 8 or 16)."""
    if bits not in (8, 16):
        raise ValueError(f"PNG bit depth must be 8 or 16, got {bits}")
    refuse_non_finite(path, image)
    if bits == 8:
        image = as_uint8(image)
    if bits == 16:
        image = image.astype(np.float32) / 255.0 if image.dtype == np.uint8 else image
        image = np.round(np.clip(image, 0.0, 1.0) * 65535.0).astype(np.uint16)
    _write(Path(path), image, "uint8" if bits == 8 else "uint16")


def write_jpeg(path: str | os.PathLike, image: np.ndarray) -> None:
    """image: (H, W, 3) uint8 or float in [0, 1]."""
    refuse_non_finite(path, image)
    _write(Path(path), as_uint8(image), "uint8")


def srgb_to_linear(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, dtype=np.float32)
    return np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4).astype(np.float32)


def linear_to_srgb(x: np.ndarray) -> np.ndarray:
    x = np.clip(np.asarray(x, dtype=np.float32), 0.0, None)
    return np.where(x <= 0.0031308, x * 12.92, 1.055 * x ** (1 / 2.4) - 0.055).astype(np.float32)


def write_exr(path: str | os.PathLike, image: np.ndarray, srgb: bool = False) -> None:
    """image: (H, W[, C]) float, written as 32-bit float EXR; `srgb=True` converts sRGB colour to linear."""
    refuse_non_finite(path, image, infinity=True)
    image = srgb_to_linear(image) if srgb else image.astype(np.float32)
    _write(Path(path), image, "float")


# the largest side read, checked from the file's header before its pixels are: a photo, and a mask or an
# image to segment (the engine renders and labels at most 4096², an 8192² mask costs 5 GB before that)
PHOTO_MAX_SIDE = 8192
MASK_MAX_SIDE = 4096


def read_image(path: str | os.PathLike, max_side: int = PHOTO_MAX_SIDE, what: str = "image") -> np.ndarray:
    """(H, W, C): uint8 for 8-bit files (PNG, JPEG), float32 otherwise (16-bit PNG in [0, 1], EXR as stored).
    Refused with NFEError: a side over `max_side` (before any pixel is read), NaN or infinite pixels."""
    import OpenImageIO as oiio

    if not isinstance(path, (str, os.PathLike)) or not str(path):
        raise NFEError(f"an image is an image file's path, got {path!r:.100}")
    config = oiio.ImageSpec()
    config.attribute("oiio:UnassociatedAlpha", 1)
    inp = oiio.ImageInput.open(str(path), config)
    if inp is None:  # OpenImageIO's reason repeats the name: both shortened
        reason = shortened(oiio.geterror() or "not an image file", 300)
        raise NFEError(f"cannot read image {shortened(path)}: {reason}")
    try:
        spec = inp.spec()
        if not (1 <= spec.width <= max_side and 1 <= spec.height <= max_side and 1 <= spec.nchannels <= 4):
            raise NFEError(
                f"{what} {shortened(path)} is {spec.width} x {spec.height} pixels with {spec.nchannels} channels; "
                f"accepted: 1 to {max_side} pixels a side, 1 to 4 channels"
            )
        fmt = "uint8" if spec.format == oiio.TypeDesc("uint8") else "float"
        pixels = inp.read_image(0, 0, 0, spec.nchannels, fmt)
    finally:
        inp.close()
    if pixels is None:
        raise NFEError(f"cannot read image {shortened(path)}: {shortened(oiio.geterror(), 300)}")
    pixels = np.asarray(pixels).reshape(spec.height, spec.width, spec.nchannels)
    if pixels.dtype.kind == "f" and not np.isfinite(pixels).all():
        raise NFEError(f"{what} {shortened(path)} holds NaN or infinite pixels; accepted: finite values")
    return pixels


def colourise_labels(labels: np.ndarray) -> np.ndarray:
    """(H, W) integer labels -> (H, W, 3) uint8 palette colours."""
    return np.asarray(PALETTE, dtype=np.uint8)[labels]


RENDER_SUFFIXES = {"rgb": ".png", "rgb_raw": ".png", "opacity": ".png", "labels": ".png", "depth": ".exr"}


def write_render(result: dict[str, np.ndarray], paths: dict[str, str | os.PathLike]) -> dict[str, str]:
    """Each output of `Engine.render` named in `paths` ({output: file}) in its format -- images as PNG,
    labels in the palette's colours, depth as EXR -- all or none; -> {output: file written}."""
    writers = {"labels": lambda p, x: write_png(p, colourise_labels(x)), "depth": write_exr}
    written = {}
    with atomic_group() as claim:
        for name, path in paths.items():
            writers.get(name, write_png)(claim(path), result[name])
            written[name] = str(path)
    return written


def labels_from_colours(image: np.ndarray, tolerance: float = 24.0, what: str = "mask") -> np.ndarray:
    """(H, W, 3|4) palette-coloured mask (uint8, or float in [0, 1]) -> (H, W) uint8 labels.

    Colours within `tolerance` (Euclidean, 0..255 units) of a palette colour snap to it; any other colour
    raises NFEError naming the first few such colours and where they are.
    """
    if image.ndim != 3 or image.shape[2] not in (3, 4):
        raise NFEError(
            f"{what}: a label mask needs 3 (RGB) or 4 (RGBA) channels, found {image.shape[2] if image.ndim == 3 else 1}"
        )
    rgb = image[..., :3].astype(np.float32) * (255.0 if image.dtype != np.uint8 else 1.0)
    palette = np.asarray(PALETTE, dtype=np.float32)
    flat = rgb.reshape(-1, 3)
    colours, inverse = np.unique(np.round(flat).astype(np.int32), axis=0, return_inverse=True)
    dist = np.linalg.norm(colours[:, None, :] - palette[None], axis=-1)
    nearest = dist.argmin(axis=1)
    bad = dist[np.arange(len(colours)), nearest] > tolerance
    if bad.any():
        w = image.shape[1]
        shown = []
        for c in np.nonzero(bad)[0][:4]:
            first = int(np.nonzero(inverse.reshape(-1) == c)[0][0])
            shown.append(f"{tuple(int(v) for v in colours[c])} at (x={first % w}, y={first // w})")
        raise NFEError(
            f"{what}: {int(bad.sum())} colour(s) are not label colours, e.g. {', '.join(shown)}; "
            "paint with the 15 palette colours (nfe_engine.labels.PALETTE)"
        )
    return nearest[inverse.reshape(-1)].reshape(image.shape[:2]).astype(np.uint8)


def read_roi_mask(path: str | os.PathLike) -> np.ndarray:
    """A region-of-interest image (white = may change) -> (H, W) bool; any bit depth, grey or colour."""
    pixels = read_image(path, MASK_MAX_SIDE, "region mask")
    if np.issubdtype(pixels.dtype, np.integer):
        pixels = pixels.astype(np.float32) / np.iinfo(pixels.dtype).max
    return (pixels if pixels.ndim == 2 else pixels[..., :3].max(axis=-1)) > 0.5


def read_label_mask(path: str | os.PathLike, tolerance: float = 24.0) -> np.ndarray:
    """A palette-coloured mask file -> (H, W) uint8 labels (see `labels_from_colours`)."""
    return labels_from_colours(read_image(path, MASK_MAX_SIDE, "label mask"), tolerance, what=str(path))
