"""The density grid of a face, evaluated coarse to fine.

EG3D extracts shapes by sampling the raw density (the decoder's output before the renderer's softplus)
on a dense 512^3 grid over the box, setting a border of 30/256 of the grid on every side to -1000 and
running marching cubes at level 10. Here the same grid is filled in two passes: a coarse grid
(`coarse` per side) finds the cells that the level surface crosses (their corner values straddle
the level), grown by one cell so that features thinner than a coarse cell near a crossing are not
missed, and only the fine nodes of those cells are evaluated, each once. Cells wholly outside keep the
coarse values' interpolation (all below the level), cells wholly inside likewise (all above). Points
are evaluated `chunk` at a time, so memory stays bounded at 512^3 (the grid itself is float32: 512 MB
there); the default 2^18 points take about 0.26 GB of working memory through the NeRFFaceEditing-ffhq-64
field (the grid stage's peak above the loaded model's at 256^3, docs/benchmarks.md).
"""

from __future__ import annotations

import itertools
from collections.abc import Callable

import numpy as np
import torch
import torch.nn.functional as F

DensityFn = Callable[[torch.Tensor], torch.Tensor]  # points (M, 3) -> raw density (M,)

EG3D_LEVEL = 10.0
EG3D_TRIM = 30 / 256  # fraction of the grid set to -1000 on each side
PAD_VALUE = -1000.0


def grid_points(resolution: int, box: float) -> np.ndarray:
    """Coordinates of grid index 0..R-1 along each axis: [-box/2, box/2]."""
    return np.linspace(-box / 2, box / 2, resolution, dtype=np.float32)


def _evaluate(density: DensityFn, points: torch.Tensor, chunk: int) -> torch.Tensor:
    out = [density(points[i : i + chunk]) for i in range(0, points.shape[0], chunk)]
    return torch.cat(out) if out else points.new_zeros(0)


def dense_grid(density: DensityFn, resolution: int, box: float = 1.0, chunk: int = 1 << 18) -> np.ndarray:
    """Every voxel evaluated (the reference; what the public code does). -> (R, R, R) indexed [x, y, z]."""
    axis = torch.from_numpy(grid_points(resolution, box))
    out = np.empty((resolution,) * 3, np.float32)
    yy, zz = torch.meshgrid(axis, axis, indexing="ij")
    for i in range(resolution):  # one x slice at a time bounds memory
        pts = torch.stack([torch.full_like(yy, float(axis[i])), yy, zz], dim=-1).reshape(-1, 3)
        out[i] = _evaluate(density, pts, chunk).reshape(resolution, resolution).numpy()
    return out


def coarse_to_fine_grid(
    density: DensityFn,
    resolution: int,
    box: float = 1.0,
    level: float = EG3D_LEVEL,
    coarse: int = 64,
    margin: float = 0.0,
    dilation: int = 1,
    chunk: int = 1 << 18,
) -> tuple[np.ndarray, dict]:
    """-> grid (R, R, R) indexed [x, y, z], and counts of what was evaluated.

    A coarse cell is active when the values at its corners straddle [level - margin, level + margin]
    (some above the lower bound and some below the upper one); active cells are grown by `dilation`
    cells and every fine node they hold is evaluated once. Inactive cells keep the trilinear
    interpolation of their corners, which lies wholly on one side of the level."""
    block = max(1, int(np.ceil((resolution - 1) / (coarse - 1))))
    coarse = int(np.ceil((resolution - 1) / block)) + 1  # coarse node c sits on fine index c * block
    axis_c = -box / 2 + torch.arange(coarse, dtype=torch.float32) * (block * box / (resolution - 1))
    cx, cy, cz = torch.meshgrid(axis_c, axis_c, axis_c, indexing="ij")
    coarse_vals = _evaluate(density, torch.stack([cx, cy, cz], -1).reshape(-1, 3), chunk).reshape(
        coarse, coarse, coarse
    )
    hi = F.max_pool3d(coarse_vals[None, None], 2, stride=1)[0, 0]
    lo = -F.max_pool3d(-coarse_vals[None, None], 2, stride=1)[0, 0]
    active = (hi > level - margin) & (lo < level + margin)  # (coarse-1)^3 cells
    if dilation:
        active = F.max_pool3d(active[None, None].float(), 2 * dilation + 1, stride=1, padding=dilation)[0, 0] > 0
    size = (coarse - 1) * block + 1
    grid = F.interpolate(coarse_vals[None, None], size=(size,) * 3, mode="trilinear", align_corners=True)[0, 0]
    grid = grid[:resolution, :resolution, :resolution].contiguous()
    idx = torch.nonzero(_fine_nodes(active, block)[:resolution, :resolution, :resolution].reshape(-1)).squeeze(1)
    axis = torch.from_numpy(grid_points(resolution, box))
    flat = grid.view(-1)
    for i in range(0, idx.shape[0], chunk):
        part = idx[i : i + chunk]
        x, yz = part // resolution**2, part % resolution**2
        flat[part] = _evaluate(
            density, torch.stack([axis[x], axis[yz // resolution], axis[yz % resolution]], -1), chunk
        )
    stats = {
        "coarse_evaluated": int(coarse**3),
        "fine_evaluated": int(idx.shape[0]),
        "dense": int(resolution**3),
        "active_cells": int(active.sum()),
        "cell": block,
    }
    return grid.numpy(), stats


def _fine_nodes(active: torch.Tensor, block: int) -> torch.Tensor:
    """Active coarse cells (C-1, C-1, C-1) -> the fine nodes they hold, (C*block,)^3 bool, built at the
    coarse size: a node at offset 0 of its block along an axis lies in the cells on both sides there,
    one at offsets 1..block-1 only in its own, so each of the 8 boundary patterns has its own coarse
    mask (the cell mask OR-ed with its shift along the pattern's boundary axes), broadcast per offset."""
    owner = F.pad(active, (0, 1, 0, 1, 0, 1))  # (C, C, C): the cell whose block starts at node c * block
    masks = torch.empty(2, 2, 2, *owner.shape, dtype=torch.bool)
    for pattern in itertools.product((0, 1), repeat=3):  # 1: on a block boundary along that axis
        m = owner
        for axis, boundary in enumerate(pattern):
            if boundary:
                m = m | _shift_up(m, axis)
        masks[pattern] = m
    kind = (torch.arange(block) == 0).long()  # per offset in a block: 1 on the boundary
    c = owner.shape[0]
    return masks[kind][:, kind][:, :, kind].permute(3, 0, 4, 1, 5, 2).reshape(c * block, c * block, c * block)


def _shift_up(m: torch.Tensor, axis: int) -> torch.Tensor:
    """m[c - 1] along `axis` (False at c = 0)."""
    pad = [0] * 6
    pad[2 * (2 - axis)] = 1  # F.pad lists the last axis first
    return F.pad(m, pad)[tuple(slice(0, n) for n in m.shape)]


def trim_box(grid: np.ndarray, fraction: float = EG3D_TRIM, value: float = PAD_VALUE) -> np.ndarray:
    """EG3D's trim: a border of `fraction` of the grid on every side set to `value` (in place; returned)."""
    pad = int(round(fraction * grid.shape[0]))
    if pad:
        for axis in range(3):
            index = [slice(None)] * 3
            index[axis] = slice(0, pad)
            grid[tuple(index)] = value
            index[axis] = slice(grid.shape[axis] - pad, None)
            grid[tuple(index)] = value
    return grid
