"""Short ablations of the world stage's terms: each variant trains the shipped default model for a few steps
on a few heads (every term of `nfe train world`'s losses unless turned off), then measures what its renders
and its field hold on those heads' views. A term that hurts shows here within 80 steps; a long run is the
only test of what it adds.

    .venv/bin/python scripts/world_ablation.py --out results/world_ablation.json \
        --variant images --variant "images+points" --variant "images+points-occupancy"

A variant is a `+`-joined list of groups (images, points, patch, lpips, sim) and `-term` exclusions, or
`term=weight` overrides; the figures (lower is better but for the accuracies):
  l1_raw, opacity, depth, ce  the neural render against the world's at the neural size, the terms' own measures
  fog                         share of box points more than 0.01 outside every surface whose one-sample
                              opacity is over 0.05
  near_inside_4               share of inside points near the surface opaque over four samples (the
                              light a surface stops within four ray samples)
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

import numpy as np
import torch
import torch.nn.functional as F

from nfe_engine.formats.atomic import write_file
from nfe_engine.formats.model_file import load_model
from nfe_engine.synthetic.point_truth import PointSet, box_points, build_point_set
from nfe_engine.training.base import pose_conditioning, view_targets
from nfe_engine.training.configs import WorldTrainConfig
from nfe_engine.training.field_losses import FREE_BEYOND, point_batch
from nfe_engine.training.view_sets import ViewSet, render_view_set
from nfe_engine.training.world import patch_targets, sample_delta, world_losses

GROUPS = {
    "images": ("l1_raw", "l1", "depth", "opacity", "ce"),
    "points": ("occupancy", "colour", "labels"),
    "patch": ("patch",),
    "lpips": ("lpips",),
    "sim": ("sim",),
}
MEASURED = ("l1_raw", "opacity", "depth", "ce")


def variant_weights(spec: str) -> dict[str, float]:
    """'images+points-occupancy' or 'images+occupancy=0.1' -> the weights of the terms it trains."""
    defaults = {**WorldTrainConfig().weights, "occupancy": 1.0}  # the occupancy term, off by default, at weight 1
    weights: dict[str, float] = {}
    for part in spec.replace("-", "+-").split("+"):
        if not part:
            continue
        if part.startswith("-"):
            weights.pop(part[1:], None)
        elif "=" in part:
            name, value = part.split("=")
            weights[name] = float(value)
        else:
            weights.update({k: defaults[k] for k in GROUPS[part]})
    return weights


@torch.no_grad()
def measure(G, data, truth, heads: np.ndarray, views: int, cfg: WorldTrainConfig) -> dict[str, float]:
    G.eval()
    raw = G.cfg.rendering.neural_rendering_resolution
    out = dict.fromkeys(MEASURED, 0.0)
    probe = dataclasses.replace(cfg, weights=dict.fromkeys(MEASURED, 1.0), batch=len(heads))
    points = point_batch(truth, heads, (256, 256, 256), np.random.default_rng(5))
    for v in range(views):
        t = view_targets(data, heads * views + v, raw)
        _, terms = world_losses(G, t, points, None, probe, t["camera"].clone())
        for k in MEASURED:
            out[k] += terms[k] / views
    t = view_targets(data, heads * views, raw)
    normalised, stats = G.normalised_planes(G.backbone.mapping(t["z"], t["camera"]))
    field = G.field(normalised, stats)
    delta = sample_delta(G)

    def opacity(p: np.ndarray, samples: int) -> torch.Tensor:
        sigma, _ = field(torch.from_numpy(p.astype(np.float32)))
        return 1 - torch.exp(-samples * F.softplus(sigma[..., 0] - 1) * delta)

    box, box_sdf = box_points(truth, heads, 20000, np.random.default_rng(7))
    out["fog"] = float((opacity(box, 1) > 0.05)[torch.from_numpy(box_sdf > FREE_BEYOND)].float().mean())
    near_in = torch.from_numpy(truth["near_sdf"][heads] < 0)
    out["near_inside_4"] = float((opacity(truth["near_pos"][heads], 4) > 0.5)[near_in].float().mean())
    G.train()
    return {k: round(v, 4) for k, v in out.items()}


def run(spec: str, steps: int, heads: int, views: int, lr: float, model: str, cache: str) -> dict:
    torch.manual_seed(0)
    truth = build_point_set(PointSet(1_000_000, heads), f"{cache}/points", 1.0, workers=1)
    data = render_view_set(ViewSet(1_000_000, heads, views, 128, 40.0), f"{cache}/views", workers=1)
    G, _ = load_model(model)
    G.train().requires_grad_(True)
    G.set_precision("fp32")
    weights = variant_weights(spec)
    cfg = WorldTrainConfig(heads=heads, views=views, batch=min(3, heads), point_heads=heads, weights=weights)
    lpips = None
    if "lpips" in weights:
        from nfe_engine.losses.lpips import LPIPS

        lpips = LPIPS.pretrained()
    opt = torch.optim.Adam(G.parameters(), lr=lr, betas=cfg.betas)
    rng = np.random.default_rng(0)
    ids = np.arange(heads)
    raw = G.cfg.rendering.neural_rendering_resolution
    result = {"variant": spec, "weights": weights, "before": measure(G, data, truth, ids, views, cfg)}
    t0 = time.time()
    counts = (cfg.surface_points, cfg.near_points, cfg.free_points)
    for _ in range(steps):
        t = view_targets(data, ids * views + rng.integers(0, views, heads), raw)
        t = {**t, **patch_targets(t, cfg.batch, raw, False, rng)}
        cond = pose_conditioning(t["camera"], rng, cfg.swap_prob)
        loss, _ = world_losses(G, t, point_batch(truth, ids, counts, rng), lpips, cfg, cond)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    result["after"] = measure(G, data, truth, ids, views, cfg)
    result["seconds_per_step"] = round((time.time() - t0) / steps, 2)
    return result


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--variant", action="append", required=True)
    ap.add_argument("--steps", type=int, default=80)
    ap.add_argument("--heads", type=int, default=4)
    ap.add_argument("--views", type=int, default=2)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--model", default="nfe_engine/weights/default.safetensors")
    ap.add_argument("--cache", default="out/world_ablation")
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    results = []
    for spec in args.variant:
        results.append(run(spec, args.steps, args.heads, args.views, args.lr, args.model, args.cache))
        print(json.dumps(results[-1]), flush=True)
        command = "scripts/world_ablation.py " + " ".join(f'--variant "{v}"' for v in args.variant)
        write_file(args.out, json.dumps({"command": command, "steps": args.steps, "runs": results}, indent=1))


if __name__ == "__main__":
    main()
