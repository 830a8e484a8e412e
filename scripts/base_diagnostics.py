"""What limits the base generator: results/base_diagnostics.json (the model card's known limits).

- under- or over-fitting: PSNR of the super-resolved image on training heads vs held-out heads;
- where the error is: PSNR on the world's background pixels (opacity 0) and on the head (opacity 1),
  beside a predictor that knows no head at all (the mean image of the set, per pixel);
- what the neural rendering resolution allows: the world's own 128^2 renders reduced to the neural
  size and enlarged again (bilinear, bicubic) give the PSNR of a perfect low-resolution image
  enlarged without detail (the super-resolution must add what is above it).
The mean image is scored on the views it is the mean of (slightly optimistic for it). Views are
rendered into out/base_data and out/eval_data when missing (a few minutes).

Run: .venv/bin/python scripts/base_diagnostics.py [BASE_MODEL] [OUT_JSON]
(defaults: nfe_engine/weights/default_base.safetensors, results/base_diagnostics.json). About a minute
with the views rendered.
"""

import dataclasses
import json
import sys
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from nfe_engine.camera import Camera
from nfe_engine.evaluation.base_eval import evaluate_base
from nfe_engine.formats.model_file import load_model
from nfe_engine.training.base import EVAL_SET, TRAIN_SET, view_targets
from nfe_engine.training.view_sets import render_view_set

HEADS = 25  # of each set


def _psnr(err: torch.Tensor) -> float:
    return float(-10 * torch.log10(err.mean()))


@torch.no_grad()
def regions(G, data: dict[str, np.ndarray]) -> dict:
    """PSNR of G's image on background and head pixels, and the mean-image predictor's."""
    idx = np.arange(data["rgb"].shape[0] * data["rgb"].shape[1])
    t = view_targets(data, idx, G.cfg.rendering.neural_rendering_resolution, G.cfg.rendering.white_back)
    frontal = torch.from_numpy(Camera.frontal().label()).float().expand(len(idx), -1)
    image = G(G.mapping(t["z"], frontal), t["camera"], jitter=False)["image"].clamp(-1, 1)
    opacity = torch.from_numpy(data["opacity"].reshape(len(idx), 1, *data["opacity"].shape[2:])).float() / 255
    err = ((image - t["rgb"]) / 2).square().mean(1, keepdim=True)
    mean_err = ((t["rgb"].mean(0, keepdim=True) - t["rgb"]) / 2).square().mean(1, keepdim=True)
    bg, head = opacity < 0.01, opacity > 0.99
    return {
        "psnr": _psnr(err),
        "psnr_background": _psnr(err[bg]),
        "psnr_head": _psnr(err[head]),
        "mean_image_psnr": _psnr(mean_err),
        "mean_image_psnr_head": _psnr(mean_err[head]),
        "background_fraction": float(bg.float().mean()),
        "views": int(len(idx)),
    }


def resolution_ceiling(data: dict[str, np.ndarray], sizes=(32, 64)) -> dict:
    rgb = torch.from_numpy(data["rgb"].reshape(-1, *data["rgb"].shape[2:])).permute(0, 3, 1, 2).float() / 255
    out = {}
    for size in sizes:
        low = F.interpolate(rgb, size=(size, size), mode="area")
        for mode in ("bilinear", "bicubic"):
            up = F.interpolate(low, size=rgb.shape[-2:], mode=mode, align_corners=False).clamp(0, 1)
            out[f"{size}_{mode}"] = float((-10 * torch.log10((up - rgb).square().mean((1, 2, 3)))).mean())
    return out


def main(model: str, out: Path) -> dict:
    torch.manual_seed(0)
    G, _ = load_model(model)
    G.eval()
    train = render_view_set(dataclasses.replace(TRAIN_SET, heads=HEADS), "out/base_data")  # the first training heads
    held = {k: v[:HEADS] for k, v in render_view_set(EVAL_SET, "out/eval_data").items()}
    result = {
        "model": model,
        "train_heads": {**evaluate_base(G, train), "first_seed": TRAIN_SET.first_seed, "heads": HEADS},
        "held_out_heads": {**evaluate_base(G, held), "first_seed": EVAL_SET.first_seed, "heads": HEADS},
        "held_out_regions": regions(G, held),
        "resolution_ceiling_psnr": resolution_ceiling(held),
        "neural_resolution": G.cfg.rendering.neural_rendering_resolution,
        "image_resolution": G.cfg.image_resolution,
    }
    out.write_text(json.dumps(result, indent=1) + "\n")
    return result


if __name__ == "__main__":
    args = sys.argv[1:]
    print(
        json.dumps(
            main(
                args[0] if args else "nfe_engine/weights/default_base.safetensors",
                Path(args[1] if len(args) > 1 else "results/base_diagnostics.json"),
            ),
            indent=1,
        )
    )
