import math

import torch
import trimesh

from nfe_engine.camera import Camera
from nfe_engine.rendering.raster import downsample_mode, interpolate, rasterize


def _sphere(radius=0.3):
    m = trimesh.creation.icosphere(subdivisions=5, radius=radius)
    return torch.tensor(m.vertices, dtype=torch.float32), torch.tensor(m.faces)


def test_sphere_depth_and_coverage_match_geometry():
    v, f = _sphere()
    cam = Camera.frontal()
    frag = rasterize(v, f, torch.from_numpy(cam.cam2world), torch.from_numpy(cam.intrinsics), 256)
    assert abs(frag.depth[128, 128].item() - 2.4) < 1e-3  # nearest point of the sphere, along the ray
    tan_r = math.tan(math.asin(0.3 / 2.7))
    expected = math.pi * (tan_r * 4.2647) ** 2  # image is 1 normalised unit wide
    assert abs((frag.triangle >= 0).float().mean().item() - expected) < 0.005


def test_nearest_surface_wins_and_attributes_interpolate():
    near = torch.tensor([[-1.0, -1.0, 0.5], [1.0, -1.0, 0.5], [0.0, 1.0, 0.5]])
    far = near.clone()
    far[:, 2] = -0.5
    v = torch.cat([far, near])
    f = torch.tensor([[0, 1, 2], [3, 4, 5]])
    cam = Camera.frontal()
    frag = rasterize(v, f, torch.from_numpy(cam.cam2world), torch.from_numpy(cam.intrinsics), 32)
    assert (frag.triangle[16, 16] == 1).item()
    z = interpolate(frag, f, v[:, 2:3])
    assert abs(z[16, 16, 0].item() - 0.5) < 1e-5


def test_mode_downsampling_prefers_majority():
    labels = torch.tensor([[3, 3, 0, 0], [3, 1, 0, 5]])
    assert downsample_mode(labels, 2, 15).tolist() == [[3, 0]]
