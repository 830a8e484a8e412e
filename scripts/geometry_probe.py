"""Where a model's geometry is wrong, quickly (about 2 minutes on one core): on the first --heads held-out
heads of `nfe eval`'s view set (two views each, 128²), depth error per world label (of the depth range, on
pixels both the world and the model cover), silhouette IoU, PSNR and the mean IoU of the rendered labels over
the labels present, beside the depth error of another world head (the next seed) from the same cameras: a
floor of no knowledge.

A model is a model file, `default`, or a training run's folder (its checkpoint.pt, read while the run goes on);
or `truth:step` / `truth:taught`, the world's own geometry as a density rendered by the `tiny` preset's sampler
(24 + 24 samples a ray) — as a step at the surface, or as the density the occupancy term teaches
(`field_losses.surface_density`): what that sampler can make of perfect geometry (no colour or labels).
Run: .venv/bin/python scripts/geometry_probe.py MODEL [MODEL ...] [--heads 20] [--json out.json]
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import tempfile
from pathlib import Path

import numpy as np
import torch

from nfe_engine.camera import Camera
from nfe_engine.engine import Engine
from nfe_engine.evaluation.model_eval import EVAL_SET, image_psnr, label_confusion, label_ious
from nfe_engine.labels import LABEL_NAMES, NUM_LABELS
from nfe_engine.training.base import TRAIN_SET
from nfe_engine.training.view_sets import render_view_set


def model_file(model: str, folder: str) -> tuple[str, dict]:
    """A model file for `model`; a run folder's checkpoint is written as one (-> its step and settings)."""
    run = Path(model)
    if not (run.is_dir() and (run / "checkpoint.pt").exists()):
        return model, {}
    from nfe_engine.formats.model_file import save_model
    from nfe_engine.training.configs import WorldTrainConfig
    from nfe_engine.training.world import world_generator

    state = torch.load(run / "checkpoint.pt", map_location="cpu", weights_only=True)
    config = json.loads(state["extra"])["config"]
    known = {f.name for f in dataclasses.fields(WorldTrainConfig)}
    G = world_generator(WorldTrainConfig(**{k: v for k, v in config.items() if k in known}))  # its shapes
    G.load_state_dict(state["modules"]["G"])
    path = str(Path(folder) / f"{run.name}.safetensors")
    save_model(path, G.eval(), source=f"checkpoint of {run}", extra={"steps": int(state["step"])})
    settings = {k: config.get(k) for k in ("init", "heads", "steps", "lr", "weights", "without")}
    return path, {"step": int(state["step"]), "config": settings}


def other_heads(data: dict, heads: int) -> dict:
    """The world's next head (seed order, wrapping) rendered from each head's own cameras: the depth error of
    a model that knows nothing of the head but the world's average build, pose and camera."""
    from nfe_engine.synthetic.world import SyntheticWorld

    world, size = SyntheticWorld(), data["rgb"].shape[2]
    out = []
    for h in range(heads):
        cams = [Camera.from_label(c) for c in data["cameras"][h]]
        seed = int(data["seeds"][(h + 1) % heads])
        r = world.render([SyntheticWorld.params(seed=seed)] * len(cams), cams, size)
        out.append({"depth": r["depth"], "opacity": r["opacity"]})
    return out


def truth_renderer(kind: str):
    """A stand-in for a model: renders head `seed` from `camera` at `size` with the world's signed distance
    as a density (`kind`: step or taught) through the tiny preset's renderer -> depth, opacity (size, size)."""
    from nfe_engine.model.config import preset
    from nfe_engine.rendering.rays import pixel_rays
    from nfe_engine.rendering.renderer import render_rays
    from nfe_engine.synthetic.point_truth import Inside
    from nfe_engine.synthetic.world import SyntheticWorld
    from nfe_engine.training.field_losses import surface_density, truth_field

    if kind not in ("step", "taught"):
        raise SystemExit(f"truth:{kind}: the world's geometry is rendered as truth:step or truth:taught")
    density = surface_density if kind == "taught" else (lambda sdf: torch.where(sdf < 0, 200.0, 0.0))
    world, cfg = SyntheticWorld(), preset("tiny").rendering

    @functools.lru_cache(maxsize=1)  # the head's views are rendered one after another: its scene once
    def head_field(seed: int):
        scene = world.scenes([SyntheticWorld.params(seed=seed)])[0]
        return truth_field(Inside(scene.vertices.numpy(), scene.faces.numpy(), scene.part_faces), density)

    def render(seed: int, camera: Camera, size: int) -> dict:
        field = head_field(seed)
        cam = [torch.from_numpy(m)[None] for m in (camera.cam2world, camera.intrinsics)]
        _, depth, opacity = render_rays(field, *pixel_rays(*cam, size), cfg, jitter=False, ray_chunk=4096)
        return {"depth": depth.reshape(size, size).numpy(), "opacity": opacity.reshape(size, size).numpy()}

    return render, cfg


