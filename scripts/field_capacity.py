"""What the `tiny` field can hold of one head when nothing but the field is in the way: the default model's
planes of a training head made free parameters (at their 64², or upsampled to --resolution) and its decoder
tuned, taught either at the head's 3-D points (`--supervision points`: occupancy, colour, labels,
`field_losses.py`) or by the world's renders of it (`--supervision renders`: 64² patches of 128² views from
the training poses, each step a new view: premultiplied colour, opacity, depth and labels, the world stage's
image terms at full resolution). Then rendered at 128² from three other cameras against the world: depth
error (of the depth range, on pixels both cover), its bias, silhouette IoU, the cover outside the world's
silhouette (a share of the world's opaque pixels), PSNR of the neural image and the labels' mIoU, before and
after. The figures after a render fit are the ceiling of the preset's field for a generator that makes
perfect planes.

Run: .venv/bin/python scripts/field_capacity.py [--supervision points|renders] [--resolution 64] [--steps 600]
[--heads 1] [--json out.json] (about a minute a head and 600 point steps on one core at 64²; the point set of
100 training heads is built once)
"""

from __future__ import annotations

import argparse
import copy
import json
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from nfe_engine.camera import Camera, PoseDistribution
from nfe_engine.engine import Engine
from nfe_engine.evaluation.model_eval import image_psnr, label_confusion, label_ious
from nfe_engine.model.generator import TriPlaneField
from nfe_engine.synthetic.point_truth import PointSet, build_point_set
from nfe_engine.synthetic.world import SyntheticWorld
from nfe_engine.training.base import TRAIN_SET, mode_pool
from nfe_engine.training.field_losses import field_losses, point_batch
from nfe_engine.training.world import POINT_DATA, ray_length, sample_delta

YAWS = (-25.0, 0.0, 25.0)


def measure(G, field, seed: int, world: SyntheticWorld) -> dict:
    r = G.cfg.rendering
    depth_range = r.ray_end - r.ray_start
    rows, confusion = [], 0
    for yaw in YAWS:
        cam = Camera.orbit(yaw, 5.0)
        ref = world.render([SyntheticWorld.params(seed=seed)], [cam], 128)
        with torch.no_grad():
            pose = [torch.from_numpy(m)[None] for m in (cam.cam2world, cam.intrinsics)]
            out = G.render_field(field, *pose, 128, jitter=False)
        depth, opacity = out["depth"][0, 0].numpy(), out["opacity"][0, 0].numpy()
        mine = opacity > 0.5
        opaque = ref["opacity"][0] > 0.98
        both = opaque & mine
        diff = (depth - ref["depth"][0])[both] / depth_range
        labels = np.where(mine, out["logits"][0].argmax(0).numpy(), 0)
        confusion = confusion + label_confusion(ref["labels"][0], labels)
        raw = out["rgb_raw"][0].permute(1, 2, 0).numpy() * 0.5 + 0.5
        rows.append(
            (
                np.abs(diff).mean(),
                diff.mean(),
                (opaque & mine).sum() / (opaque | mine).sum(),
                (mine & (ref["opacity"][0] < 0.02)).sum() / opaque.sum(),
                image_psnr(raw, ref["rgb"][0] * ref["opacity"][0][..., None]),
            )
        )
    m = np.mean(rows, axis=0)
    return {
        "depth_error": round(m[0], 4),
        "depth_bias": round(m[1], 4),
        "silhouette_iou": round(m[2], 3),
        "cover_outside": round(m[3], 3),
        "psnr": round(m[4], 2),
        "miou": round(float(np.mean(list(label_ious(confusion).values()))), 3),
    }


