"""Non-finite and absurd values, and images too large: refused on the way in (photos, masks, images to
segment; sizes from the file's header, before its pixels or the model are read) and on the way out (no
NaN or infinite face, image or mesh is written), in one line, the old files byte for byte."""

from __future__ import annotations

import time

import numpy as np
import pytest
import torch

from nfe_engine.errors import NFEError
from nfe_engine.formats.image_io import _write, write_exr, write_jpeg, write_png

from .conftest import TINY, leftovers, memory_cap, old_files, png_header, snapshot

# ---------------------------------------------------------------------------------------------- non-finite in
NON_FINITE = {"NaN": float("nan"), "infinite": float("inf"), "minus infinite": float("-inf")}


def _exr(path, value, size=64):
    image = np.full((size, size, 3), 0.5, np.float32)
    image[3, 5] = value
    _write(path, image, "float")  # the writer's own check (write_exr refuses NaN) bypassed: a hostile file
    return path


def _command(kind, tmp_path, face_file, image):
    out = tmp_path / "out"
    return {
        "invert": ("invert", *TINY, image, "--out", out / "keep.nfe"),
        "segment": ("segment", image, "--out", out / "keep.png"),
        "edit mask": ("edit", *TINY, face_file, "--mask", image, "--out", out / "keep.nfe"),
        "edit roi": ("edit", *TINY, face_file, "--mask", image, "--roi", image, "--out", out / "keep.nfe"),
    }[kind]


KINDS = ("invert", "segment", "edit mask", "edit roi")


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("value", sorted(NON_FINITE))
def test_non_finite_images_are_refused_on_the_way_in(nfe, tmp_path, face_file, kind, value):
    image = _exr(tmp_path / "image.exr", NON_FINITE[value])
    before = old_files(tmp_path, "out/keep.nfe", "out/keep.png")
    nfe(*_command(kind, tmp_path, face_file, image)).assert_one_line("NaN or infinite", "accepted: finite")
    assert snapshot(tmp_path) == before and not leftovers(tmp_path)


# ---------------------------------------------------------------------------------------------- sizes
SIZES = {"8192²": (8192, 8192), "4097 wide": (4097, 16), "4097 high": (16, 4097), "100000 x 1": (100000, 1)}
PHOTO_SIZES = {"8193²": (8193, 8193), "100000 x 1": (100000, 1), "1 x 65535": (1, 65535)}


@pytest.mark.parametrize("kind", ("segment", "edit mask", "edit roi"))
@pytest.mark.parametrize("size", sorted(SIZES))
def test_oversized_masks_and_images_are_refused_from_their_header(nfe, tmp_path, face_file, kind, size):
    image = tmp_path / "big.png"
    image.write_bytes(png_header(*SIZES[size]))
    if kind == "edit roi":  # the mask is fine: the region is too large
        write_png(tmp_path / "mask.png", np.zeros((64, 64, 3), np.uint8))
        args = ("edit", *TINY, face_file, "--mask", tmp_path / "mask.png", "--roi", image)
        args += ("--out", tmp_path / "out/keep.nfe")
    else:
        args = _command(kind, tmp_path, face_file, image)
    before = old_files(tmp_path, "out/keep.nfe", "out/keep.png")
    start = time.perf_counter()
    with memory_cap(2**30):
        nfe(*args).assert_one_line("accepted: 1 to 4096 pixels a side")
    assert time.perf_counter() - start < 10
    assert snapshot(tmp_path) == before and not leftovers(tmp_path)


@pytest.mark.parametrize("size", sorted(PHOTO_SIZES))
def test_oversized_photos_are_refused_before_the_model_is_loaded(nfe, tmp_path, size):
    photo = tmp_path / "big.png"
    photo.write_bytes(png_header(*PHOTO_SIZES[size]))
    before = old_files(tmp_path, "out/keep.nfe")
    with memory_cap(2**30):
        nfe("invert", "--model", "/no/model.safetensors", photo, "--out", tmp_path / "out/keep.nfe").assert_one_line(
            "photo", "accepted: 1 to 8192 pixels a side"
        )
    assert snapshot(tmp_path) == before and not leftovers(tmp_path)


# ---------------------------------------------------------------------------------------------- mesh scale
@pytest.mark.parametrize("scale", ["1e308", "1e7", "1e-7"])
def test_mesh_scale_is_bounded(nfe, tmp_path, face_file, scale):
    before = old_files(tmp_path, "keep.glb")
    nfe("mesh", *TINY, face_file, "--out", tmp_path / "keep.glb", "--scale", scale).assert_one_line(
        "scale must be a number from 1e-06 to 1e+06"
    )
    assert snapshot(tmp_path) == before and not leftovers(tmp_path)


