"""The synthetic world: determinism, consistency, the geometry/appearance split and oracle edits."""

import json

import numpy as np
import pytest

from nfe_engine.camera import Camera
from nfe_engine.cli import main
from nfe_engine.labels import LABEL_NAMES, label_index
from nfe_engine.synthetic.params import EDITS, combine, params_from_latent
from nfe_engine.synthetic.world import SyntheticWorld, world_latent

SIZE = 96


@pytest.fixture(scope="module")
def world():
    return SyntheticWorld()


def _render(world, params, yaw=0.0, pitch=0.0, supersample=2):
    return {k: v[0] for k, v in world.render([params], [Camera.orbit(yaw, pitch)], SIZE, supersample).items()}


def test_same_seed_renders_identically(world):
    a = world.render([world.params(seed=11)] * 2, [Camera.orbit(15, 5)] * 2, SIZE)
    for k in a:
        assert np.array_equal(a[k][0], a[k][1]), k
    b = _render(world, world.params(seed=11), 15, 5)
    assert np.array_equal(a["rgb"][0], b["rgb"])


def test_labels_are_consistent_with_depth_and_opacity(world):
    out = world.render([world.params(seed=s) for s in range(4)], [Camera.orbit(y, 0) for y in (-40, -10, 20, 40)], SIZE)
    labelled = out["labels"] > 0
    assert (out["opacity"][labelled] > 0).all() and (out["depth"][labelled] > 0).all()
    empty = out["opacity"] == 0
    assert (out["labels"][empty] == 0).all() and (out["depth"][empty] == 0).all()
    hit = out["depth"][out["opacity"] > 0.99]
    assert hit.min() > 2.0 and hit.max() < 3.4  # inside EG3D's ray range 2.25 .. 3.3
    assert out["rgb"].dtype == np.float32 and 0 <= out["rgb"].min() and out["rgb"].max() <= 1


def test_every_label_is_reachable(world):
    seen = set()
    necklace_seed = next(s for s in range(200) if params_from_latent(world_latent(s)).geometry["necklace"]["present"])
    configs = [
        world.params(seed=1, edits=("add_glasses", "add_earrings", "open_mouth")),
        world.params(seed=necklace_seed),
        world.params(seed=3, edits=("add_hat",)),
        world.params(seed=4),
    ]
    for p in configs:
        for yaw in (0, 45):
            seen |= set(np.unique(_render(world, p, yaw)["labels"]).tolist())
    missing = [LABEL_NAMES[i] for i in range(len(LABEL_NAMES)) if i not in seen]
    assert not missing, missing


def test_appearance_changes_no_label_depth_or_opacity_pixel(world):
    own = world.params(seed=21)
    styled = world.params(seed=21, appearance_of=22)
    a, b = _render(world, own, 25, 5), _render(world, styled, 25, 5)
    for k in ("labels", "depth", "opacity"):
        assert np.array_equal(a[k], b[k]), k
    assert np.abs(a["rgb"] - b["rgb"]).mean() > 0.02


def test_combine_is_the_latent_splice():
    za, zb = world_latent(5), world_latent(6)
    spliced = params_from_latent(np.concatenate([za[0, :96], zb[0, 96:]]))
    combined = combine(geometry_of=params_from_latent(za), appearance_of=params_from_latent(zb))
    assert spliced.to_json() == combined.to_json()


@pytest.mark.parametrize(
    "edit,labels,grows",
    [
        ("add_glasses", {"glasses"}, True),
        ("bigger_nose", {"nose"}, True),
        ("smaller_nose", {"nose"}, False),
        ("thicker_brows", {"brow"}, True),
        ("add_hat", {"hat"}, True),
        ("add_earrings", {"earring"}, True),
        ("hair_longer", {"hair"}, True),
        ("open_mouth", {"mouth", "lip", "skin", "neck", "background", "cloth", "hair"}, None),
    ],
)
def test_oracle_edits_change_only_the_intended_labels(world, edit, labels, grows):
    seed = 8
    base = world.params(seed=seed, edits=("remove_glasses", "remove_hat", "remove_earrings", "close_mouth"))
    base.geometry["hair"]["style"] = "short"
    edited = base.copy()
    EDITS[edit](edited)
    for yaw in (0, 30):
        # one sample per pixel, so that a changed pixel shows the parts themselves (no anti-aliasing)
        a, b = (_render(world, p, yaw, supersample=1)["labels"] for p in (base, edited))
        changed = a != b
        assert changed.any(), edit
        ids = list({label_index(n) for n in labels})
        stray = changed & ~(np.isin(a, ids) | np.isin(b, ids))
        assert not stray.any(), (edit, int(stray.sum()), set(a[stray].tolist()), set(b[stray].tolist()))
        if grows is not None:
            target = label_index(next(iter(labels)))
            assert ((b == target).sum() > (a == target).sum()) == grows
    if edit == "open_mouth":
        assert (b == label_index("mouth")).sum() > (a == label_index("mouth")).sum()


def test_head_is_framed_like_ffhq(world):
    scene = world.scenes([world.params(seed=2)])[0]
    head = scene.vertices[:4538]
    assert head.abs().max() < 0.5  # inside EG3D's box
    eyes = scene.eyes.mean(0)
    assert abs(float(eyes[0])) < 0.01 and 0.0 < float(eyes[1]) < 0.06  # eyes centred, just above the middle


def test_synth_cli_writes_the_four_files(tmp_path, capsys):
    assert (
        main(
            [
                "synth",
                "--seed",
                "3",
                "--edit",
                "add_glasses",
                "--appearance-of",
                "4",
                "--yaw",
                "20",
                "--size",
                "64",
                "--out",
                str(tmp_path),
                "--json",
            ]
        )
        == 0
    )
    result = json.loads(capsys.readouterr().out)
    assert {p.name for p in tmp_path.iterdir()} == {"rgb.png", "labels.png", "depth.exr", "params.json"}
    record = json.loads((tmp_path / "params.json").read_text())
    assert record["edits"] == ["add_glasses"] and record["geometry"]["glasses"]["present"] is True
    assert result["coverage"] > 0.2
    assert main(["synth", "--seed", "3", "--edit", "longer_nose", "--out", str(tmp_path)]) == 2
    assert "edits: hair_longer" in capsys.readouterr().err
