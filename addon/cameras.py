"""Blender cameras as engine cameras, and engine meshes as Blender objects' coordinates.

Engine world = EG3D's: y up, the face toward +z, OpenCV cameras (x right, y down, looking along +z),
intrinsics normalised by the image size. Blender: z up, the face toward -y, cameras looking along
their -z with y up. The axis map is glTF's: (x, y, z)_engine -> (x, -z, y)_blender, and engine units
are scaled by METRES_PER_UNIT so that a head is about 23 cm tall in Blender.
"""

from __future__ import annotations

import numpy as np

from .conventions import FFHQ_FOCAL, FRONTAL_PIVOT, FRONTAL_RADIUS  # the engine's orbit cameras (copied at build time)

METRES_PER_UNIT = 0.45  # the default model's heads are ~0.5 units tall -> ~23 cm

# engine -> Blender axes (glTF's map), and back
ENGINE_TO_BLENDER = np.array([[1, 0, 0, 0], [0, 0, -1, 0], [0, 1, 0, 0], [0, 0, 0, 1]], dtype=np.float64)
BLENDER_TO_ENGINE = ENGINE_TO_BLENDER.T
BLENDER_CAM_TO_OPENCV = np.diag([1.0, -1.0, -1.0, 1.0])


def engine_camera(
    matrix_world,
    lens: float,
    sensor_width: float,
    sensor_height: float,
    sensor_fit: str,
    resolution_x: int,
    resolution_y: int,
    pixel_aspect_x: float = 1.0,
    pixel_aspect_y: float = 1.0,
    shift_x: float = 0.0,
    shift_y: float = 0.0,
    object_matrix=None,
) -> dict:
    """A Blender camera (its data and world matrix) -> {"cam2world": 16, "intrinsics": 9} in the engine's
    world. `object_matrix` is the face object's world matrix (the head's frame; identity by default),
    so the engine sees the camera relative to the head wherever the head is placed.

    The engine renders square images: the camera's image is taken as the square its shorter side
    spans around the centre (intrinsics say which part of the Blender frame that is)."""
    m = np.asarray(matrix_world, dtype=np.float64).reshape(4, 4)
    if object_matrix is not None:
        m = np.linalg.inv(np.asarray(object_matrix, dtype=np.float64).reshape(4, 4)) @ m
    cam = BLENDER_TO_ENGINE @ m @ BLENDER_CAM_TO_OPENCV
    rot = cam[:3, :3]
    scale = np.cbrt(abs(np.linalg.det(rot)))  # object scale on the camera: keep the rotation only
    cam[:3, :3] = rot / scale
    cam[:3, 3] = cam[:3, 3] / METRES_PER_UNIT
    # focal length in (aspect-corrected) pixels, by Blender's sensor fit rules
    w, h = resolution_x * pixel_aspect_x, resolution_y * pixel_aspect_y
    if sensor_fit == "VERTICAL":
        f_px = lens / sensor_height * h
    elif sensor_fit == "HORIZONTAL":
        f_px = lens / sensor_width * w
    else:  # AUTO: the sensor width spans the larger side
        f_px = lens / sensor_width * max(w, h)
    side = min(w, h)  # the centred square the engine renders
    f_sq = f_px / side
    cx = 0.5 - shift_x * max(w, h) / side
    cy = 0.5 + shift_y * max(w, h) / side
    intrinsics = np.array([[f_sq, 0, cx], [0, f_sq, cy], [0, 0, 1]], dtype=np.float64)
    return {"cam2world": cam.reshape(-1).tolist(), "intrinsics": intrinsics.reshape(-1).tolist()}


def engine_to_blender_points(points) -> np.ndarray:
    """(N, 3) engine coordinates -> Blender object coordinates in metres."""
    p = np.asarray(points, dtype=np.float64)
    return np.stack([p[:, 0], -p[:, 2], p[:, 1]], axis=1) * METRES_PER_UNIT


def orbit_camera(
    yaw: float,
    pitch: float,
    sensor_width: float,
    resolution_x: int,
    resolution_y: int,
    pixel_aspect_x: float = 1.0,
    pixel_aspect_y: float = 1.0,
) -> tuple[list[list[float]], float]:
    """The Blender camera (world matrix in the head's frame, lens in mm for sensor fit AUTO) that the engine
    sees as its orbit camera at `yaw`, `pitch` degrees: the view faces are generated and trained at,
    framed in the centred square of any frame. The inverse of `engine_camera`."""
    y, p = np.radians(yaw), np.radians(pitch)
    origin = FRONTAL_RADIUS * np.array([np.cos(p) * np.sin(y), np.sin(p), np.cos(p) * np.cos(y)])
    forward = np.asarray(FRONTAL_PIVOT) - origin
    forward /= np.linalg.norm(forward)
    right = -np.cross([0.0, 1.0, 0.0], forward)
    right /= np.linalg.norm(right)
    cam = np.eye(4)  # OpenCV cam2world in the engine's world, as EG3D's look-at builds it
    cam[:3, 0], cam[:3, 1], cam[:3, 2], cam[:3, 3] = right, np.cross(forward, right), forward, origin * METRES_PER_UNIT
    w, h = resolution_x * pixel_aspect_x, resolution_y * pixel_aspect_y
    lens = FFHQ_FOCAL * sensor_width * min(w, h) / max(w, h)
    return (ENGINE_TO_BLENDER @ cam @ BLENDER_CAM_TO_OPENCV).tolist(), float(lens)
