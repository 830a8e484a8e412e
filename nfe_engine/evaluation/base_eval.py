"""The base generator (stage 1) against the world's renders of a view set: image PSNR and depth error."""

from __future__ import annotations

import numpy as np
import torch

from ..model.generator import TriPlaneGenerator
from ..training.base import render_views, view_targets


@torch.no_grad()
def evaluate_base(G: TriPlaneGenerator, data: dict[str, np.ndarray], batch: int = 8) -> dict:
    """PSNR (dB, SR RGB vs the world's render), raw-RGB PSNR (premultiplied target) and depth error on
    covered pixels as a fraction of the rendering depth range (ray_end - ray_start)."""
    G = G.eval()
    heads, views = data["rgb"].shape[:2]
    raw_size = G.cfg.rendering.neural_rendering_resolution
    mse, mse_raw, depth_err, covered = [], [], 0.0, 0.0
    for start in range(0, heads * views, batch):
        idx = np.arange(start, min(start + batch, heads * views))
        t = view_targets(data, idx, raw_size, G.cfg.rendering.white_back)
        out = render_views(G, data, idx)
        mse.append(((out["image"].clamp(-1, 1) - t["rgb"]) / 2).square().mean((1, 2, 3)))
        mse_raw.append(((out["rgb_raw"].clamp(-1, 1) - t["raw"]) / 2).square().mean((1, 2, 3)))
        depth_err += float(((out["depth"] - t["depth_raw"]).abs() * t["covered_raw"]).sum())
        covered += float(t["covered_raw"].sum())
    psnr = -10 * torch.log10(torch.cat(mse))
    psnr_raw = -10 * torch.log10(torch.cat(mse_raw))
    depth_range = G.cfg.rendering.ray_end - G.cfg.rendering.ray_start
    return {
        "psnr": float(psnr.mean()),
        "psnr_raw": float(psnr_raw.mean()),
        "depth_error": depth_err / max(covered, 1) / depth_range,
        "views": int(heads * views),
    }
