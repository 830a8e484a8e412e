"""Rendering a HeadMesh with its texture from an engine camera (our torch rasteriser): what the
textured mesh looks like, to compare with the neural render."""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from ..camera import Camera
from ..rendering.raster import downsample_mean, interpolate, rasterize
from .extract import HeadMesh


def render_mesh(
    mesh: HeadMesh, camera: Camera, size: int, background: float = 0.0, supersample: int = 2, textured: bool = True
) -> dict[str, np.ndarray]:
    """-> rgb (size, size, 3) in [0, 1] and coverage (size, size). textured: the texture (else vertex
    colours), unlit, as the albedo the neural render shows; textured=False: grey clay under a light
    from the camera, to show the shape."""
    s = supersample
    verts = torch.from_numpy(mesh.vertices).float()
    faces = torch.from_numpy(mesh.faces).long()
    frag = rasterize(
        verts, faces, torch.from_numpy(camera.cam2world).float(), torch.from_numpy(camera.intrinsics).float(), size * s
    )
    covered = frag.triangle >= 0
    if not textured:
        n = F.normalize(interpolate(frag, faces, torch.from_numpy(mesh.normals).float()), dim=-1)
        to_cam = F.normalize(
            torch.from_numpy(camera.cam2world[:3, 3]).float() - interpolate(frag, faces, verts), dim=-1
        )
        light = F.normalize(to_cam + torch.tensor([0.0, 0.6, 0.0]), dim=-1)
        rgb = (0.25 + 0.65 * (n * light).sum(-1).clamp(min=0))[..., None].expand(-1, -1, 3) * 0.9
    elif mesh.uvs is not None and mesh.texture is not None:
        uv = interpolate(frag, faces, torch.from_numpy(mesh.uvs).float())
        grid = torch.stack([uv[..., 0] * 2 - 1, 1 - uv[..., 1] * 2], -1)[None]  # texture row 0 is v = 1
        tex = torch.from_numpy(mesh.texture).permute(2, 0, 1)[None].float()
        rgb = F.grid_sample(tex, grid, mode="bilinear", align_corners=False)[0].permute(1, 2, 0)
    else:
        rgb = interpolate(frag, faces, torch.from_numpy(mesh.vertex_colours).float())
    rgb = torch.where(covered[..., None], rgb, torch.full_like(rgb, background))
    return {
        "rgb": downsample_mean(rgb, s).numpy(),
        "coverage": downsample_mean(covered.float()[..., None], s)[..., 0].numpy(),
    }
