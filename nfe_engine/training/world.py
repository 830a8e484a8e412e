"""The world stage: the disentangled generator learns the synthetic world directly, in 3-D and in images.

The paper learns from photos, which have no 3-D truth, so it needs a pretrained base and a face
parser (stage 2, `finetune.py`). The world has that truth at every point, so here one stage trains
NeRFFaceEditing's generator on it: head s of the world is the generator's seed s, and each step
  - teaches the field at points of `point_heads` heads (`field_losses.py`): occupancy near and away
    from the surface, colour (Ψapp, de-normalised planes) and labels (Ψgeo, normalised planes) on it;
  - renders the first `batch` of them from one of their cached views and compares with the world's
    render: L1 on the neural image (premultiplied, as stage 1) and on the super-resolved image,
    LPIPS-VGG on the super-resolved image at its full size, depth, opacity, the world's labels on
    the rendered logits (cross-entropy), and the paper's L_Sim (B = 3, Ψgeo's masks);
  - renders a patch of each of those views (EpiGRAF-style: a random place, a quarter or half of the
    image's side, at the neural size) and compares its colour, opacity, labels and depth with the world's
    at that scale: the field itself is taught at up to the image's full resolution.
Every term has a weight (`WorldTrainConfig.weights`) and can be turned off (`--without NAME`).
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

from ..errors import NFEError
from ..losses.lpips import LPIPS
from ..model.config import preset
from ..model.disentangle import AppearanceStats
from ..model.generator import TriPlaneGenerator
from ..model.precision import resolve_precision
from ..synthetic.point_truth import PointSet, build_point_set
from ..synthetic.world import world_latent
from .base import TRAIN_SET, mode_pool, pooled_depth, pose_conditioning, view_targets
from .configs import IMAGE_TERMS, WorldTrainConfig
from .field_losses import field_losses, point_batch
from .finetune import render_batch, sim_loss
from .grow import grow_planes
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
from .view_sets import LiveViews, ViewSet

POINT_DATA = "out/point_data"  # where the stage caches the 3-D truth by default
PATCH_SHARES = (0.25, 0.5)  # a patch spans this share of the image's side (0.25: at the world's full 128²)


def sample_delta(G: TriPlaneGenerator) -> float:
    """The length of one ray sample of G's renderer (coarse and importance samples together): the
    occupancy term asks for the opacity a ray would see over it."""
    r = G.cfg.rendering
    return (r.ray_end - r.ray_start) / (r.depth_resolution + r.depth_resolution_importance)


def ray_length(G: TriPlaneGenerator) -> float:
    """The length of G's rays: the occupancy term asks free space for the opacity a whole ray would see."""
    return G.cfg.rendering.ray_end - G.cfg.rendering.ray_start


def patch_targets(
    t: dict[str, torch.Tensor], count: int, raw_size: int, white_back: bool, rng: np.random.Generator
) -> dict[str, torch.Tensor]:
    """EpiGRAF-style patches of the first `count` views: a square of the image at a random place and
    scale, rendered at the neural size, so that the field itself is taught at up to the image's full
    resolution. -> patch_intrinsics (P, 3, 3), the patch's camera; patch_raw (P, 3, r, r) premultiplied
    colour in [-1, 1], patch_opacity (P, 1, r, r), patch_depth (P, 1, r, r) where patch_covered (P, 1, r, r)
    is 1 (every pixel of the world's opaque), patch_labels (P, r, r): the world's, pooled to r."""
    size = t["rgb"].shape[-1]
    K = t["camera"][:count, 16:].reshape(-1, 3, 3).clone()
    raw, opacity, labels, depth, covered = [], [], [], [], []
    for i in range(count):
        side = max(raw_size, int(round(size * PATCH_SHARES[rng.integers(len(PATCH_SHARES))])))
        u0, v0 = (int(x) for x in rng.integers(0, size - side + 1, 2))
        share = side / size
        K[i, 0, 0] /= share
        K[i, 1, 1] /= share
        K[i, 0, 2] = (K[i, 0, 2] - u0 / size) / share
        K[i, 1, 2] = (K[i, 1, 2] - v0 / size) / share
        crop = (slice(v0, v0 + side), slice(u0, u0 + side))
        rgb = t["rgb"][i, :, crop[0], crop[1]] * 0.5 + 0.5
        alpha = t["opacity"][i, :, crop[0], crop[1]]
        factor = side // raw_size
        raw.append(F.avg_pool2d(rgb * alpha + (1 - alpha if white_back else 0), factor) * 2 - 1)
        opacity.append(F.avg_pool2d(alpha, factor))
        d, c = pooled_depth(t["depth"][i, :, crop[0], crop[1]], alpha, factor)
        depth.append(d)
        covered.append(c)
        labels.append(mode_pool(t["labels"][i : i + 1, crop[0], crop[1]], factor)[0])
    return {
        "patch_intrinsics": K,
        "patch_raw": torch.stack(raw),
        "patch_opacity": torch.stack(opacity),
        "patch_depth": torch.stack(depth),
        "patch_covered": torch.stack(covered),
        "patch_labels": torch.stack(labels),
    }


