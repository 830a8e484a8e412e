import os

import numpy as np
import pytest

from nfe_engine.errors import NFEError
from nfe_engine.formats.image_io import (
    colourise_labels,
    linear_to_srgb,
    read_image,
    read_label_mask,
    srgb_to_linear,
    write_exr,
    write_jpeg,
    write_png,
    write_render,
)


def test_png_8_and_16_bit_and_exr_round_trips(tmp_path):
    rng = np.random.default_rng(0)
    img8 = rng.integers(0, 256, (7, 5, 3), dtype=np.uint8)
    write_png(tmp_path / "a.png", img8)
    assert np.array_equal(read_image(tmp_path / "a.png"), img8)
    f = rng.random((7, 5, 3)).astype(np.float32)
    write_png(tmp_path / "b.png", f, bits=16)
    back = read_image(tmp_path / "b.png")
    assert back.dtype == np.float32 and np.abs(back - f).max() <= 0.5 / 65535 + 1e-7
    depth = rng.random((7, 5)).astype(np.float32) * 3
    write_exr(tmp_path / "d.exr", depth)
    assert np.array_equal(read_image(tmp_path / "d.exr")[..., 0], depth)
    write_exr(tmp_path / "c.exr", f, srgb=True)
    np.testing.assert_allclose(linear_to_srgb(read_image(tmp_path / "c.exr")), f, atol=1e-5)
    write_jpeg(tmp_path / "j.jpg", f)
    assert read_image(tmp_path / "j.jpg").shape == (7, 5, 3)


def test_srgb_transfer_is_inverted():
    x = np.linspace(0, 1, 101, dtype=np.float32)
    np.testing.assert_allclose(linear_to_srgb(srgb_to_linear(x)), x, atol=1e-6)


def test_label_masks_round_trip_snap_and_refuse_unknown_colours(tmp_path):
    labels = np.arange(15, dtype=np.uint8).repeat(4).reshape(6, 10)
    write_png(tmp_path / "m.png", colourise_labels(labels))
    assert np.array_equal(read_label_mask(tmp_path / "m.png"), labels)
    noisy = colourise_labels(labels).astype(np.int16) + 6  # e.g. a painted stroke slightly off
    write_png(tmp_path / "n.png", np.clip(noisy, 0, 255).astype(np.uint8))
    assert np.array_equal(read_label_mask(tmp_path / "n.png"), labels)
    odd = colourise_labels(labels)
    odd[2, 3] = (128, 64, 200)
    write_png(tmp_path / "o.png", odd)
    with pytest.raises(NFEError, match=r"\(128, 64, 200\) at \(x=3, y=2\)"):
        read_label_mask(tmp_path / "o.png")
    write_png(tmp_path / "g.png", labels)
    with pytest.raises(NFEError, match="found 1"):
        read_label_mask(tmp_path / "g.png")
    (tmp_path / "x.png").write_text("not an image")
    with pytest.raises(NFEError, match="cannot read image"):
        read_image(tmp_path / "x.png")


def test_outputs_written_together_land_all_or_none_with_the_usual_permissions(tmp_path):
    from nfe_engine.formats.atomic import atomic_group, check_output

    pixels = np.full((4, 4, 3), 0.5, np.float32)
    with pytest.raises(RuntimeError):
        with atomic_group() as claim:
            write_png(claim(tmp_path / "a.png"), pixels)
            claim(tmp_path / "b.json").write_text("{}")
            raise RuntimeError("the job failed after writing both")
    assert list(tmp_path.iterdir()) == []
    old = os.umask(0o022)
    try:
        with atomic_group() as claim:
            write_png(claim(tmp_path / "a.png"), pixels)
            claim(tmp_path / "b.json").write_text("{}")
    finally:
        os.umask(old)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.png", "b.json"]
    assert {oct(p.stat().st_mode & 0o777) for p in tmp_path.iterdir()} == {"0o644"}
    with pytest.raises(NFEError, match="named for two outputs"):
        with atomic_group() as claim:
            claim(tmp_path / "c.png")
            claim(tmp_path / "c.png")
    with pytest.raises(NFEError, match=r"cannot write image .*/d\.png"):  # the output's name, not its temporary's
        with atomic_group() as claim:
            write_png(claim(tmp_path / "d.png"), np.zeros((0, 0, 3), np.uint8))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.png", "b.json"]
    (tmp_path / "dir.png").mkdir()
    for path, needle in (
        (tmp_path / "dir.png", "it is a folder"),
        (tmp_path / "a.png" / "x.png", "is not a folder"),
        (tmp_path / "none" / "x.png", "does not exist"),
        (tmp_path / "x.jpg", "expected a .png"),
    ):
        with pytest.raises(NFEError, match=needle):
            check_output(path, (".png",))


def test_render_outputs_are_written_in_their_formats_all_or_none(tmp_path):
    rng = np.random.default_rng(1)
    result = {
        "rgb": rng.random((6, 6, 3)).astype(np.float32),
        "labels": rng.integers(0, 15, (6, 6)).astype(np.uint8),
        "depth": rng.random((6, 6)).astype(np.float32),
    }
    paths = {"rgb": tmp_path / "rgb.png", "labels": tmp_path / "labels.png", "depth": tmp_path / "depth.exr"}
    assert write_render(result, paths) == {k: str(v) for k, v in paths.items()}
    assert np.array_equal(read_label_mask(paths["labels"]), result["labels"])
    assert np.array_equal(read_image(paths["depth"])[..., 0], result["depth"])
    for p in paths.values():
        p.unlink()
    with pytest.raises(KeyError):  # an output the render did not make: nothing is left behind
        write_render(result, {"rgb": tmp_path / "rgb.png", "opacity": tmp_path / "opacity.png"})
    assert list(tmp_path.iterdir()) == []
