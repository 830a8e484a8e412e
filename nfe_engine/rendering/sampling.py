"""Depth samples along rays: EG3D's stratified samples and importance samples from coarse weights.

Randomness comes only from the `generator` passed in (seeded jitter) or is switched off
(`jitter=False`: stratified samples at the start of each bin, importance samples at fixed quantiles).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def stratified_depths(
    n: int,
    rays: int,
    start: float,
    end: float,
    count: int,
    jitter: bool = True,
    generator: torch.Generator | None = None,
    device=None,
) -> torch.Tensor:
    """(N, R, count, 1) depths: linspace(start, end) plus uniform jitter of one bin (EG3D's quirk: may exceed `end`)."""
    depths = torch.linspace(start, end, count, device=device).reshape(1, 1, count, 1).repeat(n, rays, 1, 1)
    if jitter:
        delta = (end - start) / (count - 1)
        depths = depths + torch.rand(depths.shape, generator=generator, device=device) * delta
    return depths


def _sample_pdf(
    bins: torch.Tensor, weights: torch.Tensor, count: int, jitter: bool, generator, eps: float = 1e-5
) -> torch.Tensor:
    rays, num = weights.shape
    weights = weights + eps
    pdf = weights / weights.sum(-1, keepdim=True)
    cdf = torch.cat([torch.zeros_like(pdf[:, :1]), torch.cumsum(pdf, -1)], -1)
    if jitter:
        u = torch.rand(rays, count, generator=generator, device=bins.device)
    else:
        u = torch.linspace(0, 1, count, device=bins.device).expand(rays, count)
    u = u.contiguous()
    inds = torch.searchsorted(cdf, u, right=True)
    below = torch.clamp_min(inds - 1, 0)
    above = torch.clamp_max(inds, num)
    idx = torch.stack([below, above], -1).view(rays, 2 * count)
    cdf_g = torch.gather(cdf, 1, idx).view(rays, count, 2)
    bins_g = torch.gather(bins, 1, idx).view(rays, count, 2)
    denom = cdf_g[..., 1] - cdf_g[..., 0]
    denom = torch.where(denom < eps, torch.ones_like(denom), denom)
    return bins_g[..., 0] + (u - cdf_g[..., 0]) / denom * (bins_g[..., 1] - bins_g[..., 0])


@torch.no_grad()
def importance_depths(
    depths: torch.Tensor,
    weights: torch.Tensor,
    count: int,
    jitter: bool = True,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """depths: (N, R, S, 1) coarse samples; weights: (N, R, S-1, 1) their interval weights -> (N, R, count, 1).

    As EG3D: weights smoothed by a max-pool then avg-pool of width 2, +0.01, and the PDF drawn over
    the midpoints of the coarse samples.
    """
    n, r, s, _ = depths.shape
    z = depths.reshape(n * r, s)
    w = weights.reshape(n * r, 1, -1).float()
    w = F.avg_pool1d(F.max_pool1d(w, 2, 1, padding=1), 2, 1).squeeze(1) + 0.01
    mids = 0.5 * (z[:, :-1] + z[:, 1:])
    return _sample_pdf(mids, w[:, 1:-1], count, jitter, generator).reshape(n, r, count, 1)


def merge_sorted(
    depths_a: torch.Tensor, values_a: list[torch.Tensor], depths_b: torch.Tensor, values_b: list[torch.Tensor]
):
    """Concatenate two sample sets (N, R, S_*, .) along S and sort by depth; returns depths, [values...]."""
    depths = torch.cat([depths_a, depths_b], dim=-2)
    depths, order = torch.sort(depths, dim=-2)
    merged = []
    for a, b in zip(values_a, values_b):
        v = torch.cat([a, b], dim=-2)
        merged.append(torch.gather(v, -2, order.expand(-1, -1, -1, v.shape[-1])))
    return depths, merged
