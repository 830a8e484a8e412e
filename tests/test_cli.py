"""The `nfe` command line: outputs, --json, and one-line errors with exit code 2."""

import argparse
import json
import subprocess
import sys

import numpy as np
import pytest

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


def test_an_eg3d_model_meshes_density_only_and_styles_with_a_warning(tmp_path, capsys):
    from .eg3d_tiny import SEED, eg3d_tiny_file

    model = ["--model", eg3d_tiny_file(tmp_path / "eg3d.safetensors")]
    a, b = tmp_path / "a.nfe", tmp_path / "b.nfe"
    assert main(["generate", *model, "--seed", str(SEED), "--out", str(a)]) == 0
    assert main(["generate", *model, "--seed", "2", "--out", str(b)]) == 0
    capsys.readouterr()
    head = tmp_path / "head.glb"
    args = ["mesh", str(a), *model, "--resolution", "48", "--texture-size", "64", "--uv-faces", "1000"]
    assert main([*args, "--out", str(head), "--json"]) == 0
    captured = capsys.readouterr()
    result = json.loads(captured.out)
    assert result["outputs"] == {"mesh": str(head)} and head.is_file()  # no label texture, no vertex labels
    assert result["mesh"]["labels"] is False and result["mesh"]["level"] == 10.0 and result["mesh"]["faces"] > 500
    (note,) = result["warnings"]
    assert "no geometry decoder" in note and "no part labels" in note and note in captured.err
    assert main([*args, "--level", "1e6", "--out", str(tmp_path / "none.glb")]) == 2
    err = capsys.readouterr().err
    assert "never reaches the surface level 1e+06" in err and "--level" in err and "Auto Level" in err
    assert main(["style", str(a), *model, "--appearance", str(b), "--out", str(tmp_path / "s.nfe"), "--json"]) == 0
    (note,) = json.loads(capsys.readouterr().out)["warnings"]
    assert "no disentangled decoders" in note and "geometry" in note and (tmp_path / "s.nfe").is_file()
    from nfe_engine.cli import build_parser

    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    helps = {c.dest: c.help for c in sub._choices_actions}
    assert "EG3D weights" in helps["style"] and "the geometry changes too, with a warning" in helps["style"]
    assert "density only, no labels" in helps["mesh"]
    level = next(a for a in sub.choices["mesh"]._actions if a.dest == "level")
    assert "10, as EG3D's shape extraction, for a model without a geometry decoder" in level.help


def test_precision_is_a_choice_of_every_command_that_runs_the_model(tmp_path, capsys):
    from nfe_engine.cli import build_parser

    parser = build_parser()
    for command in (
        ["generate", "--out", "f.nfe"],
        ["render", "f.nfe", "--out", "r.png"],
        ["edit", "f.nfe", "--mask", "m.png", "--out", "e.nfe"],
        ["invert", "p.png", "--out", "i.nfe"],
        ["mesh", "f.nfe", "--out", "m.glb"],
        ["worker"],
        ["bench", "edit"],
    ):
        assert parser.parse_args([*command, "--precision", "bf16"]).precision == "bf16", command
        assert parser.parse_args(command).precision == "auto", command
    face = tmp_path / "f.nfe"
    args = ["--model", "init:tiny", "--json"]
    assert main(["generate", "--out", str(face), "--precision", "fp32", *args]) == 0
    assert json.loads(capsys.readouterr().out)["precision"] == "fp32"
    images = {}
    for precision in ("fp32", "bf16"):
        out = tmp_path / f"{precision}.png"
        render = ["render", str(face), "--size", "64", "--no-jitter", "--out", str(out), *args]
        assert main([*render, "--precision", precision]) == 0
        assert json.loads(capsys.readouterr().out)["precision"] == precision
        images[precision] = read_image(out).astype(np.float32)
    difference = np.abs(images["fp32"] - images["bf16"])
    assert 0 < difference.mean() < 2.0  # bf16 super-resolution: the same image, not the same bits (0..255)
    assert main(["render", str(face), "--precision", "fp16", "--out", str(tmp_path / "x.png"), *args]) == 2
    assert "invalid choice: 'fp16'" in capsys.readouterr().err


def test_missing_weights_name_the_command_that_fetches_them(tmp_path, monkeypatch, capsys):
    """The weights folder missing (a fresh machine): the message says what is missing and the command, plainly."""
    from nfe_engine.errors import NFEError
    from nfe_engine.losses.lpips import LPIPS

    monkeypatch.setenv("NFE_DATA_DIR", str(tmp_path / "no_data"))
    with pytest.raises(NFEError) as caught:
        LPIPS.pretrained()
    message = str(caught.value)
    assert message.startswith("LPIPS weights are not installed: run `nfe weights fetch lpips_vgg16` once")
    assert "VGG16 backbone" not in message and "mask edits, photo inversion and training need them" in message
    assert main(["weights", "list", "--json"]) == 0  # the name in the message is one `nfe weights fetch` takes
    assert json.loads(capsys.readouterr().out)["lpips_vgg16"]["present"] is False


def test_loss_weights_are_options_over_their_defaults():
    """`--weight NAME=VALUE` sets one loss weight of a stage (the others keep their defaults); a name the
    stage has not, a non-number or a negative weight is refused by the parser."""
    import argparse

    from nfe_engine.cli_options import add_config_options, config_from_args
    from nfe_engine.training.configs import WorldTrainConfig

    parser = argparse.ArgumentParser(exit_on_error=False)
    add_config_options(parser, WorldTrainConfig)
    cfg = config_from_args(WorldTrainConfig, parser.parse_args(["--weight", "occupancy=1", "--weight", "lpips=0.5"]))
    defaults = WorldTrainConfig().weights
    assert cfg.weights == {**defaults, "occupancy": 1.0, "lpips": 0.5} and defaults["occupancy"] == 0.0
    assert config_from_args(WorldTrainConfig, parser.parse_args([])).weights == defaults
    for bad in ("fog=1", "occupancy", "occupancy=much", "occupancy=-1", "occupancy=inf"):
        with pytest.raises(argparse.ArgumentError):
            parser.parse_args(["--weight", bad])
