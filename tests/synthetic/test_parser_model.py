"""The shipped face parser Theta (nfe_engine/weights/parser.safetensors) on held-out synthetic views."""

import json

import pytest
import torch

from nfe_engine.cli import main
from nfe_engine.evaluation.parser_eval import evaluate_parser
from nfe_engine.formats.image_io import read_label_mask, write_png
from nfe_engine.networks.face_parser import BiSeNet
from nfe_engine.synthetic.dataset import HELD_OUT_FIRST_SEED, render_views, sample_views
from nfe_engine.synthetic.world import SyntheticWorld
from nfe_engine.training.parser import EMBEDDED_PARSER, load_parser, save_parser


@pytest.fixture(scope="module")
def held_out():
    # the first 40 views of the held-out set (seeds 900000 ...) that `nfe train parser` reports on
    return render_views(SyntheticWorld(), sample_views(HELD_OUT_FIRST_SEED, 40), 256)


def test_shipped_parser_is_small_and_accurate_on_held_out_views(held_out):
    assert EMBEDDED_PARSER.stat().st_size < 5_000_000
    parser = load_parser()
    result = evaluate_parser(parser, held_out["rgb"], held_out["labels"])
    # the issue asserts 0.85 (measured 0.901 over the 200 held-out views, 0.9025 on these 40, docs/parsing.md;
    # 0.90 is its report target)
    assert result["miou"] > 0.85, result
    assert parser.net.detail_level == 2
    assert result["iou"]["skin"] > 0.85 and result["iou"]["hair"] > 0.9 and result["iou"]["background"] > 0.95


