"""Image files through OpenImageIO, every output written atomically.

PNG (8 or 16 bit) and JPEG hold sRGB-encoded values, which is what the renderers produce; EXR holds
linear light for colour (`write_exr(..., srgb=True)` converts) and plain floats for depth. Label masks
are palette-coloured PNGs with the exact colours of `labels.PALETTE`; reading one snaps colours within
a small distance of a palette colour and refuses anything else with a list of what it found.
Atomic = written to a temporary file in the target folder, then renamed over the target, so a
failed or cancelled job never leaves a half-written output.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from ..errors import NFEError
from ..labels import PALETTE


def check_output(path: str | os.PathLike, suffixes: tuple[str, ...] | None = None, what: str = "output") -> Path:
    """`path` as a Path if a file can be written there (commands check before their work, not after):
    its folder exists, it is not a folder itself, and its suffix is one of `suffixes` where given."""
    if not isinstance(path, (str, os.PathLike)) or not str(path):
        raise NFEError(f"the {what} must be a file name, got {path!r:.100}")
    path = Path(path)
    if suffixes is not None and path.suffix.lower() not in suffixes:
        raise NFEError(f"{path}: expected a {' or '.join(suffixes)} file name for the {what}")
    if not path.parent.is_dir():
        problem = "does not exist" if not path.parent.exists() else "is not a folder"
        raise NFEError(f"cannot write {path}: {path.parent} {problem}")
    if path.is_dir():
        raise NFEError(f"cannot write {path}: it is a folder; name a file")
    return path


_CLAIMED: dict[str, Path] = {}  # temporary path -> the output it becomes, for errors that name the output


@contextlib.contextmanager
def atomic_group() -> Iterator:
    """For outputs that belong together: `tmp = claim(path)` gives a temporary path (see `atomic_path`) for
    each; when the block fails none is written. When it succeeds all are renamed into place, the first
    claimed last (claim the file that refers to the others first)."""
    claimed: dict[Path, Path] = {}
    with contextlib.ExitStack() as stack:

        def claim(path) -> Path:
            key = Path(path).absolute()
            if key in claimed:
                raise NFEError(f"{path} is named for two outputs; give each its own file")
            tmp = claimed[key] = stack.enter_context(atomic_path(path))
            _CLAIMED[str(tmp)] = Path(path)
            return tmp

        try:
            yield claim
        finally:
            for tmp in claimed.values():
                _CLAIMED.pop(str(tmp), None)


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yields a temporary path beside `path` (same suffix); renames it onto `path` if the block succeeds.

    A folder that is missing or not writable, or a `path` that is a folder, is an NFEError naming it; so
    is any OSError while the block writes (a full disk): the temporary file goes, `path` stays as it was.
    """
    path = check_output(path)
    shown = _CLAIMED.get(str(path), path)  # a writer given a claimed temporary path names the output
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=path.suffix, dir=path.parent)
    except OSError as exc:
        raise NFEError(f"cannot write {shown}: {exc.strerror or exc}") from exc
    os.close(fd)
    try:
        yield Path(tmp)
        umask = os.umask(0)
        os.umask(umask)
        # mkstemp makes the file private (and some writers, such as safetensors, replace it with a private
        # one): outputs get the usual permissions
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    except OSError as exc:
        raise NFEError(f"cannot write {shown}: {exc.strerror or exc}") from exc
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def _write(path: Path, pixels: np.ndarray, type_desc: str) -> None:
    import OpenImageIO as oiio  # imported lazily: only writers need it

    pixels = np.ascontiguousarray(pixels)
    if pixels.ndim == 2:
        pixels = pixels[..., None]
    h, w, c = pixels.shape
    spec = oiio.ImageSpec(w, h, c, type_desc)
    if c == 4:
        spec.attribute("oiio:UnassociatedAlpha", 1)
    shown = _CLAIMED.get(str(path), path)
    with atomic_path(path) as tmp:
        out = oiio.ImageOutput.create(str(tmp))
        if out is None or not out.open(str(tmp), spec):
            raise NFEError(f"cannot write image {shown}: {oiio.geterror()}")
        ok = out.write_image(pixels)
        out.close()
        if not ok:
            raise NFEError(f"cannot write image {shown}: {oiio.geterror()}")


def write_png(path: str | os.PathLike, image: np.ndarray, bits: int = 8) -> None:
    """image: (H, W[, C]) uint8, or float in [0, 1] (clipped and rounded to `bits` = 8 or 16)."""
    if bits not in (8, 16):
        raise ValueError(f"PNG bit depth must be 8 or 16, got {bits}")
    if bits == 8 and image.dtype != np.uint8:
        image = np.round(np.clip(image, 0.0, 1.0) * 255.0).astype(np.uint8)
    if bits == 16:
        image = image.astype(np.float32) / 255.0 if image.dtype == np.uint8 else image
        image = np.round(np.clip(image, 0.0, 1.0) * 65535.0).astype(np.uint16)
    _write(Path(path), image, "uint8" if bits == 8 else "uint16")


def write_jpeg(path: str | os.PathLike, image: np.ndarray) -> None:
    """image: (H, W, 3) uint8 or float in [0, 1]."""
    if image.dtype != np.uint8:
        image = np.round(np.clip(image, 0.0, 1.0) * 255.0).astype(np.uint8)
    _write(Path(path), image, "uint8")


def srgb_to_linear(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, dtype=np.float32)
    return np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4).astype(np.float32)


def linear_to_srgb(x: np.ndarray) -> np.ndarray:
    x = np.clip(np.asarray(x, dtype=np.float32), 0.0, None)
    return np.where(x <= 0.0031308, x * 12.92, 1.055 * x ** (1 / 2.4) - 0.055).astype(np.float32)


def write_exr(path: str | os.PathLike, image: np.ndarray, srgb: bool = False) -> None:
    """image: (H, W[, C]) float, written as 32-bit float EXR; `srgb=True` converts sRGB colour to linear."""
    image = srgb_to_linear(image) if srgb else image.astype(np.float32)
    _write(Path(path), image, "float")


def read_image(path: str | os.PathLike) -> np.ndarray:
    """(H, W, C): uint8 for 8-bit files (PNG, JPEG), float32 otherwise (16-bit PNG in [0, 1], EXR as stored)."""
    import OpenImageIO as oiio

    config = oiio.ImageSpec()
    config.attribute("oiio:UnassociatedAlpha", 1)
    inp = oiio.ImageInput.open(str(path), config)
    if inp is None:
        raise NFEError(f"cannot read image {path}: {oiio.geterror() or 'not an image file'}")
    try:
        spec = inp.spec()
        fmt = "uint8" if spec.format == oiio.TypeDesc("uint8") else "float"
        pixels = inp.read_image(0, 0, 0, spec.nchannels, fmt)
    finally:
        inp.close()
    if pixels is None:
        raise NFEError(f"cannot read image {path}: {oiio.geterror()}")
    return np.asarray(pixels).reshape(spec.height, spec.width, spec.nchannels)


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
    pixels = read_image(path)
    if np.issubdtype(pixels.dtype, np.integer):
        pixels = pixels.astype(np.float32) / np.iinfo(pixels.dtype).max
    return (pixels if pixels.ndim == 2 else pixels[..., :3].max(axis=-1)) > 0.5


def read_label_mask(path: str | os.PathLike, tolerance: float = 24.0) -> np.ndarray:
    """A palette-coloured mask file -> (H, W) uint8 labels (see `labels_from_colours`)."""
    return labels_from_colours(read_image(path), tolerance, what=str(path))