# ---------------------------------------------------------------------------------------------- non-finite out
def _refused_write(tmp_path, names, write, needle):
    before = old_files(tmp_path, *names)
    with pytest.raises(NFEError) as refused:
        write()
    message = str(refused.value)
    assert "\n" not in message and needle in message, message
    assert snapshot(tmp_path) == before and not leftovers(tmp_path)


def _image(value, dtype=np.float32):
    image = np.full((16, 16, 3), 0.5, dtype)
    image[2, 2, 1] = value
    return image


@pytest.mark.parametrize("value", sorted(NON_FINITE))
@pytest.mark.parametrize("writer", ["png", "png16", "jpeg"])
def test_no_non_finite_image_is_written(tmp_path, writer, value):
    path = tmp_path / ("keep.jpg" if writer == "jpeg" else "keep.png")
    write = {
        "png": lambda: write_png(path, _image(NON_FINITE[value])),
        "png16": lambda: write_png(path, _image(NON_FINITE[value]), bits=16),
        "jpeg": lambda: write_jpeg(path, _image(NON_FINITE[value])),
    }[writer]
    _refused_write(tmp_path, [path.name], write, "NaN or infinite")


def test_depth_may_hold_infinity_but_not_nan(tmp_path):
    write_exr(tmp_path / "depth.exr", _image(np.inf)[..., 0])
    _refused_write(tmp_path, ["keep.exr"], lambda: write_exr(tmp_path / "keep.exr", _image(np.nan)), "NaN")


FACE_VALUES = {
    "ws NaN": ("ws", np.nan),
    "ws 3e38": ("ws", 3e38),
    "std infinite": ("std", np.inf),
    "tuning NaN": ("tuning", np.nan),
}


@pytest.mark.parametrize("case", sorted(FACE_VALUES))
def test_no_non_finite_face_is_written(tmp_path, face_file, case):
    from nfe_engine.face import Face
    from nfe_engine.model.disentangle import AppearanceStats

    face = Face.load(face_file)
    part, value = FACE_VALUES[case]
    if part == "ws":
        face.ws = torch.full_like(face.ws, value)
    elif part == "std":
        face.appearance = AppearanceStats(face.appearance.mean, torch.full_like(face.appearance.std, value))
    else:
        face.tuning = {"w": torch.tensor([value])}
    _refused_write(tmp_path, ["keep.nfe"], lambda: face.save(tmp_path / "keep.nfe"), "was not written")


@pytest.mark.parametrize("suffix", [".glb", ".obj", ".ply"])
@pytest.mark.parametrize("field", ["vertices", "normals", "uvs"])
def test_no_non_finite_mesh_is_written(tmp_path, head_mesh, suffix, field):
    import dataclasses

    from nfe_engine.mesh.export import companions, export

    values = getattr(head_mesh, field).copy()
    values[0, 0] = np.inf if field == "vertices" else np.nan
    mesh = dataclasses.replace(head_mesh, **{field: values})
    names = [f"keep{suffix}"] + [p.name for p in companions(tmp_path / f"keep{suffix}").values()]
    _refused_write(tmp_path, names, lambda: export(mesh, tmp_path / f"keep{suffix}"), "NaN or infinite")


def test_sphere_mesh_is_written_when_finite(tmp_path, head_mesh):
    """The check refuses only what is not finite: the same mesh, untouched, is written."""
    from nfe_engine.mesh.export import export

    assert export(head_mesh, tmp_path / "ok.glb")["mesh"]


# ---------------------------------------------------------------------------------------------- cancel
@pytest.mark.parametrize("operation", ["edit", "invert"])
def test_a_cancel_stops_a_job_between_its_first_stages(tmp_path, face_file, photo_file, operation):
    """A cancel that arrives while the inputs are read stops the job before the model is loaded."""
    from nfe_engine import operations
    from nfe_engine.errors import Cancelled

    def engine():
        raise AssertionError("the model was loaded after the cancel")

    write_png(tmp_path / "mask.png", np.zeros((64, 64, 3), np.uint8))
    before = old_files(tmp_path, "out/keep.nfe")
    job = operations.Job(cancelled=lambda: True)
    out = str(tmp_path / "out/keep.nfe")
    with pytest.raises(Cancelled, match="cancelled; nothing was written"):
        if operation == "edit":
            operations.edit(engine, str(face_file), str(tmp_path / "mask.png"), None, out, job=job)
        else:
            operations.invert(engine, str(photo_file), out, job=job)
    assert snapshot(tmp_path) == before and not leftovers(tmp_path)