def test_segment_cli_writes_a_palette_mask(tmp_path, held_out, capsys):
    write_png(tmp_path / "face.png", held_out["rgb"][0])
    assert main(["segment", str(tmp_path / "face.png"), "--out", str(tmp_path / "mask.png"), "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    labels = read_label_mask(tmp_path / "mask.png")
    truth = held_out["labels"][0]
    assert labels.shape == truth.shape and (labels == truth).mean() > 0.85
    assert "skin" in result["labels"]


def test_train_parser_command_renders_trains_and_reports(tmp_path, capsys):
    out = tmp_path / "parser.safetensors"
    args = [
        "train",
        "parser",
        "--views",
        "8",
        "--held-out",
        "4",
        "--size",
        "64",
        "--steps",
        "2",
        "--cache",
        str(tmp_path / "cache"),
        "--out",
        str(out),
        "--json",
    ]
    assert main(args) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["steps"] == 2 and 0.0 <= result["eval"]["miou"] <= 1.0
    assert len(list((tmp_path / "cache").glob("*.npz"))) == 2  # rendered once, reused by a rerun
    parser = load_parser(out)
    assert parser.net.width == 0.25 and parser.input_size == 64 and parser.net.has_detail


def test_parser_training_starts_from_a_parser_without_the_detail_decoder(tmp_path, capsys):
    # a plain (public-layout) parser file: its weights are taken, the detail decoder starts fresh
    plain = tmp_path / "plain.safetensors"
    torch.manual_seed(1)
    save_parser(plain, BiSeNet(15, 0.25), 64)
    out = tmp_path / "parser.safetensors"
    args = [
        "train",
        "parser",
        "--views",
        "8",
        "--held-out",
        "4",
        "--size",
        "64",
        "--steps",
        "2",
        "--init",
        str(plain),
        "--cache",
        str(tmp_path / "cache"),
        "--out",
        str(out),
        "--json",
    ]
    assert main(args) == 0
    capsys.readouterr()
    start, trained = load_parser(plain).net.state_dict(), load_parser(out).net.state_dict()
    key = "cp.resnet.layer4.1.conv2.weight"  # two Adam steps move each weight by about 2 lr = 4e-3 at most
    assert (trained[key] - start[key]).abs().max() < 5e-3 and not torch.equal(trained[key], start[key])
    save_parser(plain, BiSeNet(15, 0.5), 64)
    assert main(args) == 2
    assert "width 0.5" in capsys.readouterr().err


def test_parser_learns_the_base_generators_images_labelled_by_the_world(tmp_path, capsys, monkeypatch):
    """`nfe train parser --base`: the base's images of its training heads join the world's renders, each
    paired with the world's labels of that head and camera; Theta is also measured on the base's images
    of held-out heads."""
    from dataclasses import replace

    import numpy as np
    from safetensors import safe_open

    from nfe_engine.camera import Camera
    from nfe_engine.formats.model_file import load_model
    from nfe_engine.synthetic.world import world_latent
    from nfe_engine.training import base as stage1
    from nfe_engine.training.parser import generator_views, resized_views
    from nfe_engine.training.view_sets import render_view_set

    base_file = "nfe_engine/weights/default_base.safetensors"
    monkeypatch.setattr(stage1, "TRAIN_DATA", str(tmp_path / "base_data"))
    monkeypatch.setattr(stage1, "EVAL_DATA", str(tmp_path / "eval_data"))
    monkeypatch.setattr(stage1, "EVAL_SET", replace(stage1.EVAL_SET, heads=1))
    out = tmp_path / "parser.safetensors"
    args = [
        "train",
        "parser",
        "--views",
        "4",
        "--held-out",
        "2",
        "--size",
        "64",
        "--steps",
        "1",
        "--base",
        base_file,
        "--heads",
        "2",
        "--cache",
        str(tmp_path / "cache"),
        "--out",
        str(out),
        "--json",
    ]
    assert main(args) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["eval_generator"]["images"] == 2 and 0.0 <= result["eval_generator"]["miou"] <= 1.0
    assert len(list((tmp_path / "cache").glob("generator_*.npz"))) == 2  # training heads and held-out heads, once each
    with safe_open(str(out), framework="pt") as f:
        assert json.loads(f.metadata()["extra"])["images"] == 4 + 2 * 4  # the world's 4 renders and the base's 8 images

    data = render_view_set(replace(stage1.TRAIN_SET, heads=2), tmp_path / "base_data")
    G = load_model(base_file)[0]
    heard = []
    rgb, labels = generator_views(G, data, batch=3, log=heard.append)
    assert [h.split(" (")[0] for h in heard] == [
        f"parser: G's images {n}/8" for n in (3, 6, 8)
    ]  # each tenth passed, once
    assert (
        rgb.shape == (8, 128, 128, 3)
        and rgb.dtype == np.uint8
        and np.array_equal(labels, data["labels"].reshape(8, 128, 128))
    )
    frontal = torch.from_numpy(Camera.frontal().label())[None].float()
    for h, v in ((0, 2), (1, 1)):  # by hand: head h's latent, mapped frontally, at view v's camera, is image 4 h + v
        with torch.no_grad():
            ws = G.mapping(torch.from_numpy(world_latent(int(data["seeds"][h])).reshape(1, -1)).float(), frontal)
            image = G(ws, torch.from_numpy(data["cameras"][h, v])[None].float(), jitter=False)["image"]
        own = ((image.clamp(-1, 1)[0].permute(1, 2, 0) * 0.5 + 0.5) * 255).round().numpy()
        errors = np.abs(rgb.astype(float) - own).reshape(8, -1).max(1)
        assert errors[4 * h + v] <= 1 and np.delete(errors, 4 * h + v).min() > 1

    big_rgb, big_labels = resized_views(rgb, labels, 256)
    assert big_rgb.shape == (8, 256, 256, 3) and np.array_equal(big_labels[:, ::2, ::2], labels)
    for change, message in (
        (("--heads", "2001"), "was trained on 2000 heads; give 1 to 2000"),
        (("--base", str(tmp_path / "missing.safetensors")), "does not exist"),
        (("--base", str(tmp_path / "ffhq.pkl")), "an EG3D pickle has none"),
    ):
        wrong = list(args)
        wrong[wrong.index(change[0]) + 1] = change[1]
        assert main(wrong) == 2
        assert message in capsys.readouterr().err
    no_base = args[: args.index("--base")] + args[args.index("--base") + 2 :]
    assert main(no_base) == 2
    assert "it needs --base" in capsys.readouterr().err


def test_the_teacher_of_a_model_is_found_by_its_recorded_digest():
    from nfe_engine.formats.model_file import file_digest
    from nfe_engine.training.parser import EMBEDDED_TEACHER, teacher_of

    meta = lambda digest: {"extra": json.dumps({"config": {"parser_digest": digest}})}  # noqa: E731
    assert teacher_of(meta(file_digest(EMBEDDED_PARSER))) == EMBEDDED_PARSER
    assert teacher_of(meta("0123456789ab")) is None and teacher_of({}) is None
    if EMBEDDED_TEACHER.is_file():
        assert teacher_of(meta(file_digest(EMBEDDED_TEACHER))) == EMBEDDED_TEACHER
