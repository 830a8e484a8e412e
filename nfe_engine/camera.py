"""Cameras in EG3D's convention.

World: y up, the face looks toward +z, the head centred near the origin inside the unit box.
Poses are OpenCV cam2world matrices (x right, y down, z forward); intrinsics are normalised by the
image size (principal point 0.5, 0.5). The frontal camera sits at (0, 0, 2.7) looking at the pivot
(0, 0, 0.2) with focal 4.2647, a vertical field of view of 13.37 degrees. The conditioning label is
the 16 values of cam2world followed by the 9 of the intrinsics.

Angles here are true angles in degrees: yaw turns the camera about the y axis toward +x (the head's
left), pitch raises it above the pivot. (EG3D's own `LookAtPoseSampler` takes polar angles on a
non-linear scale; `eg3d_lookat_pose` reproduces it for scripts that need its exact poses.)
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .conventions import FFHQ_FOCAL, FRONTAL_PIVOT, FRONTAL_RADIUS
from .errors import NFEError

__all__ = ["Camera", "FFHQ_FOCAL", "FRONTAL_PIVOT", "FRONTAL_RADIUS", "focal_from_fov", "fov_from_focal"]


def focal_from_fov(fov_degrees: float) -> float:
    """Normalised focal length for a (vertical) field of view in degrees."""
    if not 0.0 < fov_degrees < 180.0:
        raise NFEError(f"field of view must be in (0, 180) degrees, got {fov_degrees}")
    return 0.5 / math.tan(math.radians(fov_degrees) / 2.0)


def fov_from_focal(focal: float) -> float:
    """Field of view in degrees of a normalised focal length."""
    return math.degrees(2.0 * math.atan(0.5 / focal))


def intrinsics_matrix(focal: float = FFHQ_FOCAL, cx: float = 0.5, cy: float = 0.5) -> np.ndarray:
    """(3, 3) normalised pinhole intrinsics."""
    return np.array([[focal, 0.0, cx], [0.0, focal, cy], [0.0, 0.0, 1.0]], dtype=np.float32)


def look_at(origin, target, world_up=(0.0, 1.0, 0.0)) -> np.ndarray:
    """(4, 4) OpenCV cam2world of a camera at `origin` looking at `target`, built as EG3D builds it."""
    origin = np.asarray(origin, dtype=np.float64)
    forward = np.asarray(target, dtype=np.float64) - origin
    forward /= np.linalg.norm(forward)
    right = -np.cross(np.asarray(world_up, dtype=np.float64), forward)
    norm = np.linalg.norm(right)
    if norm < 1e-9:
        raise NFEError("camera looks straight along the up axis; its roll is undefined")
    right /= norm
    up = np.cross(forward, right)
    up /= np.linalg.norm(up)
    pose = np.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2], pose[:3, 3] = right, up, forward, origin
    return pose.astype(np.float32)


@dataclass(frozen=True)
class Camera:
    """A pinhole camera: cam2world (4, 4) OpenCV pose and normalised intrinsics (3, 3)."""

    cam2world: np.ndarray
    intrinsics: np.ndarray

    @classmethod
    def orbit(
        cls,
        yaw: float = 0.0,
        pitch: float = 0.0,
        radius: float = FRONTAL_RADIUS,
        pivot=FRONTAL_PIVOT,
        focal: float = FFHQ_FOCAL,
    ) -> Camera:
        """Camera on a sphere about the world origin looking at `pivot`; yaw and pitch in degrees."""
        y, p = math.radians(yaw), math.radians(pitch)
        if abs(p) >= math.pi / 2:
            raise NFEError(f"pitch must be within (-90, 90) degrees, got {pitch}")
        origin = radius * np.array([math.cos(p) * math.sin(y), math.sin(p), math.cos(p) * math.cos(y)])
        return cls(look_at(origin, pivot), intrinsics_matrix(focal))

    @classmethod
    def frontal(cls) -> Camera:
        """The conditioning camera EG3D's scripts use."""
        return cls.orbit(0.0, 0.0)

    @classmethod
    def from_label(cls, label) -> Camera:
        label = np.asarray(label, dtype=np.float32).reshape(-1)
        if label.shape != (25,):
            raise NFEError(f"a camera label has 25 values (16 cam2world + 9 intrinsics), got {label.shape[0]}")
        return cls(label[:16].reshape(4, 4).copy(), label[16:].reshape(3, 3).copy())

    def label(self) -> np.ndarray:
        """(25,) float32: cam2world row-major then intrinsics, EG3D's conditioning vector."""
        return np.concatenate([self.cam2world.reshape(-1), self.intrinsics.reshape(-1)]).astype(np.float32)

    @property
    def fov_degrees(self) -> float:
        return fov_from_focal(float(self.intrinsics[1, 1]))


def eg3d_lookat_pose(
    horizontal: float, vertical: float, radius: float = FRONTAL_RADIUS, pivot=FRONTAL_PIVOT
) -> np.ndarray:
    """EG3D's `LookAtPoseSampler.sample(h, v)` without noise: (4, 4) cam2world; frontal is (pi/2, pi/2)."""
    v = min(max(vertical, 1e-5), math.pi - 1e-5) / math.pi
    phi = math.acos(1 - 2 * v)
    theta = horizontal
    origin = radius * np.array(
        [math.sin(phi) * math.cos(math.pi - theta), math.cos(phi), math.sin(phi) * math.sin(math.pi - theta)]
    )
    return look_at(origin, pivot)


@dataclass(frozen=True)
class PoseDistribution:
    """An FFHQ-like pose distribution: Gaussian yaw and pitch (degrees), clipped, fixed radius and focal."""

    yaw_std: float = 20.0
    pitch_std: float = 8.0
    yaw_limit: float = 60.0
    pitch_limit: float = 25.0

    def sample(self, rng: np.random.Generator, count: int) -> list[Camera]:
        yaws = np.clip(rng.normal(0.0, self.yaw_std, count), -self.yaw_limit, self.yaw_limit)
        pitches = np.clip(rng.normal(0.0, self.pitch_std, count), -self.pitch_limit, self.pitch_limit)
        return [Camera.orbit(float(y), float(p)) for y, p in zip(yaws, pitches)]
