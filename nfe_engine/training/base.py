"""Stage 1: train an EG3D-structured generator to reproduce the synthetic world from its latent.

The stand-in for pretrained EG3D. Head s of the world is the generator's seed s (same Gaussian
latent), so training is supervised multi-view regression: for a batch of (head, camera) pairs,
z -> mapping (conditioned as EG3D: on the rendering camera, swapped for a random pose with
probability `swap_prob`) -> planes -> neural render at the model's resolution -> super-resolution,
with
  L = l1_raw * L1(raw RGB, target premultiplied on black, area-downsampled)
    + l1 * L1(SR RGB, target) + lpips * LPIPS-VGG(SR RGB, target)
    + depth * L1(depth, target depth) on covered pixels + opacity * L1(opacity, target coverage).
The raw target is premultiplied because the neural field has no background: rays that hit nothing
composite to zero features, and the super-resolution paints the world's backdrop from ws.
Adam; w_avg tracked as EG3D does (for truncation).
"""

from __future__ import annotations

import dataclasses
import os
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from ..camera import Camera, PoseDistribution
from ..labels import NUM_LABELS
from ..losses.lpips import LPIPS
from ..model.config import preset
from ..model.generator import TriPlaneGenerator
from ..model.precision import resolve_precision
from ..synthetic.world import world_latent
from .configs import TRAIN_HEADS, TRAIN_VIEWS, BaseTrainConfig
from .loop import (
    Deadline,
    end_distributed,
    finish_run,
    init_distributed,
    save_checkpoint,
    set_cosine_lr,
    start_run,
    stop_together,
    training_step,
)
from .view_sets import ViewSet, render_view_set

TRAIN_SET = ViewSet(first_seed=1_000_000, heads=TRAIN_HEADS, views=TRAIN_VIEWS, size=128, yaw_range=40.0)
EVAL_SET = ViewSet(first_seed=900_000, heads=50, views=2, size=128, yaw_range=35.0)
TRAIN_DATA, EVAL_DATA = "out/base_data", "out/eval_data"  # where the commands cache their renders by default


def view_targets(
    data: dict[str, np.ndarray], idx: np.ndarray, raw_size: int, white_back: bool = False
) -> dict[str, torch.Tensor]:
    """The batch's supervision. The raw target is the world's render premultiplied by its coverage onto
    what the field shows where rays hit nothing: black, or white for a `white_back` field."""
    views = data["rgb"].shape[1]
    h, v = idx // views, idx % views
    rgb = torch.from_numpy(data["rgb"][h, v]).permute(0, 3, 1, 2).float() / 255  # (B, 3, S, S) in [0, 1]
    opacity = torch.from_numpy(data["opacity"][h, v]).float()[:, None] / 255
    depth = torch.from_numpy(data["depth"][h, v].astype(np.float32))[:, None]
    factor = rgb.shape[-1] // raw_size
    premult = F.avg_pool2d(rgb * opacity + (1 - opacity if white_back else 0), factor)  # at the neural size
    return {
        "rgb": rgb * 2 - 1,
        "raw": premult * 2 - 1,
        "opacity_raw": F.avg_pool2d(opacity, factor),
        **dict(zip(("depth_raw", "covered_raw"), pooled_depth(depth, opacity, factor))),
        "labels_raw": mode_pool(torch.from_numpy(data["labels"][h, v]), factor),  # the world's, at the neural size
        "opacity": opacity,  # (B, 1, S, S), (B, 1, S, S) and (B, S, S): at the full size, for patches
        "depth": depth,
        "labels": torch.from_numpy(data["labels"][h, v]).long(),
        "camera": torch.from_numpy(data["cameras"][h, v]),
        "z": torch.from_numpy(np.stack([world_latent(int(s)).reshape(-1) for s in data["seeds"][h]])).float(),
    }


