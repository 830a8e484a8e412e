"""The add-on's camera conversion (plain numpy, no Blender needed) against the engine's cameras."""

import importlib
import math
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np

from nfe_engine.camera import FFHQ_FOCAL, Camera


def _staged_cameras():
    """addon/cameras.py with the engine's conventions.py beside it, as `make addon` packs them."""
    root = Path(__file__).resolve().parents[2]
    stage = Path(tempfile.mkdtemp()) / "nfe_addon_stage"
    stage.mkdir()
    (stage / "__init__.py").write_text("")
    shutil.copy(root / "addon" / "cameras.py", stage / "cameras.py")
    shutil.copy(root / "nfe_engine" / "conventions.py", stage / "conventions.py")
    sys.path.insert(0, str(stage.parent))
    try:
        return importlib.import_module("nfe_addon_stage.cameras")
    finally:
        sys.path.remove(str(stage.parent))


cameras = _staged_cameras()


def _euler_x(angle):
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _blender_matrix(rotation, location):
    m = np.eye(4)
    m[:3, :3] = rotation
    m[:3, 3] = location
    return m


def test_frontal_blender_camera_is_the_engine_frontal_camera():
    # the engine camera at (0, 0, 2.7) looking at the origin = Blender (0, -2.7 * 0.45, 0) looking along +y
    m = _blender_matrix(_euler_x(math.pi / 2), (0.0, -2.7 * cameras.METRES_PER_UNIT, 0.0))
    out = cameras.engine_camera(
        m,
        lens=FFHQ_FOCAL * 36.0,
        sensor_width=36.0,
        sensor_height=24.0,
        sensor_fit="AUTO",
        resolution_x=512,
        resolution_y=512,
    )
    c2w = np.array(out["cam2world"]).reshape(4, 4)
    frontal = Camera.orbit(0.0, 0.0, pivot=(0.0, 0.0, 0.0))  # looking straight at the origin
    np.testing.assert_allclose(c2w, frontal.cam2world, atol=1e-6)
    np.testing.assert_allclose(np.array(out["intrinsics"]).reshape(3, 3), frontal.intrinsics, atol=1e-6)


def test_sensor_fit_shift_and_wide_frames():
    m = _blender_matrix(_euler_x(math.pi / 2), (0.0, -1.2, 0.0))
    wide = cameras.engine_camera(m, 50.0, 36.0, 24.0, "AUTO", 1920, 1080, shift_x=0.1)
    k = np.array(wide["intrinsics"]).reshape(3, 3)
    # AUTO: the 36 mm sensor spans the 1920 px width; the engine's square is the 1080 px tall centre
    assert k[0, 0] == np.float64(50 / 36 * 1920 / 1080)
    assert abs(k[0, 2] - (0.5 - 0.1 * 1920 / 1080)) < 1e-12 and k[1, 2] == 0.5
    vertical = cameras.engine_camera(m, 50.0, 36.0, 24.0, "VERTICAL", 1000, 1000)
    assert np.array(vertical["intrinsics"])[0] == 50 / 24


def test_head_object_frame_and_point_map():
    m = _blender_matrix(_euler_x(math.pi / 2), (0.5, -1.2, 0.1))
    head = _blender_matrix(np.eye(3), (0.5, 0.0, 0.1))  # the head moved: the camera is seen from it
    moved = cameras.engine_camera(m, 50.0, 36.0, 24.0, "AUTO", 512, 512, object_matrix=head)
    still = cameras.engine_camera(
        _blender_matrix(_euler_x(math.pi / 2), (0.0, -1.2, 0.0)), 50.0, 36.0, 24.0, "AUTO", 512, 512
    )
    np.testing.assert_allclose(moved["cam2world"], still["cam2world"], atol=1e-9)
    p = cameras.engine_to_blender_points(np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]))
    np.testing.assert_allclose(p, [[0, 0, 0.45], [0, -0.45, 0]])  # engine up -> Blender +z; face forward -> -y


def test_orbit_camera_is_the_engine_orbit_camera():
    head = _blender_matrix(_euler_x(0.3), (0.2, 1.0, -0.5))  # a head moved and turned: the camera follows it
    for yaw, pitch, (w, h) in ((0.0, 0.0, (512, 512)), (30.0, 10.0, (1920, 1080)), (-45.0, -15.0, (600, 900))):
        matrix, lens = cameras.orbit_camera(yaw, pitch, 36.0, w, h)
        out = cameras.engine_camera(head @ np.array(matrix), lens, 36.0, 24.0, "AUTO", w, h, object_matrix=head)
        expected = Camera.orbit(yaw, pitch)
        np.testing.assert_allclose(np.array(out["cam2world"]).reshape(4, 4), expected.cam2world, atol=1e-9)
        np.testing.assert_allclose(np.array(out["intrinsics"]).reshape(3, 3), expected.intrinsics, atol=1e-9)
