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