def probe(model: str, data: dict, heads: int, others: list[dict]) -> dict:
    if model.startswith("truth:"):
        render, rcfg = truth_renderer(model.split(":", 1)[1])
    else:
        engine = Engine.load(model, precision="fp32")
        rcfg = engine.cfg.rendering
    depth_range = rcfg.ray_end - rcfg.ray_start
    err, count, floor, floor_count, pixels = (np.zeros(NUM_LABELS) for _ in range(5))
    extra = 0
    confusion = np.zeros((NUM_LABELS, NUM_LABELS), np.int64)
    silhouette, psnr = [], []
    size = data["rgb"].shape[2]
    for h in range(heads):
        face = None if model.startswith("truth:") else engine.generate(int(data["seeds"][h]), truncation=1.0)
        for v in range(data["rgb"].shape[1]):
            camera = Camera.from_label(data["cameras"][h, v])
            if face is None:
                out = render(int(data["seeds"][h]), camera, size)
            else:
                out = engine.render(face, camera, size, ("rgb", "labels", "depth", "opacity"), jitter=False)
            truth_depth, labels = data["depth"][h, v].astype(np.float32), data["labels"][h, v].astype(np.int64)
            opaque = data["opacity"][h, v] > 250
            hit = opaque & (out["opacity"] > 0.5)
            other_depth = others[h]["depth"][v]
            hit_other = opaque & (others[h]["opacity"][v] > 0.98)
            np.add.at(err, labels[hit], np.abs(out["depth"] - truth_depth)[hit])
            np.add.at(count, labels[hit], 1)
            np.add.at(floor, labels[hit_other], np.abs(other_depth - truth_depth)[hit_other])
            np.add.at(floor_count, labels[hit_other], 1)
            mine = out["opacity"] > 0.5
            np.add.at(pixels, labels[opaque], 1)
            extra += int((mine & (data["opacity"][h, v] < 5)).sum())
            silhouette.append((opaque & mine).sum() / max((opaque | mine).sum(), 1))
            if face is not None:
                psnr.append(image_psnr(out["rgb"], data["rgb"][h, v] / 255.0))
                confusion += label_confusion(labels, out["labels"])
    iou = label_ious(confusion) if psnr else {}
    return {
        "depth_error": float(err.sum() / count.sum() / depth_range),
        "depth_error_other_head": float(floor.sum() / floor_count.sum() / depth_range),
        "silhouette_iou": float(np.mean(silhouette)),
        "psnr": float(np.mean(psnr)) if psnr else None,
        "miou": float(np.mean(list(iou.values()))) if iou else None,
        "iou": {k: round(x, 3) for k, x in iou.items()},
        # of the world's opaque pixels of each label, the share the model covers (opacity over 0.5)
        "covered_by_label": {LABEL_NAMES[i]: round(float(count[i] / pixels[i]), 3) for i in np.flatnonzero(pixels)},
        "covered_outside_world": round(extra / max(pixels.sum(), 1), 4),  # over the world's opaque pixels
        "depth_error_by_label": {
            LABEL_NAMES[i]: round(float(err[i] / count[i] / depth_range), 4) for i in np.flatnonzero(count)
        },
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("models", nargs="+")
    ap.add_argument("--heads", type=int, default=20)
    ap.add_argument("--json", default=None)
    ap.add_argument(
        "--training-heads",
        action="store_true",
        help="probe the first training heads (seeds 1,000,000 ..) instead: what it learnt against what it generalises",
    )
    args = ap.parse_args()
    if args.training_heads:
        view_set = dataclasses.replace(EVAL_SET, first_seed=TRAIN_SET.first_seed, heads=args.heads)
        data = render_view_set(view_set, "out/probe_train_data")
    else:
        data = render_view_set(EVAL_SET, "out/eval_data")
    heads = min(args.heads, len(data["seeds"]))
    others = other_heads(data, heads)
    results = {}
    with tempfile.TemporaryDirectory() as folder:
        for model in args.models:
            path, run = model_file(model, folder)
            results[model] = {**run, **probe(path, data, heads, others)}
            print(json.dumps({model: results[model]}))
    if args.json:
        command = "scripts/geometry_probe.py " + " ".join(args.models) + f" --heads {heads}"
        command += " --training-heads" * args.training_heads
        Path(args.json).write_text(json.dumps({"command": command, "heads": heads, "models": results}, indent=1) + "\n")


if __name__ == "__main__":
    main()
