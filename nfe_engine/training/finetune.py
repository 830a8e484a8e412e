"""Stage 2: NeRFFaceEditing fine-tuning (paper Sec. 3.3) of a frozen base generator G.

G~ starts as a copy of G (synthesis f~ and super-resolution copied, Psi_geo / Psi_app initialised from
G's decoder as the authors' code does) and trains against G on random latents and FFHQ-like cameras:

  L_Recon = 15 L1(I, I') + 15 LPIPS(I, I') + 1 CE(Theta(I), S') + 5 L1(d, d')
  L_Sim   = 15 sum_i w_i sum_j L_h(H(I^_j * M_ij), H(I^_k * M_ik))

I, d: G's image and depth; I', S', d': G~'s image, rendered semantic logits and depth with its own
F_app; I^_j: G~'s render of sample j with the appearance of sample k (k = the first of each batch of
B = 3), M_ij: the masks of label i that Psi_geo renders for I^_j; w_i the official part weights.
L1 and LPIPS apply to the neural render and, as the supplement's high-resolution term, to the
super-resolved image. Adam, beta = (0, 0.99), lr 0.002. The mapping network stays G's.

Ablations (`--ablation`, the paper's baselines). Style transfer:
  no-sim           L_Sim off;
  whole-image-hist one histogram of the whole image instead of part-based ones;
  parser-masks     L_Sim masks from Theta on the rendered images instead of Psi_geo's masks
(style mixing needs no training: `nfe eval` measures it on the base generator). Editing:
  shared-decoder   Psi_geo on the de-normalised planes too: no disentanglement (decoder_variant "shared");
  label-branch     EG3D's decoder for density and colour plus a separate label MLP ("label-branch").
"""

from __future__ import annotations

import copy
import dataclasses
import os
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from ..camera import PoseDistribution
from ..errors import NFEError
from ..formats.model_file import file_digest, load_model
from ..losses.histogram import part_histogram_loss
from ..losses.lpips import LPIPS
from ..model.disentangle import AppearanceStats
from ..model.generator import TriPlaneGenerator
from ..model.precision import full_precision, resolve_precision
from ..networks.face_parser import FaceParser
from .configs import ABLATIONS, DECODER_ABLATIONS, FinetuneConfig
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
from .parser import EMBEDDED_PARSER, load_parser


def disentangled_copy(G: TriPlaneGenerator, variant: str = "disentangled") -> TriPlaneGenerator:
    """G~: G's structure with NeRFFaceEditing's decoders (or an ablation's, `variant` as
    GeneratorConfig.decoder_variant); synthesis, SR and mapping copied from G."""
    if G.disentangled:
        return copy.deepcopy(G)
    cfg = dataclasses.replace(G.cfg, disentangled=True, decoder_variant=variant, name=f"{G.cfg.name}_nfe")
    G_tuned = TriPlaneGenerator(cfg)
    G_tuned.backbone.load_state_dict(G.backbone.state_dict())
    G_tuned.superresolution.load_state_dict(G.superresolution.state_dict())
    G_tuned.dataset_label_std.copy_(G.dataset_label_std)
    G_tuned.decoder.init_from(G.decoder)
    return G_tuned


def render_batch(
    G: TriPlaneGenerator, normalised, stats: AppearanceStats, ws, cams, generator=None
) -> dict[str, torch.Tensor]:
    out = G.render_field(
        G.field(normalised, stats),
        cams[:, :16].reshape(-1, 4, 4),
        cams[:, 16:].reshape(-1, 3, 3),
        jitter=True,
        generator=generator,
    )
    out["image"] = G.superresolve(out["feature_image"], ws)
    return out


def _photo_terms(a: dict, b: dict, lpips: LPIPS, size: int) -> tuple[torch.Tensor, torch.Tensor]:
    """L1 and LPIPS between two renders, on the neural image and on the super-resolved image."""
    l1 = (a["rgb_raw"] - b["rgb_raw"]).abs().mean() + (a["image"] - b["image"]).abs().mean()
    down = lambda x: F.interpolate(x, size=(size, size), mode="area") if x.shape[-1] > size else x  # noqa: E731
    lp = lpips(a["rgb_raw"], b["rgb_raw"]).mean() + lpips(down(a["image"]), down(b["image"])).mean()
    return l1, lp


