"""Photo inversion: landmarks, pose, alignment, the optimisation and the tuning beside the face file."""

from pathlib import Path

import matplotlib
import numpy as np
import pytest
import torch

from nfe_engine.camera import Camera
from nfe_engine.editing.inversion import align, as_rgb_float, estimate_pose, ffhq_quad, find_landmarks
from nfe_engine.errors import NFEError
from nfe_engine.face import Face
from nfe_engine.formats.image_io import read_image

HOPPER = Path(matplotlib.get_data_path()) / "sample_data" / "grace_hopper.jpg"


@pytest.fixture(scope="module")
def hopper():
    return as_rgb_float(read_image(HOPPER))


def test_pose_from_synthetic_heads():
    from nfe_engine.synthetic.world import SyntheticWorld

    world = SyntheticWorld()
    for yaw, pitch in ((-30.0, 0.0), (25.0, 8.0)):
        img = world.render([world.params(seed=900001)], [Camera.orbit(yaw, pitch)], 256)["rgb"][0]
        est_yaw, est_pitch = estimate_pose(find_landmarks(img))
        assert abs(est_yaw - yaw) < 6 and abs(est_pitch - pitch) < 15  # pitch is the weaker estimate (see inversion.py)


def test_alignment_is_an_ffhq_crop(hopper):
    lm = find_landmarks(hopper)
    quad = ffhq_quad(lm)
    side = np.linalg.norm(quad[3] - quad[0])
    assert side == pytest.approx(np.linalg.norm(quad[1] - quad[0]), rel=1e-6)  # a square
    eyes = (lm[33, :2] + lm[263, :2]) / 2
    assert np.linalg.norm(eyes - quad.mean(0)) < 0.25 * side  # eyes near the centre, as in FFHQ
    crop = align(hopper, quad, 64)
    assert crop.shape == (64, 64, 3) and 0 <= crop.min() and crop.max() <= 1


def test_no_face_and_several_faces(hopper):
    with pytest.raises(NFEError, match="no face"):
        find_landmarks(np.full((128, 128, 3), 0.5, np.float32))
    with pytest.raises(NFEError, match="2 faces"):
        find_landmarks(np.concatenate([hopper, hopper], axis=1))


def test_invert_with_tuning_round_trips(tiny_engine, hopper, tmp_path):
    steps = []
    face, info = tiny_engine.invert(
        hopper, w_steps=2, wplus_steps=1, tune_steps=1, progress=lambda s, n, stage, step_losses: steps.append(stage)
    )
    assert steps == ["w", "w", "w+", "tuning"]
    assert face.tuning and face.history[0]["op"] == "invert" and info["aligned"].shape == (128, 128, 3)
    face.save(tmp_path / "hopper.nfe")
    assert (tmp_path / "hopper.nfe.tuning.safetensors").exists()
    again = Face.load(tmp_path / "hopper.nfe")
    cam = Camera.orbit(info["yaw"], info["pitch"])
    a = tiny_engine.render(again, cam, 64, ("rgb",), jitter=False)["rgb"]
    untuned = Face(again.ws, again.appearance, again.model_id)
    b = tiny_engine.render(untuned, cam, 64, ("rgb",), jitter=False)["rgb"]
    assert np.abs(a - b).max() > 1e-4  # the tuning changes the generator for this face only
    name = next(iter(again.tuning))
    misfit = Face(
        again.ws, again.appearance, again.model_id, tuning={**again.tuning, name: again.tuning[name][..., :1]}
    )
    with pytest.raises(
        NFEError, match=f"tuning does not fit this model: {name} is"
    ):  # a file of another model's shapes
        tiny_engine.render(misfit, cam, 32)
    (tmp_path / "hopper.nfe.tuning.safetensors").unlink()
    with pytest.raises(NFEError, match="missing"):
        Face.load(tmp_path / "hopper.nfe")


def test_astronaut_inverts_with_explicit_pose(tiny_engine):
    from skimage.data import astronaut

    face, info = tiny_engine.invert(astronaut(), yaw=10.0, pitch=0.0, w_steps=1, wplus_steps=0, tune_steps=0)
    assert face.tuning is None and info["yaw"] == 10.0


