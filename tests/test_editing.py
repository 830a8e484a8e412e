"""Mask-guided editing and style transfer on the tiny preset (untrained weights: behaviour, not quality)."""

import dataclasses
import json

import numpy as np
import pytest

from nfe_engine.camera import Camera
from nfe_engine.cli import main
from nfe_engine.editing.mask_edit import edit_warnings, painted_iou
from nfe_engine.errors import Cancelled, NFEError
from nfe_engine.face import Face
from nfe_engine.formats.image_io import colourise_labels, write_png
from nfe_engine.labels import label_index

CAM = Camera.orbit(20, 5)


def _target(engine, face, camera=CAM):
    labels = engine.render(face, camera, 64, ("labels",), jitter=False)["labels"]
    target = labels.copy()
    target[8:24, 16:48] = label_index("hair")
    target[40:52, 24:40] = label_index("lip")
    return labels, target


def test_style_keeps_geometry_exactly_and_mix_interpolates(tiny_engine):
    a, b = tiny_engine.generate(seed=1), tiny_engine.generate(seed=2)
    styled = tiny_engine.style(a, b)
    outs = ("rgb", "labels", "depth", "opacity")
    ra = tiny_engine.render(a, CAM, 64, outs, jitter=False)
    rs = tiny_engine.render(styled, CAM, 64, outs, jitter=False)
    for name in ("labels", "depth", "opacity"):
        np.testing.assert_array_equal(ra[name], rs[name])
    assert np.abs(ra["rgb"] - rs["rgb"]).max() > 1e-3
    own = tiny_engine.style(a, b, mix=0.0)
    np.testing.assert_array_equal(tiny_engine.render(own, CAM, 64, ("rgb",), jitter=False)["rgb"], ra["rgb"])
    assert styled.history[-1] == {"op": "style", "appearance_seed": 2, "mix": 1.0}


def test_edit_moves_the_mask_toward_the_target_and_records_history(tiny_engine):
    face = tiny_engine.generate(seed=3)
    before, target = _target(tiny_engine, face)
    losses = []
    edited = tiny_engine.edit(
        face,
        CAM,
        target,
        steps=4,
        size=64,
        lr=0.05,
        progress=lambda s, n, step_losses: losses.append(step_losses["ce"]),
    )
    assert len(losses) == 4 and losses[-1] < losses[0]
    assert edited.history[-1]["op"] == "edit" and edited.history[-1]["steps"] == 4
    assert "hair" in edited.history[-1]["labels"]
    assert set(edited.history[-1]["iou"]) == {"hair", "lip"} and all(
        0 <= v <= 1 for v in edited.history[-1]["iou"].values()
    )
    assert edited.appearance.mean.equal(face.appearance.mean) and edited.appearance.std.equal(face.appearance.std)
    assert not edited.ws.equal(face.ws)
    again = tiny_engine.edit(edited, CAM, target, steps=1, size=64)  # edits stack up in the history
    assert [h["op"] for h in again.history] == ["generate", "edit", "edit"]


def test_edits_and_styles_of_a_face_from_another_model_are_this_models(tiny_engine):
    face = dataclasses.replace(tiny_engine.generate(seed=3), model_id="tiny:0123abcd")
    _, target = _target(tiny_engine, face)
    for made in (tiny_engine.edit(face, CAM, target, steps=1, size=64), tiny_engine.style(face, face)):
        assert made.model_id == tiny_engine.model_id and made.history[-1]["from_model"] == "tiny:0123abcd"
        assert tiny_engine.foreign_face(made) is None
    assert "from_model" not in tiny_engine.style(tiny_engine.generate(seed=3), face).history[-1]


def test_edit_cancel_and_bad_masks(tiny_engine):
    face = tiny_engine.generate(seed=4)
    ws = face.ws.clone()
    before, target = _target(tiny_engine, face)
    with pytest.raises(Cancelled):
        tiny_engine.edit(face, CAM, target, steps=5, size=64, cancel=lambda: True)
    assert face.ws.equal(ws)
    with pytest.raises(NFEError, match="nothing to edit"):
        tiny_engine.edit(face, CAM, before, steps=1, size=64)
    with pytest.raises(NFEError, match="0..14"):
        tiny_engine.edit(face, CAM, np.full((64, 64), 20, np.uint8), steps=1, size=64)
    with pytest.raises(NFEError, match="single-channel"):  # (the edit's own check, before any resizing)
        tiny_engine.edit(face, CAM, np.zeros((48, 48, 3), np.uint8), steps=1, size=64)
    with pytest.raises(NFEError, match="8 to 4096 pixels"):
        tiny_engine.edit(face, CAM, np.zeros((4, 4), np.uint8), steps=1, size=64)
    with pytest.raises(NFEError, match="must be square"):
        tiny_engine.edit(face, CAM, target[:, :48], steps=1, size=64)
    with pytest.raises(NFEError, match="region of interest is empty"):
        tiny_engine.edit(face, CAM, target, np.zeros((64, 64), bool), steps=1, size=64)
    with pytest.raises(NFEError, match="at least 1"):
        tiny_engine.edit(face, CAM, target, steps=0, size=64)