def sim_loss(
    G_tuned: TriPlaneGenerator,
    normalised: torch.Tensor,
    stats: AppearanceStats,
    ws: torch.Tensor,
    cams: torch.Tensor,
    recon: dict[str, torch.Tensor],
    k: int,
    histogram_size: int,
    masks: str = "geometry",
    parser: FaceParser | None = None,
) -> torch.Tensor:
    """L_Sim for a batch of B faces: each other face rendered with face k's appearance, part histograms
    compared with face k's (`recon`: the batch's own renders). masks: "geometry" (Psi_geo's labels, the
    paper), "parser" (Theta on the renders) or "whole" (one histogram of the whole image)."""
    others = [j for j in range(ws.shape[0]) if j != k]
    swapped = AppearanceStats(
        stats.mean[k : k + 1].expand(len(others), -1, -1), stats.std[k : k + 1].expand(len(others), -1, -1)
    )
    sim = render_batch(G_tuned, normalised[others], swapped, ws[others], cams[others])
    order = torch.argsort(torch.tensor([k, *others]))
    images = torch.cat([recon["image"][k : k + 1], sim["image"]])[order] * 0.5 + 0.5
    size = min(histogram_size, images.shape[-1])
    images = F.interpolate(images, size=(size, size), mode="area")  # as HistoGAN, histograms of 64^2 images
    if masks == "parser":
        with torch.no_grad():
            labels = parser.labels(images.clamp(0, 1))
    else:
        logits = torch.cat([recon["logits"][k : k + 1], sim["logits"]])[order]
        labels = F.interpolate(logits.detach(), size=(size, size), mode="bilinear", align_corners=False).argmax(1)
    with full_precision(images.device):  # the histograms' kernels are sharp: bf16 products skew their gradient
        images = images.float()
        if masks == "whole":
            return part_histogram_loss(images, torch.zeros_like(labels), k, {"background": 1.0})
        return part_histogram_loss(images, labels, k)


def finetune_losses(
    G: TriPlaneGenerator,
    G_tuned: TriPlaneGenerator,
    parser: FaceParser,
    lpips: LPIPS,
    cfg: FinetuneConfig,
    z: torch.Tensor,
    cond: torch.Tensor,
    cams: torch.Tensor,
) -> tuple[torch.Tensor, dict[str, float]]:
    """L_Recon + L_Sim for one batch (B samples). z (B, z_dim), cond/cams (B, 25)."""
    lam = cfg.lambdas
    with torch.no_grad():
        ws = G.mapping(z, cond, cfg.truncation)
        target = G(ws, cams)
        with full_precision(z.device):  # Theta's labels are the cross-entropy's target: not rounded
            target_labels = parser.logits(target["image"].clamp(-1, 1) * 0.5 + 0.5)
        r = target["rgb_raw"].shape[-1]
        target_labels = F.adaptive_avg_pool2d(target_labels, r).argmax(1)  # Theta(I) at the neural resolution
    normalised, stats = G_tuned.normalised_planes(ws)
    recon = render_batch(G_tuned, normalised, stats, ws, cams)
    l1, lp = _photo_terms(recon, target, lpips, cfg.lpips_size)
    terms = {
        "l1": l1,
        "lpips": lp,
        "ce": F.cross_entropy(recon["logits"], target_labels),
        "depth": (recon["depth"] - target["depth"]).abs().mean(),
    }
    if "no-sim" not in cfg.ablations and lam["sim"] > 0:
        masks = "parser" if "parser-masks" in cfg.ablations else "geometry"
        if "whole-image-hist" in cfg.ablations:
            masks = "whole"
        terms["sim"] = sim_loss(
            G_tuned, normalised, stats, ws, cams, recon, cfg.reference, cfg.histogram_size, masks, parser
        )
    total = sum(lam[name] * value for name, value in terms.items())
    return total, {name: float(value.detach()) for name, value in terms.items()}


def load_base(path: str | os.PathLike) -> TriPlaneGenerator:
    path = Path(path)
    if path.suffix == ".pkl":
        from ..formats.eg3d_pickle import import_generator

        G, _ = import_generator(path)
    else:
        G, _ = load_model(path)
    if G.disentangled:
        raise NFEError(f"{path} is already a NeRFFaceEditing model; --base takes the plain EG3D-style generator")
    return G


