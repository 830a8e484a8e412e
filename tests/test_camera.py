import math

import numpy as np
import pytest

from nfe_engine.camera import Camera, PoseDistribution, eg3d_lookat_pose, focal_from_fov, fov_from_focal
from nfe_engine.errors import NFEError


def test_frontal_camera_sits_at_radius_looking_at_pivot():
    cam = Camera.frontal()
    np.testing.assert_allclose(cam.cam2world[:3, 3], [0, 0, 2.7], atol=1e-6)
    forward = cam.cam2world[:3, 2]
    to_pivot = np.array([0, 0, 0.2]) - cam.cam2world[:3, 3]
    np.testing.assert_allclose(forward, to_pivot / np.linalg.norm(to_pivot), atol=1e-6)
    # OpenCV: x right, y down in the image
    np.testing.assert_allclose(cam.cam2world[:3, 0], [1, 0, 0], atol=1e-6)
    np.testing.assert_allclose(cam.cam2world[:3, 1], [0, -1, 0], atol=1e-6)


def test_ffhq_focal_is_a_13_4_degree_field_of_view():
    cam = Camera.frontal()
    assert cam.intrinsics[0, 0] == pytest.approx(4.2647)
    assert cam.intrinsics[0, 2] == pytest.approx(0.5)
    assert cam.fov_degrees == pytest.approx(13.37, abs=0.01)
    assert focal_from_fov(fov_from_focal(4.2647)) == pytest.approx(4.2647)


def test_label_round_trip_and_layout():
    cam = Camera.orbit(25, -10)
    label = cam.label()
    assert label.shape == (25,) and label.dtype == np.float32
    np.testing.assert_array_equal(label[:16].reshape(4, 4), cam.cam2world)
    back = Camera.from_label(label)
    np.testing.assert_array_equal(back.cam2world, cam.cam2world)
    with pytest.raises(NFEError, match="25 values"):
        Camera.from_label(np.zeros(24))


def test_yaw_moves_toward_plus_x_and_pitch_raises_camera():
    assert Camera.orbit(30, 0).cam2world[0, 3] > 1.0
    assert Camera.orbit(0, 20).cam2world[1, 3] > 0.5
    np.testing.assert_allclose(np.linalg.norm(Camera.orbit(40, 15).cam2world[:3, 3]), 2.7, rtol=1e-6)


def test_eg3d_sampler_frontal_matches_our_frontal():
    np.testing.assert_allclose(eg3d_lookat_pose(math.pi / 2, math.pi / 2), Camera.frontal().cam2world, atol=1e-6)


def test_pose_distribution_is_seeded_and_clipped():
    dist = PoseDistribution()
    a = dist.sample(np.random.default_rng(3), 50)
    b = dist.sample(np.random.default_rng(3), 50)
    assert all(np.array_equal(x.cam2world, y.cam2world) for x, y in zip(a, b))
    yaws = [math.degrees(math.atan2(c.cam2world[0, 3], c.cam2world[2, 3])) for c in a]
    assert max(abs(y) for y in yaws) <= 60.0 + 1e-4
