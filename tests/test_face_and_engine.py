"""The public API: seeds, the plane cache, the CAM through the engine, and face files."""

import numpy as np
import pytest
import torch

from nfe_engine.camera import Camera
from nfe_engine.engine import Engine, seed_latent
from nfe_engine.errors import NFEError
from nfe_engine.face import Face


def test_seed_gives_eg3d_latent_conditioned_on_frontal_camera(tiny_engine):
    face = tiny_engine.generate(seed=42, truncation=0.7)
    z = np.random.RandomState(42).randn(1, 128)
    np.testing.assert_array_equal(seed_latent(42, 128), z)
    g = tiny_engine.generator
    c = torch.from_numpy(Camera.frontal().label())[None]
    with torch.no_grad():
        ws = g.mapping(torch.from_numpy(z).float(), c, 0.7, 14)
    assert torch.equal(face.ws, ws)
    assert face.seed == 42 and face.history[0]["op"] == "generate"
    assert torch.equal(tiny_engine.generate(seed=42, truncation=0.7).ws, face.ws)


def test_new_views_and_appearances_reuse_cached_planes(tiny_engine):
    a = tiny_engine.generate(seed=1)
    b = tiny_engine.generate(seed=2)
    runs = tiny_engine.synthesis_runs
    for yaw in (0, 20, -30):
        tiny_engine.render(a, Camera.orbit(yaw, 0), outputs=("rgb", "labels"))
    tiny_engine.render(a, Camera.frontal(), appearance=b)
    tiny_engine.planes(a, appearance=b)
    assert tiny_engine.synthesis_runs == runs


def test_render_outputs_have_documented_shapes_and_ranges(tiny_engine):
    face = tiny_engine.generate(seed=3)
    out = tiny_engine.render(
        face, Camera.orbit(15, 5), size=96, outputs=("rgb", "rgb_raw", "labels", "logits", "depth", "opacity")
    )
    assert out["rgb"].shape == (96, 96, 3) and out["rgb"].dtype == np.float32
    assert 0 <= out["rgb"].min() and out["rgb"].max() <= 1
    assert out["rgb_raw"].shape == (32, 32, 3)
    assert out["labels"].shape == (96, 96) and out["labels"].dtype == np.uint8 and out["labels"].max() < 15
    assert out["logits"].shape == (15, 96, 96)
    assert out["depth"].shape == out["opacity"].shape == (96, 96)
    np.testing.assert_array_equal(out["labels"], out["logits"].argmax(0))


def test_render_is_deterministic_per_seed_and_without_jitter(tiny_engine):
    face = tiny_engine.generate(seed=4)
    cam = Camera.orbit(10, 0)
    a = tiny_engine.render(face, cam, seed=5)["rgb"]
    assert np.array_equal(a, tiny_engine.render(face, cam, seed=5)["rgb"])
    assert not np.array_equal(a, tiny_engine.render(face, cam, seed=6)["rgb"])
    assert np.array_equal(
        tiny_engine.render(face, cam, jitter=False, seed=1)["rgb"],
        tiny_engine.render(face, cam, jitter=False, seed=2)["rgb"],
    )


def test_geometry_outputs_unchanged_by_another_faces_appearance(tiny_engine):
    a, b = tiny_engine.generate(seed=5), tiny_engine.generate(seed=6)
    cam = Camera.orbit(-20, 5)
    keys = ("labels", "logits", "depth", "opacity", "rgb")
    own = tiny_engine.render(a, cam, outputs=keys)
    styled = tiny_engine.render(a, cam, outputs=keys, appearance=b)
    for k in ("labels", "logits", "depth", "opacity"):
        assert np.array_equal(own[k], styled[k]), k
    assert not np.allclose(own["rgb"], styled["rgb"])


def test_face_file_round_trip_is_bit_exact(tmp_path, tiny_engine):
    face = tiny_engine.generate(seed=8, truncation=0.5)
    face.history.append({"op": "note", "text": "ünïcode"})
    path = tmp_path / "f.nfe"
    face.save(path)
    back = Face.load(path)
    assert torch.equal(back.ws, face.ws)
    assert torch.equal(back.appearance.mean, face.appearance.mean) and torch.equal(
        back.appearance.std, face.appearance.std
    )
    assert (back.model_id, back.seed, back.truncation, back.history) == (face.model_id, 8, 0.5, face.history)
    assert np.array_equal(
        tiny_engine.render(back, Camera.frontal())["rgb"], tiny_engine.render(face, Camera.frontal())["rgb"]
    )


