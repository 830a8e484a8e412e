"""Image and file output: PNG / EXR through OpenImageIO, every file written atomically.

Atomic = written to a temporary file in the target folder, then renamed over the target, so a
failed or cancelled job never leaves a half-written output.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path
from typing import Iterator

import numpy as np

from .errors import NFEError
from .labels import PALETTE


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yields a temporary path beside `path` (same suffix); renames it onto `path` if the block succeeds."""
    path = Path(path)
    if not path.parent.exists():
        raise NFEError(f"cannot write {path}: folder {path.parent} does not exist")
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=path.suffix, dir=path.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        os.replace(tmp, path)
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
    with atomic_path(path) as tmp:
        out = oiio.ImageOutput.create(str(tmp))
        if out is None or not out.open(str(tmp), spec):
            raise NFEError(f"cannot write image {path}: {oiio.geterror()}")
        ok = out.write_image(pixels)
        out.close()
        if not ok:
            raise NFEError(f"cannot write image {path}: {oiio.geterror()}")


def write_png(path: str | os.PathLike, image: np.ndarray) -> None:
    """image: (H, W[, C]) uint8, or float in [0, 1] (clipped and rounded)."""
    if image.dtype != np.uint8:
        image = np.round(np.clip(image, 0.0, 1.0) * 255.0).astype(np.uint8)
    _write(Path(path), image, "uint8")


def write_exr(path: str | os.PathLike, image: np.ndarray) -> None:
    """image: (H, W[, C]) float, written as 32-bit float EXR."""
    _write(Path(path), image.astype(np.float32), "float")


def read_image(path: str | os.PathLike) -> np.ndarray:
    """(H, W, C) array in the file's own type (uint8 for 8-bit PNG, float32 for EXR)."""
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
