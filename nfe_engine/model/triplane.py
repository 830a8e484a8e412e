"""Tri-plane feature sampling (EG3D Sec. 3.2).

A point is projected onto three axis-aligned planes and bilinearly sampled from each (zero outside).
EG3D's plane matrices make the planes (XY, XZ, ZX) -- not (XY, XZ, YZ); released weights depend on it.
`sample_from_planes_reference` is EG3D's formulation (matrix inverse, one batched grid_sample);
`sample_from_planes` picks the coordinate pairs directly and is what the renderer uses.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

PLANE_AXES = torch.tensor(
    [[[1, 0, 0], [0, 1, 0], [0, 0, 1]], [[1, 0, 0], [0, 0, 1], [0, 1, 0]], [[0, 0, 1], [1, 0, 0], [0, 1, 0]]],
    dtype=torch.float32,
)
# Which world axes become (u, v) of each plane under PLANE_AXES: (x, y), (x, z), (z, x).
PLANE_UV_AXES = ((0, 1), (0, 2), (2, 0))


def sample_from_planes_reference(planes: torch.Tensor, coordinates: torch.Tensor, box_warp: float) -> torch.Tensor:
    """planes: (N, 3, C, H, W); coordinates: (N, M, 3) world units -> features (N, 3, M, C)."""
    n, n_planes, c, h, w = planes.shape
    m = coordinates.shape[1]
    coords = (2 / box_warp) * coordinates
    coords = coords.unsqueeze(1).expand(-1, n_planes, -1, -1).reshape(n * n_planes, m, 3)
    inv = torch.linalg.inv(PLANE_AXES.to(coords)).unsqueeze(0).expand(n, -1, -1, -1).reshape(n * n_planes, 3, 3)
    uv = torch.bmm(coords, inv)[..., :2].unsqueeze(1)
    out = F.grid_sample(
        planes.reshape(n * n_planes, c, h, w), uv, mode="bilinear", padding_mode="zeros", align_corners=False
    )
    return out.permute(0, 3, 2, 1).reshape(n, n_planes, m, c)


def sample_from_planes(planes: torch.Tensor, coordinates: torch.Tensor, box_warp: float) -> torch.Tensor:
    """Same contract and result as `sample_from_planes_reference`.

    Planes stored channels-last (see `prepare_planes`) sample about 3x faster on the CPU.
    """
    n, n_planes, c, h, w = planes.shape
    m = coordinates.shape[1]
    coords = (2 / box_warp) * coordinates
    uv = torch.stack([coords[..., list(axes)] for axes in PLANE_UV_AXES], dim=1).reshape(n * n_planes, 1, m, 2)
    flat = planes.reshape(n * n_planes, c, h, w) if planes.is_contiguous() else planes.flatten(0, 1)
    out = F.grid_sample(flat, uv, mode="bilinear", padding_mode="zeros", align_corners=False)
    return out.permute(0, 3, 2, 1).reshape(n, n_planes, m, c)


def prepare_planes(planes: torch.Tensor) -> torch.Tensor:
    """(N, 3, C, H, W) -> the same values stored channels-last per plane, the fast layout for sampling."""
    n, p, c, h, w = planes.shape
    return planes.reshape(n * p, c, h, w).contiguous(memory_format=torch.channels_last).unflatten(0, (n, p))