def active_weights(cfg: WorldTrainConfig) -> dict[str, float]:
    """The weights of the terms a run trains: those over 0 and not turned off with --without."""
    return {k: v for k, v in cfg.weights.items() if v > 0 and k not in cfg.without}


def world_losses(
    G: TriPlaneGenerator,
    t: dict[str, torch.Tensor],
    points: dict[str, torch.Tensor],
    lpips: LPIPS | None,
    cfg: WorldTrainConfig,
    cond: torch.Tensor,
) -> tuple[torch.Tensor, dict[str, float]]:
    """Weighted sum of the terms for one step and each term. t: view targets of the point heads
    (`view_targets`, the first cfg.batch rendered); points: their `point_batch`; cond (P, 25)."""
    weights = active_weights(cfg)
    ws = G.backbone.mapping(t["z"], cond)
    normalised, stats = G.normalised_planes(ws)
    terms = field_losses(G.field(normalised, stats), points, sample_delta(G), ray_length(G))
    b = cfg.batch
    if any(k in weights for k in IMAGE_TERMS) and "rgb" in t:  # a step with renders (see --image-every)
        own = AppearanceStats(stats.mean[:b], stats.std[:b])
        cams = t["camera"][:b]
        out = render_batch(G, normalised[:b], own, ws[:b], cams)
        covered = t["covered_raw"][:b]
        terms.update(
            l1_raw=(out["rgb_raw"] - t["raw"][:b]).abs().mean(),
            l1=(out["image"] - t["rgb"][:b]).abs().mean(),
            depth=((out["depth"] - t["depth_raw"][:b]).abs() * covered).sum() / covered.sum().clamp(min=1),
            opacity=(out["opacity"] - t["opacity_raw"][:b]).abs().mean(),
            ce=F.cross_entropy(out["logits"], t["labels_raw"][:b]),
        )
        if "patch" in weights or "patch_depth" in weights:
            patch = G.render_field(G.field(normalised[:b], own), cams[:, :16].reshape(-1, 4, 4), t["patch_intrinsics"])
            terms["patch"] = (
                (patch["rgb_raw"] - t["patch_raw"]).abs().mean()
                + (patch["opacity"] - t["patch_opacity"]).abs().mean()
                + F.cross_entropy(patch["logits"], t["patch_labels"])
            )
            covered = t["patch_covered"]
            error = (patch["depth"] - t["patch_depth"]).abs() * covered
            terms["patch_depth"] = error.sum() / covered.sum().clamp(min=1)
        if "lpips" in weights and lpips is not None:
            terms["lpips"] = lpips(out["image"], t["rgb"][:b]).mean()  # at the output's full size
        if "sim" in weights and b > 1:
            terms["sim"] = sim_loss(G, normalised[:b], own, ws[:b], cams, out, 0, cfg.histogram_size)
    total = sum(weights[k] * v for k, v in terms.items() if k in weights)
    return total, {k: float(v.detach()) for k, v in terms.items()}


def world_targets(
    live: LiveViews, heads: np.ndarray, views: np.ndarray, rendered: int, raw_size: int, white_back: bool, rng
) -> dict[str, torch.Tensor]:
    """A step's targets: view `views[i]` of head `heads[i]` (P,), the first `rendered` of them rendered by
    the world now (`view_targets` and `patch_targets`), every head's latent z (P, 512) and camera (P, 25)."""
    t: dict[str, torch.Tensor] = {}
    if rendered:
        t = view_targets(live.views(heads[:rendered], views[:rendered]), np.arange(rendered), raw_size, white_back)
        t.update(patch_targets(t, rendered, raw_size, white_back, rng))
    seeds = live.vs.first_seed + heads
    t["z"] = torch.from_numpy(np.stack([world_latent(int(s)).reshape(-1) for s in seeds])).float()
    t["camera"] = torch.from_numpy(live.cameras(heads, views)).float()
    return t