def pooled_depth(depth: torch.Tensor, opacity: torch.Tensor, factor: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(..., S, S) depth and opacity -> the opacity-weighted depth of each factor x factor block (..., S/f, S/f),
    and where the world covers the whole block (1, else 0): depth is compared there only."""
    cover = F.avg_pool2d(opacity, factor)
    return F.avg_pool2d(depth * opacity, factor) / cover.clamp(min=1e-6), (cover > 0.99).float()


def mode_pool(labels: torch.Tensor, factor: int) -> torch.Tensor:
    """(B, S, S) labels -> (B, S / factor, S / factor) long: the most frequent label of each block."""
    one_hot = F.one_hot(labels.long(), NUM_LABELS).permute(0, 3, 1, 2).float()
    return F.avg_pool2d(one_hot, factor).argmax(1)


def base_losses(
    G: TriPlaneGenerator,
    t: dict[str, torch.Tensor],
    lpips: LPIPS | None,
    cfg: BaseTrainConfig,
    cond: torch.Tensor,
    generator: torch.Generator | None = None,
    update_w_avg: bool = True,
) -> tuple[torch.Tensor, dict]:
    """Weighted sum of the stage-1 losses for one batch, and each term."""
    ws = G.backbone.mapping(t["z"], cond, update_w_avg=update_w_avg)
    normalised, stats = G.normalised_planes(ws)
    cam = t["camera"]
    out = G.render_field(
        G.field(normalised, stats),
        cam[:, :16].reshape(-1, 4, 4),
        cam[:, 16:].reshape(-1, 3, 3),
        jitter=True,
        generator=generator,
    )
    image = G.superresolve(out["feature_image"], ws)
    terms = {
        "l1_raw": (out["rgb_raw"] - t["raw"]).abs().mean(),
        "l1": (image - t["rgb"]).abs().mean(),
        "depth": ((out["depth"] - t["depth_raw"]).abs() * t["covered_raw"]).sum() / t["covered_raw"].sum().clamp(min=1),
        "opacity": (out["opacity"] - t["opacity_raw"]).abs().mean(),
    }
    if lpips is not None and cfg.weights.get("lpips", 0) > 0:
        size = (cfg.lpips_size, cfg.lpips_size)
        a = F.interpolate(image, size=size, mode="area")
        b = F.interpolate(t["rgb"], size=size, mode="area")
        terms["lpips"] = lpips(a, b).mean()
    total = sum(cfg.weights[k] * v for k, v in terms.items())
    return total, {k: float(v.detach()) for k, v in terms.items()}


def pose_conditioning(cams: torch.Tensor, rng: np.random.Generator, swap_prob: float) -> torch.Tensor:
    """EG3D's generator pose conditioning: the rendering camera, or a random FFHQ-like pose."""
    swap = rng.random(cams.shape[0]) < swap_prob
    if not swap.any():
        return cams
    others = PoseDistribution().sample(rng, int(swap.sum()))
    cond = cams.clone()
    cond[torch.from_numpy(swap)] = torch.from_numpy(np.stack([c.label() for c in others])).float()
    return cond


def train_base(
    cfg: BaseTrainConfig,
    out_dir: str | os.PathLike,
    data_dir: str | os.PathLike,
    device: str = "cpu",
    max_minutes: float | None = None,
    resume: bool = True,
    log=print,
) -> dict:
    """Train (or resume) stage 1; writes checkpoint.pt, log.jsonl, loss_curve.png and base.safetensors in out_dir."""
    started = time.time()  # a STOP file touched from now on stops the run, during the setup too
    rank, world, dev = init_distributed(device)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    vs = ViewSet(TRAIN_SET.first_seed, cfg.heads, cfg.views, TRAIN_SET.size, TRAIN_SET.yaw_range)
    data = render_view_set(vs, data_dir, log=log if rank == 0 else None)
    torch.manual_seed(cfg.seed)
    G = (
        TriPlaneGenerator(dataclasses.replace(preset(cfg.preset), disentangled=False)).to(dev).train()
    )  # EG3D's structure
    if cfg.init:
        from ..formats.model_file import check_state_dict, load_model

        start, _ = load_model(cfg.init)
        check_state_dict(G, start.state_dict(), cfg.init)
        G.load_state_dict(start.state_dict())
    cfg = dataclasses.replace(cfg, precision=resolve_precision(cfg.precision, dev))  # recorded as it ran
    G.set_precision(cfg.precision)  # with training_step's autocast: bf16 where it is safe
    lpips = LPIPS.pretrained().to(dev) if cfg.weights.get("lpips", 0) > 0 else None
    model, opt, rng, step, progress = start_run(
        out_dir,
        "G",
        G,
        base_losses,
        cfg.lr,
        cfg.betas,
        cfg.seed,
        rank,
        world,
        resume,
        min(cfg.steps, cfg.until or cfg.steps),
        log,
        lr_scale={"backbone.mapping.fc": cfg.mapping_lr_scale},
    )
    ckpt = out_dir / "checkpoint.pt"
    save = lambda n: save_checkpoint(ckpt, n, {"G": G}, {"G": opt}, rng, {"config": asdict(cfg)})
    deadline = Deadline(max_minutes, out_dir, started)
    skipped = 0  # steps with a non-finite loss or gradient
    n_views = cfg.heads * cfg.views
    t0 = time.time()
    raw_size = G.cfg.rendering.neural_rendering_resolution
    while step < min(cfg.steps, cfg.until or cfg.steps) and not stop_together(deadline):
        set_cosine_lr(opt, cfg.lr, step, cfg.steps)
        idx = rng.integers(0, n_views, cfg.batch)
        t = {k: v.to(dev) for k, v in view_targets(data, idx, raw_size, G.cfg.rendering.white_back).items()}
        cond = pose_conditioning(t["camera"].cpu(), rng, cfg.swap_prob).to(dev)
        step, skipped = training_step(model, (t, lpips, cfg, cond), opt, cfg, dev, step, skipped, progress, world, save)
    finish_run(
        out_dir,
        step,
        {"G": G},
        {"G": opt},
        rng,
        asdict(cfg),
        "base.safetensors",
        G,
        f"nfe train base --preset {cfg.preset}",
        "base",
    )
    end_distributed()
    return {"steps": step, "minutes": round((time.time() - t0) / 60, 1), "model": str(out_dir / "base.safetensors")}


@torch.no_grad()
def render_views(G: TriPlaneGenerator, data: dict[str, np.ndarray], idx: np.ndarray) -> dict[str, torch.Tensor]:
    """G's renders of views `idx` (flat head * views + view) of a view set, as the engine makes a head's
    face: its latent mapped with the frontal camera, rendered at the view's camera, jitter off; `image`
    (B, 3, S, S) in [-1, 1] brought to the set's size S."""
    views, size = data["labels"].shape[1], data["labels"].shape[-1]
    z = torch.from_numpy(np.stack([world_latent(int(data["seeds"][i // views])).reshape(-1) for i in idx])).float()
    ws = G.mapping(z, torch.from_numpy(Camera.frontal().label()).float().expand(len(idx), -1))
    out = G(ws, torch.from_numpy(data["cameras"][idx // views, idx % views]).float(), jitter=False)
    if out["image"].shape[-1] != size:
        out["image"] = F.interpolate(out["image"], size=(size, size), mode="area")
    return out