def test_framed_image_skips_detection_and_keeps_the_crop(tiny_engine):
    """A render (no face a detector could find in noise) inverts when framed: the crop is the whole image,
    the pose the given one, and a non-square image is refused with its size."""
    rng = np.random.default_rng(0)
    image = rng.random((96, 96, 3)).astype(np.float32)
    face, info = tiny_engine.invert(image, yaw=20.0, w_steps=2, wplus_steps=0, tune_steps=0, framed=True)
    assert info["yaw"] == 20.0 and info["pitch"] == 0.0 and info["estimated_pose"] is None
    assert face.history[-1]["framed"] is True
    size = tiny_engine.cfg.image_resolution
    expected = torch.nn.functional.interpolate(
        torch.from_numpy(image).permute(2, 0, 1)[None], size=(size, size), mode="bilinear", align_corners=False
    )
    assert np.allclose(info["aligned"], expected[0].permute(1, 2, 0).numpy(), atol=1e-4)  # the whole image, resized
    with pytest.raises(NFEError, match="square"):
        tiny_engine.invert(image[:80], framed=True, w_steps=1, wplus_steps=0, tune_steps=0)


def test_plateau_stops_a_flat_loss_after_its_patience_and_never_a_falling_one():
    from nfe_engine.editing.inversion import Plateau

    falling = Plateau(patience=3, tolerance=0.01, smoothing=0.8)
    assert not any(falling.update(0.97**i) for i in range(200))  # 3 % a step: always more than the tolerance
    flat = Plateau(patience=3, tolerance=0.01, smoothing=0.0)  # no smoothing: the raw loss
    stops = [flat.update(v) for v in (1.0, 0.5, 0.499, 0.498, 0.497)]
    assert stops == [False, False, False, False, True]  # 0.5 is the last fall of more than 1 %
    noisy = Plateau(patience=10, tolerance=0.005, smoothing=0.8)
    rng = np.random.default_rng(0)
    steps = next(i for i in range(1, 1000) if noisy.update(0.3 + 0.05 * rng.random()))  # noise around a level
    assert 10 <= steps < 60
    with pytest.raises(NFEError, match="patience"):
        Plateau(patience=0, tolerance=0.01, smoothing=0.8)


def _framed(engine, **options):
    image = np.random.default_rng(0).random((96, 96, 3)).astype(np.float32)
    stages = []
    face, info = engine.invert(
        image, framed=True, progress=lambda s, n, stage, losses: stages.append((stage, losses)), **options
    )
    return face, info, stages


def test_a_stage_stopped_on_its_plateau_is_the_reference_run_of_as_many_steps(tiny_engine):
    """The early stop only chooses how many steps run: the stopped run (patience 1, so each stage stops at its
    second step) equals bit for bit the every-step reference path run for those counts; and a patience longer
    than the stages changes nothing."""
    stopped, info, stages = _framed(tiny_engine, w_steps=5, wplus_steps=5, tune_steps=5, patience=1, tolerance=0.5)
    assert [s for s, _ in stages] == ["w", "w", "w+", "w+", "tuning", "tuning"]
    assert info["steps"] == {"w": 2, "w+": 2, "tuning": 2} and stopped.history[-1]["steps"] == [2, 2, 2]
    reference, _, _ = _framed(tiny_engine, w_steps=2, wplus_steps=2, tune_steps=2, patience=None)
    assert stopped.ws.equal(reference.ws) and stopped.tuning.keys() == reference.tuning.keys()
    assert all(stopped.tuning[k].equal(reference.tuning[k]) for k in reference.tuning)
    patient, _, _ = _framed(tiny_engine, w_steps=2, wplus_steps=2, tune_steps=2, patience=50)
    assert patient.ws.equal(reference.ws)


def test_inversion_shortcuts_keep_the_reference_loss(tiny_engine):
    """LPIPS at a size the output does not exceed is the reference path bit for bit; without the coarse
    gradients the first step's losses are the reference's exactly (the paths part after its update)."""
    options = {"w_steps": 2, "wplus_steps": 0, "tune_steps": 0, "patience": None}
    reference, _, ref_stages = _framed(tiny_engine, lpips_size=None, **options)
    assert tiny_engine.cfg.image_resolution <= 256
    same, _, _ = _framed(tiny_engine, lpips_size=256, **options)
    assert same.ws.equal(reference.ws)
    _, _, stages = _framed(tiny_engine, coarse_grad=False, **options)
    assert stages[0] == ref_stages[0]
    shrunk, _, stages = _framed(tiny_engine, lpips_size=tiny_engine.cfg.image_resolution // 2, **options)
    assert stages[0][1]["mse"] == ref_stages[0][1]["mse"] and stages[0][1]["lpips"] != ref_stages[0][1]["lpips"]


def test_bench_invert_reports_the_steps_run_and_the_fit():
    from nfe_engine.evaluation.bench import bench_invert

    out = bench_invert("init:tiny", "astronaut", w_steps=2, wplus_steps=1, tune_steps=0, patience=None)
    assert out["steps"] == {"w": 2, "w+": 1, "tuning": 0} and set(out["losses"]) == {"w", "w+"}
    assert np.isfinite(out["psnr_input_view"]) and out["seconds"] > 0