def train_finetune(
    cfg: FinetuneConfig,
    base: str | os.PathLike,
    out_dir: str | os.PathLike,
    device: str = "cpu",
    max_minutes: float | None = None,
    resume: bool = True,
    log=print,
) -> dict:
    """Train (or resume) stage 2; writes checkpoint.pt, log.jsonl, loss_curve.png and nfe.safetensors in out_dir."""
    started = time.time()  # a STOP file touched from now on stops the run, during the setup too
    unknown = [a for a in cfg.ablations if a not in ABLATIONS]
    if unknown:
        raise NFEError(f"unknown ablation {', '.join(unknown)}; accepted: {', '.join(ABLATIONS)}")
    rank, world, dev = init_distributed(device)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(cfg.seed)
    variants = [DECODER_ABLATIONS[a] for a in cfg.ablations if a in DECODER_ABLATIONS]
    if len(variants) > 1:
        raise NFEError(
            f"--ablation {' and '.join(a for a in cfg.ablations if a in DECODER_ABLATIONS)}: pick one decoder ablation"
        )
    G = load_base(base).to(dev).eval().requires_grad_(False)
    G_tuned = disentangled_copy(G, variants[0] if variants else "disentangled")
    if cfg.init:
        start, _ = load_model(cfg.init)
        if not start.disentangled:
            raise NFEError(f"--init {cfg.init} is not a NeRFFaceEditing model (it has no geometry decoder)")
        if start.cfg.decoder_variant != G_tuned.cfg.decoder_variant:
            raise NFEError(
                f"--init {cfg.init} has the {start.cfg.decoder_variant!r} decoder; "
                f"this run trains {G_tuned.cfg.decoder_variant!r}"
            )
        G_tuned.load_state_dict(start.state_dict())
    G_tuned = G_tuned.to(dev).train()
    cfg = dataclasses.replace(cfg, precision=resolve_precision(cfg.precision, dev))  # recorded as it ran
    for net in (G, G_tuned):  # with training_step's autocast: bf16 where it is safe
        net.set_precision(cfg.precision)
    G_tuned.backbone.mapping.requires_grad_(False)
    lpips = LPIPS.pretrained().to(dev)
    teacher = Path(cfg.parser) if cfg.parser else EMBEDDED_PARSER
    parser = load_parser(teacher)
    parser.net.to(dev).requires_grad_(False)
    config = {**asdict(cfg), "parser_digest": file_digest(teacher)}  # which Theta taught it, recorded in the model file
    model, opt, rng, step, progress = start_run(
        out_dir,
        "G~",
        G_tuned,
        lambda net, *a: finetune_losses(G, net, *a),
        cfg.lr,
        cfg.betas,
        cfg.seed,
        rank,
        world,
        resume,
        cfg.steps,
        log,
    )
    ckpt = out_dir / "checkpoint.pt"
    save = lambda n: save_checkpoint(ckpt, n, {"G~": G_tuned}, {"G~": opt}, rng, {"config": config})
    deadline = Deadline(max_minutes, out_dir, started)
    skipped = 0  # steps with a non-finite loss or gradient
    poses = PoseDistribution()
    t0 = time.time()
    z_dim = G.cfg.mapping.z_dim
    while step < cfg.steps and not stop_together(deadline):
        set_cosine_lr(opt, cfg.lr, step, cfg.steps)
        z = torch.from_numpy(rng.standard_normal((cfg.batch, z_dim))).float().to(dev)
        cams = torch.from_numpy(np.stack([c.label() for c in poses.sample(rng, cfg.batch)])).float().to(dev)
        cond = torch.from_numpy(np.stack([c.label() for c in poses.sample(rng, cfg.batch)])).float().to(dev)
        args = (parser, lpips, cfg, z, cond, cams)
        step, skipped = training_step(model, args, opt, cfg, dev, step, skipped, progress, world, save)
    finish_run(
        out_dir,
        step,
        {"G~": G_tuned},
        {"G~": opt},
        rng,
        config,
        "nfe.safetensors",
        G_tuned,
        f"nfe train nfe --base {Path(base).name}",
        "nfe",
    )
    end_distributed()
    return {"steps": step, "minutes": round((time.time() - t0) / 60, 1), "model": str(out_dir / "nfe.safetensors")}
