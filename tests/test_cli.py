"""The `nfe` command line: outputs, --json, and one-line errors with exit code 2."""

import json
import subprocess
import sys

import numpy as np

from nfe_engine.cli import main
from nfe_engine.formats.image_io import read_image
from nfe_engine.labels import PALETTE


def test_generate_then_render_writes_all_outputs(tmp_path, capsys):
    face = tmp_path / "face.nfe"
    assert main(["generate", "--model", "init:tiny", "--seed", "7", "--out", str(face), "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["outputs"]["face"] == str(face) and face.is_file()
    args = [
        "render",
        str(face),
        "--model",
        "init:tiny",
        "--yaw",
        "25",
        "--pitch",
        "-5",
        "--size",
        "64",
        "--out",
        str(tmp_path / "rgb.png"),
        "--labels",
        str(tmp_path / "labels.png"),
        "--depth",
        str(tmp_path / "depth.exr"),
        "--raw",
        str(tmp_path / "raw.png"),
        "--json",
    ]
    assert main(args) == 0
    result = json.loads(capsys.readouterr().out)
    assert set(result["outputs"]) == {"rgb", "labels", "depth", "raw"} and "warnings" not in result
    assert read_image(tmp_path / "rgb.png").shape == (64, 64, 3)
    labels = read_image(tmp_path / "labels.png")
    palette = {tuple(c) for c in PALETTE}
    assert {tuple(p) for p in labels.reshape(-1, 3)} <= palette
    depth = read_image(tmp_path / "depth.exr")
    assert depth.shape == (64, 64, 1) and depth.dtype == np.float32 and 2.0 < float(depth.mean()) < 3.5


def test_errors_are_one_line_with_exit_code_2(tmp_path):
    def run(*args):
        return subprocess.run([sys.executable, "-m", "nfe_engine", *args], capture_output=True, text=True)

    for args, needle in (
        (
            ["render", str(tmp_path / "missing.nfe"), "--model", "init:tiny", "--out", str(tmp_path / "x.png")],
            "does not exist",
        ),
        (["generate", "--model", "init:tiny", "--out", str(tmp_path / "nofolder" / "f.nfe")], "does not exist"),
        (["generate", "--model", "init:nope", "--out", str(tmp_path / "f.nfe")], "accepted: ffhq512"),
        (["generate", "--seed", "abc", "--out", "f.nfe"], "expected a seed"),
        (["render", "f.nfe", "--out", "x.jpg", "--model", "init:tiny"], "expected a .png"),
    ):
        proc = run(*args)
        assert proc.returncode == 2, (args, proc.stderr)
        lines = proc.stderr.strip().splitlines()
        assert len(lines) == 1 and needle in lines[0], proc.stderr
        assert "Traceback" not in proc.stderr


def test_bad_values_and_outputs_are_refused_before_any_work(tmp_path, capsys):
    face, mask = tmp_path / "f.nfe", tmp_path / "m.png"
    assert main(["generate", "--model", "init:tiny", "--out", str(face)]) == 0
    (tmp_path / "folder.nfe").mkdir()
    capsys.readouterr()
    tiny = ["--model", "init:tiny"]
    for args, needle in (
        (["render", str(face), "--pitch", "90", "--out", str(tmp_path / "r.png")], "strictly between -90 and 90"),
        (["render", str(face), "--fov", "0", "--out", str(tmp_path / "r.png")], "field of view"),
        (["render", str(face), "--size", "0", "--out", str(tmp_path / "r.png")], "between 8 and 4096"),
        (
            ["render", str(face), "--out", str(tmp_path / "r.png"), "--labels", str(tmp_path / "none" / "l.png")],
            "does not exist",
        ),
        (["generate", "--truncation", "nan", "--out", str(tmp_path / "g.nfe")], "truncation"),
        (["generate", "--seed", "-1", "--out", str(tmp_path / "g.nfe")], "expected a seed"),
        (["generate", "--out", str(tmp_path / "g.png")], "expected a .nfe"),
        (["generate", "--out", str(tmp_path / "folder.nfe")], "it is a folder"),
        (["edit", str(face), "--mask", str(mask), "--steps", "0", "--out", str(tmp_path / "e.nfe")], "at least 1"),
        (["edit", str(face), "--mask", str(mask), "--out", str(tmp_path / "none" / "e.nfe")], "does not exist"),
        (["invert", str(mask), "--w-steps", "-1", "--out", str(tmp_path / "i.nfe")], "at least 1"),
        (["mesh", str(face), "--uv-faces", "5", "--out", str(tmp_path / "m.glb")], "at least 500"),
        (["mesh", str(face), "--scale", "0", "--out", str(tmp_path / "m.glb")], "positive number"),
        (["synth", "--out", str(face)], "is a file"),
        (
            ["train", "nfe", "--base", str(face), "--heads", "10", "--out", str(tmp_path / "run")],
            "unrecognized arguments: --heads",
        ),
    ):
        assert main([*args, *tiny] if args[0] not in ("synth", "train") else args) == 2, args
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and needle in err[0], (args, err)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f.nfe", "folder.nfe"]  # nothing written by any of them


def test_render_refuses_a_face_from_another_model(tmp_path, capsys):
    face = tmp_path / "face.nfe"
    assert main(["generate", "--model", "init:tiny", "--out", str(face)]) == 0
    code = main(["render", str(face), "--model", "init:ffhq512", "--out", str(tmp_path / "x.png")])
    assert code == 2
    assert "expects (1, 14, 512)" in capsys.readouterr().err


def test_a_face_from_another_model_of_the_same_shapes_renders_with_a_warning(tmp_path, capsys):
    import dataclasses

    from nfe_engine.face import Face

    face = tmp_path / "face.nfe"
    assert main(["generate", "--model", "init:tiny", "--out", str(face)]) == 0
    dataclasses.replace(Face.load(face), model_id="tiny:0123abcd").save(face)  # as an earlier model file made it
    capsys.readouterr()
    assert (
        main(["render", str(face), "--model", "init:tiny", "--size", "32", "--out", str(tmp_path / "x.png"), "--json"])
        == 0
    )
    captured = capsys.readouterr()
    (note,) = json.loads(captured.out)["warnings"]
    assert "tiny:0123abcd" in note and "init:tiny:seed0" in note
    assert captured.err.strip() == f"nfe: warning: {note}" and (tmp_path / "x.png").is_file()
    assert main(["render", str(face), "--model", "init:tiny", "--size", "32", "--out", str(tmp_path / "x.png")]) == 0
    captured = capsys.readouterr()  # without --json the warning is on stderr alone, not printed again
    assert "warning" not in captured.out and captured.err.count("nfe: warning:") == 1


def test_convert_writes_a_loadable_model(tmp_path, capsys):
    from nfe_engine.engine import Engine
    from nfe_engine.model.config import preset
    from nfe_engine.model.generator import TriPlaneGenerator

    from .eg3d_pickle_writer import write_network_pickle

    write_network_pickle(tmp_path / "net.pkl", TriPlaneGenerator(preset("nfe_ffhq64")), neural_rendering_resolution=64)
    assert main(["convert", str(tmp_path / "net.pkl"), str(tmp_path / "out"), "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    engine = Engine.load(result["outputs"]["model"])
    assert engine.cfg.name == "nfe_ffhq64" and engine.cfg.rendering.neural_rendering_resolution == 64
    assert engine.model_id == Engine.load(tmp_path / "net.pkl").model_id  # the pickle's faces are the converted model's


def test_bench_edit_times_a_real_edit(capsys):
    """`nfe bench edit` paints the hair band on the default model's face and runs the edit's steps."""
    assert main(["bench", "edit", "--steps", "2", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["steps"] == 2 and result["painted_pixels"] > 50 and result["seconds"] > 0
    assert result["model"].startswith("tiny_nfe:")
