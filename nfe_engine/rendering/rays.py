"""Rays through pixel centres, as EG3D's RaySampler makes them."""

from __future__ import annotations

import torch


def pixel_rays(cam2world: torch.Tensor, intrinsics: torch.Tensor, resolution: int) -> tuple[torch.Tensor, torch.Tensor]:
    """cam2world: (N, 4, 4) OpenCV; intrinsics: (N, 3, 3) normalised -> origins, unit directions (N, R*R, 3).

    Rays run row by row (y down), pixel centres at (i + 0.5) / resolution.
    """
    dev, dt = cam2world.device, cam2world.dtype
    coords = (torch.arange(resolution, device=dev, dtype=dt) + 0.5) / resolution
    v, u = torch.meshgrid(coords, coords, indexing="ij")
    u = u.reshape(1, -1)
    v = v.reshape(1, -1)
    fx, fy = intrinsics[:, 0, 0, None], intrinsics[:, 1, 1, None]
    cx, cy, sk = intrinsics[:, 0, 2, None], intrinsics[:, 1, 2, None], intrinsics[:, 0, 1, None]
    x = (u - cx + cy * sk / fy - sk * v / fy) / fx
    y = (v - cy) / fy
    dirs_cam = torch.stack([x, y, torch.ones_like(x)], dim=-1)  # (N, M, 3)
    dirs = dirs_cam @ cam2world[:, :3, :3].transpose(1, 2)
    dirs = torch.nn.functional.normalize(dirs, dim=-1)
    origins = cam2world[:, None, :3, 3].expand_as(dirs)
    return origins, dirs
