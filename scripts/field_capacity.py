"""How well the point terms alone can shape one head when nothing but the field is in the way: the default
model's planes of a training head made free parameters (at their 64², or upsampled to --resolution) and its
decoder tuned, on that head's 3-D truth (occupancy, colour, labels; `field_losses.py`), then rendered from
three cameras against the world: depth error (of the depth range, on pixels both cover), its bias, silhouette
IoU, and the cover outside the world's silhouette (a share of the world's opaque pixels), before and after.

Run: .venv/bin/python scripts/field_capacity.py [--resolution 64] [--steps 600] [--heads 1] [--json out.json]
(about a minute a head and 600 steps on one core at 64²; the point set of 100 training heads is built once)
"""

from __future__ import annotations

import argparse
import copy
import json
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from nfe_engine.camera import Camera
from nfe_engine.engine import Engine
from nfe_engine.model.generator import TriPlaneField
from nfe_engine.synthetic.point_truth import PointSet, build_point_set
from nfe_engine.synthetic.world import SyntheticWorld
from nfe_engine.training.base import TRAIN_SET
from nfe_engine.training.field_losses import field_losses, point_batch
from nfe_engine.training.world import POINT_DATA, ray_length, sample_delta

YAWS = (-25.0, 0.0, 25.0)


def measure(G, field, seed: int, world: SyntheticWorld) -> dict:
    r = G.cfg.rendering
    depth_range = r.ray_end - r.ray_start
    rows = []
    for yaw in YAWS:
        cam = Camera.orbit(yaw, 5.0)
        ref = world.render([SyntheticWorld.params(seed=seed)], [cam], 128)
        with torch.no_grad():
            pose = [torch.from_numpy(m)[None] for m in (cam.cam2world, cam.intrinsics)]
            out = G.render_field(field, *pose, 128, jitter=False)
        depth, mine = out["depth"][0, 0].numpy(), out["opacity"][0, 0].numpy() > 0.5
        opaque = ref["opacity"][0] > 0.98
        both = opaque & mine
        diff = (depth - ref["depth"][0])[both] / depth_range
        rows.append(
            (
                np.abs(diff).mean(),
                diff.mean(),
                (opaque & mine).sum() / (opaque | mine).sum(),
                (mine & (ref["opacity"][0] < 0.02)).sum() / opaque.sum(),
            )
        )
    m = np.mean(rows, axis=0)
    return {
        "depth_error": round(m[0], 4),
        "depth_bias": round(m[1], 4),
        "silhouette_iou": round(m[2], 3),
        "cover_outside": round(m[3], 3),
    }


def fit(engine, truth, h: int, resolution: int, steps: int, world) -> dict:
    G = engine.generator
    seed = TRAIN_SET.first_seed + h
    face = engine.generate(seed)
    normalised, stats = G.normalised_planes(face.ws)
    before = measure(G, G.field(normalised, stats), seed, world)
    planes = normalised.detach().clone()
    if resolution != planes.shape[-1]:
        n, k, c, height, width = planes.shape
        flat = F.interpolate(planes.reshape(n, k * c, height, width), size=(resolution, resolution), mode="bilinear")
        planes = flat.reshape(n, k, c, resolution, resolution)
    planes.requires_grad_(True)
    decoder = copy.deepcopy(G.decoder).requires_grad_(True)
    opt = torch.optim.Adam([{"params": [planes], "lr": 1e-2}, {"params": decoder.parameters(), "lr": 1e-3}])
    rng = np.random.default_rng(0)
    delta, length = sample_delta(G), ray_length(G)
    for _ in range(steps):
        batch = point_batch(truth, np.array([h]), (4096, 4096, 4096), rng)
        terms = field_losses(TriPlaneField(decoder, planes, stats, G.cfg.rendering.box_warp), batch, delta, length)
        loss = terms["occupancy"] + 5 * terms["colour"] + terms["labels"]
        opt.zero_grad()
        loss.backward()
        opt.step()
    after = measure(G, TriPlaneField(decoder, planes.detach(), stats, G.cfg.rendering.box_warp), seed, world)
    return {"seed": seed, "shipped": before, "fitted": after, "occupancy_term": round(float(terms["occupancy"]), 3)}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--resolution", type=int, default=64)
    ap.add_argument("--steps", type=int, default=600)
    ap.add_argument("--heads", type=int, default=1)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    engine = Engine.load("default", precision="fp32")
    truth = build_point_set(PointSet(TRAIN_SET.first_seed, 100), POINT_DATA, 4.0)
    world = SyntheticWorld()
    rows = [fit(engine, truth, h, args.resolution, args.steps, world) for h in range(args.heads)]
    for row in rows:
        print(json.dumps(row))
    if args.json:
        Path(args.json).write_text(json.dumps({"args": vars(args), "heads": rows}, indent=1) + "\n")


if __name__ == "__main__":
    main()
