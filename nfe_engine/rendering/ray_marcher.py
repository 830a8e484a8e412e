"""EG3D's MipRayMarcher2: composite per-sample features at interval midpoints.

For samples at depths t_0..t_{S-1}, interval i has depth (t_i + t_{i+1})/2, length d_i = t_{i+1} - t_i,
density sigma_i = softplus(mean of the two raw densities - 1), alpha_i = 1 - exp(-sigma_i d_i) and
weight w_i = alpha_i * prod_{j<i} (1 - alpha_j + 1e-10). Features, depth and opacity are
sum_i w_i f_i, sum_i w_i t_i / sum_i w_i (clamped to the sampled range) and sum_i w_i.

`march` is that formulation. The renderer's fast path uses `interval_weights` on density and depth
only, then `sample_weights`: since interval i averages samples i and i+1, sum_i w_i (f_i + f_{i+1})/2
equals sum_j f_j (w_{j-1} + w_j)/2, so features are composited with one weighted sum per sample set
and are never midpoint-averaged, gathered or sorted.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def interval_weights(densities: torch.Tensor, depths: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """densities (raw), depths: (N, R, S, 1), sorted along S -> weights (N, R, S-1, 1), midpoint depths
    (N, R, S-1, 1)."""
    deltas = depths[:, :, 1:] - depths[:, :, :-1]
    densities_mid = F.softplus((densities[:, :, :-1] + densities[:, :, 1:]) / 2 - 1)
    depths_mid = (depths[:, :, :-1] + depths[:, :, 1:]) / 2
    alpha = 1 - torch.exp(-densities_mid * deltas)
    shifted = torch.cat([torch.ones_like(alpha[:, :, :1]), 1 - alpha + 1e-10], dim=-2)
    return alpha * torch.cumprod(shifted, dim=-2)[:, :, :-1], depths_mid


def composite_depth(weights: torch.Tensor, depths_mid: torch.Tensor) -> torch.Tensor:
    """Weighted mean depth (N, R, 1); inf where the weights sum to 0. EG3D then clamps it to the range
    of all depths sampled in the batch, which the renderer does once all ray chunks are done. The division
    is guarded so that empty rays give no NaN gradient (EG3D's 0/0 -> nan_to_num does in backward)."""
    total = weights.sum(dim=2)
    depth = torch.sum(weights * depths_mid, dim=-2) / total.clamp(min=torch.finfo(total.dtype).tiny)
    return torch.where(total > 0, depth, torch.full_like(depth, float("inf")))


def march(
    features: torch.Tensor, densities: torch.Tensor, depths: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Reference. features: (N, R, S, C); densities (raw): (N, R, S, 1); depths: (N, R, S, 1) sorted along S.

    Returns composited features (N, R, C), depth (N, R, 1; unclamped, see `composite_depth`) and
    interval weights (N, R, S-1, 1).
    """
    weights, depths_mid = interval_weights(densities, depths)
    features_mid = (features[:, :, :-1] + features[:, :, 1:]) / 2
    composite = torch.sum(weights * features_mid, dim=-2)
    return composite, composite_depth(weights, depths_mid), weights


def sample_weights(weights: torch.Tensor) -> torch.Tensor:
    """Interval weights (N, R, S-1, 1) -> per-sample weights (N, R, S, 1): (w_{j-1} + w_j) / 2."""
    pad = torch.zeros_like(weights[:, :, :1])
    return (torch.cat([pad, weights], dim=2) + torch.cat([weights, pad], dim=2)) / 2
