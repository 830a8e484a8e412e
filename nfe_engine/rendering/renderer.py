"""EG3D's ImportanceRenderer as a composition: stratified pass, importance pass, merge, march.

The field is any callable from points (N, M, 3) to raw density (N, M, 1) and features (N, M, C);
here features are 32 colour channels, followed by 15 semantic logits for a disentangled model.
`reference=True` renders exactly as EG3D's code (merge and sort every feature, midpoint-average,
composite); the default marches density and depth only and composites features per sample set
(see ray_marcher.py), with equal results.

`coarse_gradients(False)` (training's `coarse_grad=False`) renders the same values but differentiates
only the importance pass: the coarse samples enter the march as constants. It saves the coarse pass's
backward (a base step 1.2x faster, its gradient at cosine 0.996 with the full one; `nfe bench train`).
EG3D differentiates both passes.
"""

from __future__ import annotations

import contextlib
import contextvars
from collections.abc import Callable, Iterator

import torch

from ..model.config import RenderingConfig
from ..model.precision import full_precision
from .ray_marcher import composite_depth, interval_weights, march, sample_weights
from .sampling import importance_depths, merge_sorted, stratified_depths

Field = Callable[[torch.Tensor], tuple[torch.Tensor, torch.Tensor]]
_COARSE_GRAD = contextvars.ContextVar("coarse_grad", default=True)


@contextlib.contextmanager
def coarse_gradients(enabled: bool) -> Iterator[None]:
    """Within: whether renders differentiate the coarse (stratified) pass. Off, only the importance pass
    carries gradients (a model without one keeps its coarse gradients: it has nothing else)."""
    token = _COARSE_GRAD.set(bool(enabled))
    try:
        yield
    finally:
        _COARSE_GRAD.reset(token)


def _render_chunk(field: Field, origins, dirs, cfg: RenderingConfig, jitter: bool, generator, reference: bool):
    n, r, _ = origins.shape

    def query(depths):
        pts = (origins.unsqueeze(-2) + depths * dirs.unsqueeze(-2)).reshape(n, -1, 3)
        sigma, feats = field(pts)
        sigma, feats = sigma.float(), feats.float()  # the decoder may have run in bf16 (training under autocast)
        s = depths.shape[2]
        return sigma.reshape(n, r, s, 1), feats.reshape(n, r, s, feats.shape[-1])

    coarse = stratified_depths(
        n, r, cfg.ray_start, cfg.ray_end, cfg.depth_resolution, jitter, generator, origins.device
    )
    frozen = cfg.depth_resolution_importance > 0 and not _COARSE_GRAD.get()
    with torch.set_grad_enabled(torch.is_grad_enabled() and not frozen):
        sets = [(coarse, *query(coarse))]
    if cfg.depth_resolution_importance > 0:
        with full_precision(origins.device):
            weights, _ = interval_weights(sets[0][1], coarse)
            fine = importance_depths(coarse, weights, cfg.depth_resolution_importance, jitter, generator)
        sets.append((fine, *query(fine)))
    with full_precision(origins.device):  # the march in float32: bf16 would round opacity and depth
        return _composite(sets, reference)


def _composite(sets: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]], reference: bool):
    """(depths, sigma, features) per sample set -> features, depth, opacity, and the depth range sampled."""
    if reference:
        depths, sigma, feats = sets[0]
        if len(sets) > 1:
            depths, (feats, sigma) = merge_sorted(depths, [feats, sigma], sets[1][0], [sets[1][2], sets[1][1]])
        composite, depth, weights = march(feats, sigma, depths)
        return composite, depth, weights.sum(dim=2), depths.amin(), depths.amax()
    depths = torch.cat([s[0] for s in sets], dim=2)
    sigma = torch.cat([s[1] for s in sets], dim=2)
    depths_sorted, order = torch.sort(depths, dim=2)
    weights, depths_mid = interval_weights(torch.gather(sigma, 2, order), depths_sorted)
    per_sample = torch.empty_like(depths).scatter_(2, order, sample_weights(weights))
    composite, start = 0, 0
    for d, _, f in sets:  # sum_j weight_j * feature_j as one batched matrix product per sample set
        w = per_sample[:, :, start : start + d.shape[2]]
        composite = composite + torch.matmul(w.transpose(-1, -2), f).squeeze(-2)
        start += d.shape[2]
    return composite, composite_depth(weights, depths_mid), weights.sum(dim=2), depths.amin(), depths.amax()


def render_rays(
    field: Field,
    origins: torch.Tensor,
    dirs: torch.Tensor,
    cfg: RenderingConfig,
    jitter: bool = True,
    generator: torch.Generator | None = None,
    ray_chunk: int | None = None,
    reference: bool = False,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """origins, dirs: (N, R, 3) -> features (N, R, C), depth (N, R, 1), opacity (N, R, 1).

    Rays are rendered in chunks of `ray_chunk` to bound memory; the result does not depend on the
    chunk size except through the order in which jitter is drawn. Depth is clamped to the range of
    all depths sampled, as EG3D does.
    """
    r = origins.shape[1]
    step = r if ray_chunk is None else ray_chunk
    parts = [
        _render_chunk(field, origins[:, i : i + step], dirs[:, i : i + step], cfg, jitter, generator, reference)
        for i in range(0, r, step)
    ]
    feats, depth, opacity = (torch.cat([p[i] for p in parts], dim=1) for i in range(3))
    low = torch.stack([p[3] for p in parts]).amin()
    high = torch.stack([p[4] for p in parts]).amax()
    return feats, torch.clamp(depth, low, high), opacity  # EG3D clamps to the range sampled in the batch