def world_generator(cfg: WorldTrainConfig) -> TriPlaneGenerator:
    """The generator a run starts from: `--init`'s NeRFFaceEditing model, or the preset's random weights,
    its planes grown to `--plane-resolution`."""
    if not cfg.init:
        G = TriPlaneGenerator(dataclasses.replace(preset(cfg.preset), disentangled=True))
    else:
        from ..formats.model_file import load_model

        G, _ = load_model(cfg.init)
        if not G.disentangled:
            raise NFEError(f"--init {cfg.init} is not a NeRFFaceEditing model (it has no geometry decoder)")
    if cfg.plane_resolution and cfg.plane_resolution != G.cfg.synthesis.resolution:
        G = grow_planes(G, cfg.plane_resolution)
    return G


def train_world(
    cfg: WorldTrainConfig,
    out_dir: str | os.PathLike,
    point_cache: str | os.PathLike = POINT_DATA,
    device: str = "cpu",
    max_minutes: float | None = None,
    resume: bool = True,
    log=print,
) -> dict:
    """Train (or resume) the world stage; writes checkpoint.pt, log.jsonl, loss_curve.png and
    world.safetensors in out_dir. The 3-D truth is cached in `point_cache`; the views are rendered as drawn."""
    started = time.time()  # a STOP file touched from now on stops the run, during the setup too
    if cfg.image_every < 1:
        raise NFEError(f"--image-every must be 1 or more (steps between renders), got {cfg.image_every}")
    if cfg.batch > cfg.point_heads:
        raise NFEError(
            f"--batch {cfg.batch} is over --point-heads {cfg.point_heads}: the rendered heads are point heads"
        )
    rank, world, dev = init_distributed(device)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    quiet = log if rank == 0 else None
    truth = build_point_set(PointSet(TRAIN_SET.first_seed, cfg.heads), point_cache, cfg.point_cache_gb, log=quiet)
    live = LiveViews(ViewSet(TRAIN_SET.first_seed, cfg.heads, cfg.views, TRAIN_SET.size, TRAIN_SET.yaw_range))
    torch.manual_seed(cfg.seed)
    G = world_generator(cfg).to(dev).train().requires_grad_(True)
    cfg = dataclasses.replace(cfg, precision=resolve_precision(cfg.precision, dev))  # recorded as it ran
    G.set_precision(cfg.precision)
    lpips = LPIPS.pretrained().to(dev) if cfg.weights.get("lpips", 0) > 0 and "lpips" not in cfg.without else None
    model, opt, rng, step, progress = start_run(
        out_dir,
        "G",
        G,
        world_losses,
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
    skipped = 0
    t0 = time.time()
    raw_size = G.cfg.rendering.neural_rendering_resolution
    counts = (cfg.surface_points, cfg.near_points, cfg.free_points)
    images = cfg.batch if any(k in active_weights(cfg) for k in IMAGE_TERMS) else 0
    while step < min(cfg.steps, cfg.until or cfg.steps) and not stop_together(deadline):
        set_cosine_lr(opt, cfg.lr, step, cfg.steps)
        heads = rng.choice(cfg.heads, size=cfg.point_heads, replace=False)
        views = rng.integers(0, cfg.views, cfg.point_heads)
        rendered = images if step % cfg.image_every == 0 else 0
        t = world_targets(live, heads, views, rendered, raw_size, G.cfg.rendering.white_back, rng)
        t = {k: v.to(dev) for k, v in t.items()}
        points = {k: v.to(dev) for k, v in point_batch(truth, heads, counts, rng).items()}
        cond = pose_conditioning(t["camera"].cpu(), rng, cfg.swap_prob).to(dev)
        args = (t, points, lpips, cfg, cond)
        step, skipped = training_step(model, args, opt, cfg, dev, step, skipped, progress, world, save)
    finish_run(
        out_dir,
        step,
        {"G": G},
        {"G": opt},
        rng,
        asdict(cfg),
        "world.safetensors",
        G,
        f"nfe train world --preset {G.cfg.name}",
        "world",
    )
    end_distributed()
    return {"steps": step, "minutes": round((time.time() - t0) / 60, 1), "model": str(out_dir / "world.safetensors")}