def render_views(seed: int, world: SyntheticWorld, count: int, rng) -> dict[str, torch.Tensor]:
    """`count` views of head `seed` at 128² from the training poses: cam2world (V, 4, 4), intrinsics (V, 3, 3),
    raw (V, 3, 128, 128) premultiplied colour in [-1, 1], opacity (V, 1, 128, 128), depth, labels (V, 128, 128)."""
    cams = PoseDistribution().sample(rng, count)
    ref = world.render([SyntheticWorld.params(seed=seed)] * count, cams, 128)
    alpha = torch.from_numpy(ref["opacity"])[:, None]
    return {
        "cam2world": torch.from_numpy(np.stack([c.cam2world for c in cams])).float(),
        "intrinsics": torch.from_numpy(np.stack([c.intrinsics for c in cams])).float(),
        "raw": torch.from_numpy(ref["rgb"]).permute(0, 3, 1, 2) * alpha * 2 - 1,
        "opacity": alpha,
        "depth": torch.from_numpy(ref["depth"])[:, None],
        "labels": torch.from_numpy(ref["labels"]).long(),
    }


def render_terms(G, field, views: dict[str, torch.Tensor], rng) -> torch.Tensor:
    """The world stage's image terms on a 64² patch of one view (a random place, half or all of the side)."""
    v = int(rng.integers(len(views["raw"])))
    side = 128 if rng.random() < 0.5 else 64
    u0, v0 = (int(x) for x in rng.integers(0, 128 - side + 1, 2))
    K = views["intrinsics"][v].clone()
    share = side / 128
    K[0, 0] /= share
    K[1, 1] /= share
    K[0, 2] = (K[0, 2] - u0 / 128) / share
    K[1, 2] = (K[1, 2] - v0 / 128) / share
    crop = (slice(None), slice(v0, v0 + side), slice(u0, u0 + side))
    factor = side // 64
    raw = F.avg_pool2d(views["raw"][v][crop], factor)
    alpha = F.avg_pool2d(views["opacity"][v][crop], factor)
    depth = F.avg_pool2d(views["depth"][v][crop], factor)
    labels = mode_pool(views["labels"][v : v + 1][crop], factor)
    out = G.render_field(field, views["cam2world"][v : v + 1], K[None], 64)
    covered = (alpha > 0.98).float()
    return (
        (out["rgb_raw"][0] - raw).abs().mean()
        + (out["opacity"][0] - alpha).abs().mean()
        + 5 * ((out["depth"][0] - depth).abs() * covered).sum() / covered.sum().clamp(min=1)
        + F.cross_entropy(out["logits"], labels)
    )


def fit(engine, truth, h: int, resolution: int, steps: int, world, supervision: str) -> dict:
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
    views = render_views(seed, world, 64, rng) if supervision == "renders" else None
    for _ in range(steps):
        field = TriPlaneField(decoder, planes, stats, G.cfg.rendering.box_warp)
        if views is not None:
            loss = render_terms(G, field, views, rng)
        else:
            terms = field_losses(field, point_batch(truth, np.array([h]), (4096, 4096, 4096), rng), delta, length)
            loss = terms["occupancy"] + 5 * terms["colour"] + terms["labels"]
        opt.zero_grad()
        loss.backward()
        opt.step()
    after = measure(G, TriPlaneField(decoder, planes.detach(), stats, G.cfg.rendering.box_warp), seed, world)
    return {"seed": seed, "shipped": before, "fitted": after, "last_loss": round(float(loss.detach()), 3)}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--resolution", type=int, default=64)
    ap.add_argument("--steps", type=int, default=600)
    ap.add_argument("--heads", type=int, default=1)
    ap.add_argument("--supervision", choices=("points", "renders"), default="points")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    engine = Engine.load("default", precision="fp32")
    truth = build_point_set(PointSet(TRAIN_SET.first_seed, 100), POINT_DATA, 4.0)
    world = SyntheticWorld()
    rows = [fit(engine, truth, h, args.resolution, args.steps, world, args.supervision) for h in range(args.heads)]
    for row in rows:
        print(json.dumps(row))
    if args.json:
        Path(args.json).write_text(json.dumps({"args": vars(args), "heads": rows}, indent=1) + "\n")


if __name__ == "__main__":
    main()
