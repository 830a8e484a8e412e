"""Where a model's geometry is wrong, quickly (about 2 minutes on one core): on the first --heads held-out
heads of `nfe eval`'s view set (two views each, 128²), depth error per world label (of the depth range, on
pixels both the world and the model cover), silhouette IoU, PSNR and the mean IoU of the rendered labels over
the labels present, beside the depth error of another world head (the next seed) from the same cameras: a
floor of no knowledge.

A model is a model file, `default`, or a training run's folder (its checkpoint.pt, read while the run goes on).
Run: .venv/bin/python scripts/geometry_probe.py MODEL [MODEL ...] [--heads 20] [--json out.json]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import tempfile
from pathlib import Path

import numpy as np
import torch

from nfe_engine.camera import Camera
from nfe_engine.engine import Engine
from nfe_engine.evaluation.model_eval import EVAL_SET, image_psnr, label_confusion, label_ious
from nfe_engine.labels import LABEL_NAMES, NUM_LABELS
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


def probe(model: str, data: dict, heads: int, others: list[dict]) -> dict:
    engine = Engine.load(model, precision="fp32")
    depth_range = engine.cfg.rendering.ray_end - engine.cfg.rendering.ray_start
    err, count, floor, floor_count = (np.zeros(NUM_LABELS) for _ in range(4))
    confusion = np.zeros((NUM_LABELS, NUM_LABELS), np.int64)
    silhouette, psnr = [], []
    size = data["rgb"].shape[2]
    for h in range(heads):
        face = engine.generate(int(data["seeds"][h]), truncation=1.0)
        for v in range(data["rgb"].shape[1]):
            out = engine.render(
                face,
                Camera.from_label(data["cameras"][h, v]),
                size,
                ("rgb", "labels", "depth", "opacity"),
                jitter=False,
            )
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
            silhouette.append((opaque & mine).sum() / max((opaque | mine).sum(), 1))
            psnr.append(image_psnr(out["rgb"], data["rgb"][h, v] / 255.0))
            confusion += label_confusion(labels, out["labels"])
    iou = label_ious(confusion)
    return {
        "depth_error": float(err.sum() / count.sum() / depth_range),
        "depth_error_other_head": float(floor.sum() / floor_count.sum() / depth_range),
        "silhouette_iou": float(np.mean(silhouette)),
        "psnr": float(np.mean(psnr)),
        "miou": float(np.mean(list(iou.values()))),
        "iou": {k: round(x, 3) for k, x in iou.items()},
        "depth_error_by_label": {
            LABEL_NAMES[i]: round(float(err[i] / count[i] / depth_range), 4) for i in np.flatnonzero(count)
        },
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("models", nargs="+")
    ap.add_argument("--heads", type=int, default=20)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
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
        Path(args.json).write_text(json.dumps({"command": command, "heads": heads, "models": results}, indent=1) + "\n")


if __name__ == "__main__":
    main()