def test_failed_save_keeps_the_previous_file(tmp_path, tiny_engine, monkeypatch):
    face = tiny_engine.generate(seed=9)
    path = tmp_path / "f.nfe"
    face.save(path)
    before = path.read_bytes()
    import nfe_engine.face as face_module

    def broken(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(face_module, "save", broken)
    with pytest.raises(NFEError, match=r"cannot write .*f\.nfe: the disk is full .*f\.nfe is as it was"):
        tiny_engine.generate(seed=10).save(path)
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["f.nfe"]


def test_missing_embedded_model_names_the_alternatives(tmp_path, monkeypatch):
    import nfe_engine.engine as engine_module

    monkeypatch.setattr(engine_module, "EMBEDDED_MODEL", tmp_path / "absent.safetensors")
    with pytest.raises(NFEError, match="--model init:tiny"):
        Engine.load("default")


def test_bad_requests_give_actionable_errors(tmp_path, tiny_engine):
    face = tiny_engine.generate(seed=1)
    with pytest.raises(NFEError, match="accepted: rgb, rgb_raw"):
        tiny_engine.render(face, Camera.frontal(), outputs=("normals",))
    with pytest.raises(NFEError, match="between 8 and 4096"):
        tiny_engine.render(face, Camera.frontal(), size=2)
    with pytest.raises(NFEError, match="no geometry decoder"):
        Engine.load("init:ffhq512").render(face, Camera.frontal(), outputs=("labels",))
    with pytest.raises(NFEError, match="unknown preset 'huge'"):
        Engine.load("init:huge")
    (tmp_path / "bad.nfe").write_text("hello")
    with pytest.raises(NFEError, match="not a face file"):
        Face.load(tmp_path / "bad.nfe")


def test_damaged_face_files_are_refused_with_what_is_wrong(tmp_path, tiny_engine):
    from safetensors import safe_open
    from safetensors.torch import load_file, save_file

    path = tmp_path / "f.nfe"
    tiny_engine.generate(seed=2).save(path)
    with safe_open(str(path), framework="pt") as f:
        meta = f.metadata()
    tensors = load_file(str(path))

    def damaged(name, meta_changes=None, **tensor_changes):
        out = tmp_path / name
        save_file(
            {k: v.contiguous() for k, v in {**tensors, **tensor_changes}.items()},
            str(out),
            metadata={**meta, **(meta_changes or {})},
        )
        return out

    cases = [
        (damaged("history.nfe", {"history": "[{"}), "not valid JSON"),
        (damaged("escape.nfe", {"tuning": "../../etc/hostname"}), "file name beside it"),
        (damaged("batch.nfe", ws=tensors["ws"].repeat(2, 1, 1)), "damaged: ws"),
        (damaged("nan.nfe", appearance_std=tensors["appearance_std"] * float("nan")), "NaN"),
    ]
    for bad, needle in cases:
        with pytest.raises(NFEError, match=needle):
            Face.load(bad)
    narrow = Face.load(
        damaged(
            "narrow.nfe",
            appearance_mean=tensors["appearance_mean"][..., :16],
            appearance_std=tensors["appearance_std"][..., :16],
        )
    )
    with pytest.raises(NFEError, match="16 channels per plane"):
        tiny_engine.check_face(narrow)


def test_untrained_weights_are_seeded_and_leave_the_global_rng_alone():
    torch.manual_seed(5)
    before = torch.rand(1)
    torch.manual_seed(5)
    a = Engine.load("init:tiny", init_seed=3)
    after = torch.rand(1)
    assert torch.equal(before, after)
    b = Engine.load("init:tiny", init_seed=3)
    assert all(torch.equal(x, y) for x, y in zip(a.generator.state_dict().values(), b.generator.state_dict().values()))


def test_labels_enlarged_a_band_at_a_time_are_the_argmax_of_the_enlarged_logits():
    import torch

    from nfe_engine.engine import _resize, resized_argmax

    torch.manual_seed(0)
    for r, size in ((32, 128), (32, 301), (64, 257), (32, 32), (128, 64)):
        logits = torch.randn(1, 15, r, r)
        expected = _resize(logits, size)[0].argmax(0).to(torch.uint8)
        same = (resized_argmax(logits, size, band=50) == expected).float().mean().item()
        assert same > 0.9999  # the rest: near-ties that float rounding decides (a few pixels in 66,049)