def test_painted_iou_and_the_warning_for_what_an_edit_could_not_draw():
    hair, nose, skin = label_index("hair"), label_index("nose"), label_index("skin")
    before = np.full((4, 4), skin, np.uint8)
    target = before.copy()
    target[0, :] = hair  # 4 painted hair pixels
    target[3, 0] = nose  # 1 painted nose pixel
    after = before.copy()
    after[0, :3] = hair
    after[1, 0] = hair  # 3 of 4 drawn, one spilled: IoU 3/5; the nose not drawn: 0
    roi = np.ones((4, 4), bool)
    iou = painted_iou(target, before, after, roi)
    assert iou == {"nose": 0.0, "hair": 0.6}
    roi[1, 0] = False  # the spill is outside the region, so not counted
    assert painted_iou(target, before, after, roi)["hair"] == 0.75
    (note,) = edit_warnings({"op": "edit", "iou": iou})
    before[1, :] = target[1, :] = (
        hair  # hair already there beside the stroke, and the edit drew nothing: 0, not the old hair's share
    )
    assert painted_iou(target, before, before, np.ones((4, 4), bool)) == {"hair": 0.0, "nose": 0.0}
    assert "nose at IoU 0.00" in note and edit_warnings({"op": "edit"}) == []


def test_cli_edit_and_style(tmp_path, tiny_engine, capsys):
    assert main(["generate", "--model", "init:tiny", "--seed", "5", "--out", str(tmp_path / "a.nfe")]) == 0
    assert main(["generate", "--model", "init:tiny", "--seed", "6", "--out", str(tmp_path / "b.nfe")]) == 0
    face = Face.load(tmp_path / "a.nfe")
    _, target = _target(tiny_engine, face, Camera.orbit(10, 0))
    big = np.repeat(np.repeat(target, 3, axis=0), 3, axis=1)  # another size: resized with nearest
    write_png(tmp_path / "mask.png", colourise_labels(big))
    capsys.readouterr()
    assert (
        main(
            [
                "edit",
                str(tmp_path / "a.nfe"),
                "--model",
                "init:tiny",
                "--mask",
                str(tmp_path / "mask.png"),
                "--yaw",
                "10",
                "--steps",
                "2",
                "--out",
                str(tmp_path / "edited.nfe"),
                "--json",
            ]
        )
        == 0
    )
    result = json.loads(capsys.readouterr().out)
    assert result["edit"] == Face.load(tmp_path / "edited.nfe").history[-1] and result["edit"]["op"] == "edit"
    assert result.get("warnings", []) == edit_warnings(result["edit"])
    assert (
        main(
            [
                "style",
                str(tmp_path / "a.nfe"),
                "--model",
                "init:tiny",
                "--appearance",
                str(tmp_path / "b.nfe"),
                "--mix",
                "0.5",
                "--out",
                str(tmp_path / "s.nfe"),
            ]
        )
        == 0
    )
    assert Face.load(tmp_path / "s.nfe").history[-1]["mix"] == 0.5
    assert (
        main(
            [
                "style",
                str(tmp_path / "a.nfe"),
                "--model",
                "init:tiny",
                "--appearance",
                str(tmp_path / "b.nfe"),
                "--mix",
                "2",
                "--out",
                str(tmp_path / "s2.nfe"),
            ]
        )
        == 2
    )
    write_png(tmp_path / "bad.png", np.full((8, 8, 3), 0.5, np.float32))
    assert (
        main(
            [
                "edit",
                str(tmp_path / "a.nfe"),
                "--model",
                "init:tiny",
                "--mask",
                str(tmp_path / "bad.png"),
                "--out",
                str(tmp_path / "e2.nfe"),
            ]
        )
        == 2
    )
    assert not (tmp_path / "e2.nfe").exists()
