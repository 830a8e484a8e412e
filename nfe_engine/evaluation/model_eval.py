"""`nfe eval`: the default model (or any NeRFFaceEditing model and its base) against the synthetic oracle.

A fixed held-out set (`view_set`, default `training.base.EVAL_SET`): heads 900000..900049 of the world,
two cameras each (yaw uniform +-35 deg, pitch N(0, 8 deg)), 128^2. Head s is the generator's seed s (same latent,
truncation 1, frontal conditioning). Figures:
- base: PSNR of G's super-resolved image vs the world's render, depth error on covered pixels / depth range;
  the mIoU of Psi_geo's teacher Theta on G's images vs the world's labels (what L_Recon's CE teaches
  Psi_geo: its ceiling);
- reconstruction: PSNR and LPIPS of G~(w, F_app(w)) vs G(w) at the same camera (jitter off);
- masks: per-label IoU and mIoU of G~'s rendered labels vs the world's true labels, and vs Theta's labels
  of G's image (`miou_vs_teacher`: how far Psi_geo has fitted what it is taught). The teacher is the
  shipped Θ whose digest the model's training recorded (`masks.teacher`: teacher.safetensors, adapted
  to the embedded base's images, or parser.safetensors), else the embedded parser. IoUs are over the
  labels the reference shows. `masks.native`: the same against the world with the labels marched at the
  output size (a ray a pixel) instead of at the neural size and resized;
- depth_error: G~'s depth vs the world's on pixels both cover, as a fraction of the depth range;
- parser: the embedded parser Θ on the 200 held-out synthetic views at 256^2 that `nfe train parser` reports on;
- disentanglement: head a rendered with the appearance of head b = a + 1: label agreement with a's own
  labels, depth change on covered pixels / depth range, PSNR vs the oracle's combine(a, b) render; the
  same PSNR for the base generator's style mixing (ws of a for the first `mix_layer` layers, then b);
- per-part histogram distance (L_Sim's weights and Hellinger distance) of the transfer to the donor b
  and to the geometry source a;
- realism (`realism=False` skips it): KID x1000, FID (StyleGAN's Inception) and the sharpness ratio of G~'s
  images against the world's renders of the same heads and cameras, and the world's floor of each: the
  same figures between the world's renders of the next `heads` seeds (same cameras' law, same N) and these
  (`evaluation/realism.py`).
"""

from __future__ import annotations

import dataclasses
import os
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from .. import weights
from ..camera import Camera
from ..engine import EMBEDDED_MODEL, Engine
from ..formats.model_file import load_model, read_metadata
from ..labels import LABEL_NAMES, NUM_LABELS
from ..losses.histogram import part_histogram_loss
from ..losses.lpips import LPIPS
from ..model.generator import TriPlaneGenerator
from ..networks.inception import InceptionV3
from ..synthetic.dataset import HELD_OUT_FIRST_SEED
from ..training.base import EVAL_SET
from ..training.parser import EMBEDDED_PARSER, cached_views, load_parser, teacher_of
from ..training.view_sets import ViewSet, render_view_set
from .base_eval import evaluate_base
from .parser_eval import evaluate_parser
from .realism import KID_SUBSET_SIZE, KID_SUBSETS, realism_figures

EMBEDDED_BASE = weights.DEFAULT_BASE


def image_psnr(a: np.ndarray, b: np.ndarray) -> float:
    """a, b in [0, 1] -> PSNR in dB."""
    return float(-10 * np.log10(max(np.mean((a.astype(np.float64) - b) ** 2), 1e-12)))


def _chw(x: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(x)).permute(2, 0, 1)[None].float()


def _at_size(image: torch.Tensor, size: int) -> torch.Tensor:
    """(N, C, H, W) -> (N, C, size, size) by area averaging (G renders at its own resolution)."""
    return image if image.shape[-1] == size else F.interpolate(image, size=(size, size), mode="area")


def label_confusion(truth: np.ndarray, predicted: np.ndarray) -> np.ndarray:
    """(15, 15) counts of (true label, predicted label) over two label maps of one shape."""
    pairs = truth.reshape(-1).astype(np.int64) * NUM_LABELS + predicted.reshape(-1)
    return np.bincount(pairs, minlength=NUM_LABELS**2).reshape(NUM_LABELS, NUM_LABELS)


def label_ious(confusion: np.ndarray) -> dict[str, float]:
    inter = np.diag(confusion)
    union = confusion.sum(0) + confusion.sum(1) - inter
    return {LABEL_NAMES[i]: float(inter[i] / union[i]) for i in range(NUM_LABELS) if confusion[i].sum() > 0}


def _uint8(rgb: np.ndarray) -> np.ndarray:
    return np.round(np.clip(rgb, 0.0, 1.0) * 255).astype(np.uint8)


def evaluate_realism(
    inception: InceptionV3,
    model_images: np.ndarray,
    world_images: np.ndarray,
    view_set: ViewSet,
    cache: str | os.PathLike,
    log=None,
) -> dict:
    """KID x1000, FID and sharpness of `model_images` (N, H, W, 3) uint8 against `world_images` (the world's
    renders of `view_set`, same order), and the same of the world's renders of the next `view_set.heads`
    seeds (rendered into `cache`) against `world_images`: the floor at this N."""
    start = time.perf_counter()
    floor_set = dataclasses.replace(view_set, first_seed=view_set.first_seed + view_set.heads)
    floor_images = render_view_set(floor_set, cache, log=log)["rgb"]
    floor_images = floor_images.reshape(-1, *floor_images.shape[2:])
    sets = (model_images, world_images, floor_images)
    if log:
        log(f"realism: Inception features of {sum(map(len, sets))} images")
    model_f, world_f, floor_f = (inception.features(torch.from_numpy(x).permute(0, 3, 1, 2)).numpy() for x in sets)
    return {
        "images": len(model_images),
        **realism_figures(model_f, model_images, world_f, world_images),
        "world_floor": {
            "first_seed": floor_set.first_seed,
            "heads": floor_set.heads,
            **realism_figures(floor_f, floor_images, world_f, world_images),
        },
        "kid_subsets": KID_SUBSETS if len(model_images) > KID_SUBSET_SIZE else 1,
        "kid_subset_size": min(len(model_images), KID_SUBSET_SIZE),
        "seconds": time.perf_counter() - start,
    }


def evaluate(
    model: str | os.PathLike = "default",
    base: str | os.PathLike | None = None,
    cache: str | os.PathLike = "out/eval_data",
    mix_layer: int = 6,
    log=None,
    view_set: ViewSet = EVAL_SET,
    parser_cache: str | os.PathLike | None = None,
    parser_views: int = 200,
    realism: bool = True,
) -> dict:
    """`nfe eval`: a NeRFFaceEditing model against the synthetic oracle on `view_set` (rendered once into
    `cache`), and against its base G where one is known. Returns the JSON figures of the model card:
    masks (vs the world; vs Theta on G's images), disentanglement, reconstruction, base, and Theta itself
    on `parser_views` held-out synthetic views at 256² (the views `nfe train parser` reports on), and with
    `realism` KID, FID and sharpness against the world's renders beside the world's own floor.
    `parser_cache`: where Theta's held-out views are rendered (default: `cache`/parser_data, so that nothing
    is written outside the folders the caller names)."""
    inception = InceptionV3.pretrained() if realism else None  # first: a missing file stops it before the work
    engine = Engine.load(model, precision="fp32")
    if not engine.generator.disentangled:
        from ..errors import NFEError

        raise NFEError(
            f"{model} has no geometry decoder; nfe eval measures NeRFFaceEditing models (use --base for its base)"
        )
    base = base or (EMBEDDED_BASE if str(model) == "default" else None)
    G: TriPlaneGenerator | None = load_model(base)[0].eval() if base else None
    # Psi_geo's teacher, for the figures against it: the shipped Θ that taught this model, else the embedded parser
    path = EMBEDDED_MODEL if str(model) == "default" else Path(model)
    teacher = (
        (path.suffix == ".safetensors" and teacher_of(read_metadata(path)) or EMBEDDED_PARSER)
        if G is not None
        else None
    )
    parser = load_parser(teacher) if teacher is not None else None
    data = render_view_set(view_set, cache, log=log)
    heads, views = data["rgb"].shape[:2]
    size = data["rgb"].shape[2]
    lpips = LPIPS.pretrained()
    from ..synthetic.world import SyntheticWorld

    world = SyntheticWorld()
    conf = np.zeros((NUM_LABELS, NUM_LABELS), np.int64)
    conf_parser = np.zeros_like(conf)  # Theta on G's images vs the world's labels
    conf_teacher = np.zeros_like(conf)  # Psi_geo's masks vs Theta on G's images: how well it fits its teacher
    conf_native = np.zeros_like(conf)  # labels marched at the output size, a ray a pixel
    depth_err, depth_px = 0.0, 0
    rec_psnr, rec_lpips, own_psnr, model_images = [], [], [], []
    agree, depth_change, st_psnr, mix_psnr, to_donor, to_source = [], [], [], [], [], []
    depth_range = engine.cfg.rendering.ray_end - engine.cfg.rendering.ray_start
    faces = [engine.generate(int(s), truncation=1.0) for s in data["seeds"]]
    outputs = ("rgb", "labels", "depth", "opacity")
    for h in range(heads):
        for v in range(views):
            cam = Camera.from_label(data["cameras"][h, v])
            out = engine.render(faces[h], cam, size, outputs, jitter=False)
            truth = data["rgb"][h, v] / 255.0
            own_psnr.append(image_psnr(out["rgb"], truth))
            model_images.append(_uint8(out["rgb"]))
            conf += label_confusion(data["labels"][h, v], out["labels"])
            native = engine.render(faces[h], cam, size, ("labels",), jitter=False, neural_resolution=size)
            conf_native += label_confusion(data["labels"][h, v], native["labels"])
            hit = (data["opacity"][h, v] > 250) & (out["opacity"] > 0.5)  # both opaque: the world's depth is exact
            depth_err += float(np.abs(out["depth"] - data["depth"][h, v].astype(np.float32))[hit].sum())
            depth_px += int(hit.sum())
            if G is not None:
                with torch.no_grad():
                    ref = G(faces[h].ws, torch.from_numpy(cam.label())[None].float(), jitter=False)["image"]
                ref = _at_size(ref, size).clamp(-1, 1)[0].permute(1, 2, 0).numpy() * 0.5 + 0.5
                taught = parser.labels(_chw(ref))[0].numpy()
                conf_parser += label_confusion(data["labels"][h, v], taught)
                conf_teacher += label_confusion(taught, out["labels"])
                rec_psnr.append(image_psnr(out["rgb"], ref))
                rec_lpips.append(float(lpips(_chw(out["rgb"]) * 2 - 1, _chw(ref) * 2 - 1)))
            if v:
                continue
            b = (h + 1) % heads
            mixed = engine.render(faces[h], cam, size, outputs, appearance=faces[b], jitter=False)
            donor = engine.render(faces[b], cam, size, outputs, jitter=False)
            covered = out["opacity"] > 0.5
            agree.append(float((mixed["labels"] == out["labels"]).mean()))
            depth_change.append(float(np.abs(mixed["depth"] - out["depth"])[covered].mean() / depth_range))
            oracle = world.render(
                [SyntheticWorld.params(seed=int(data["seeds"][h]), appearance_of=int(data["seeds"][b]))], [cam], size
            )
            st_psnr.append(image_psnr(mixed["rgb"], oracle["rgb"][0]))
            for other, sink in ((donor, to_donor), (out, to_source)):
                images = torch.cat([_chw(other["rgb"]), _chw(mixed["rgb"])])
                labels = torch.from_numpy(np.stack([other["labels"], mixed["labels"]]).astype(np.int64))
                images = F.interpolate(images, size=(64, 64), mode="area")
                labels = F.interpolate(labels[:, None].float(), size=(64, 64), mode="nearest")[:, 0].long()
                sink.append(float(part_histogram_loss(images, labels, reference=0)))
            if G is not None:
                ws = faces[h].ws.clone()
                ws[:, mix_layer:] = faces[b].ws[:, mix_layer:]
                with torch.no_grad():
                    img = G(ws, torch.from_numpy(cam.label())[None].float(), jitter=False)["image"]
                mix_psnr.append(
                    image_psnr(
                        _at_size(img, size).clamp(-1, 1)[0].permute(1, 2, 0).numpy() * 0.5 + 0.5, oracle["rgb"][0]
                    )
                )
    iou, native_iou = label_ious(conf), label_ious(conf_native)
    result = {
        "set": {
            "first_seed": view_set.first_seed,
            "heads": heads,
            "views": heads * views,
            "size": size,
            "yaw_range": view_set.yaw_range,
        },
        "model_psnr_vs_world": float(np.mean(own_psnr)),
        "depth_error": depth_err / max(depth_px, 1) / depth_range,  # on pixels both cover, of the depth range
        "masks": {
            "miou": float(np.mean(list(iou.values()))),
            "iou": iou,
            "native": {"miou": float(np.mean(list(native_iou.values()))), "iou": native_iou},
        },
        "disentanglement": {
            "label_agreement": float(np.mean(agree)),
            "depth_change": float(np.mean(depth_change)),
            "style_transfer_psnr_vs_oracle": float(np.mean(st_psnr)),
            "histogram_distance_to_donor": float(np.mean(to_donor)),
            "histogram_distance_to_source": float(np.mean(to_source)),
        },
    }
    if inception is not None:
        world_images = data["rgb"].reshape(-1, *data["rgb"].shape[2:])
        result["realism"] = evaluate_realism(inception, np.stack(model_images), world_images, view_set, cache, log)
    theta = (
        parser if teacher == EMBEDDED_PARSER else load_parser()
    )  # the embedded parser on the world's renders (docs/parsing.md)
    parser_cache = Path(cache) / "parser_data" if parser_cache is None else parser_cache
    rgb, labels = cached_views(HELD_OUT_FIRST_SEED, parser_views, 256, parser_cache, "heldout", log)
    result["parser"] = {"views": parser_views, "size": 256, **evaluate_parser(theta, rgb, labels)}
    if G is not None:
        result["reconstruction"] = {"psnr": float(np.mean(rec_psnr)), "lpips": float(np.mean(rec_lpips))}
        result["base"] = evaluate_base(G, data)
        parser_iou = label_ious(conf_parser)
        result["base"]["parser_miou"] = float(np.mean(list(parser_iou.values())))
        result["base"]["parser_iou"] = parser_iou
        teacher_iou = label_ious(conf_teacher)
        result["masks"]["teacher"] = teacher.name
        result["masks"]["miou_vs_teacher"] = float(np.mean(list(teacher_iou.values())))
        result["masks"]["iou_vs_teacher"] = teacher_iou
        result["disentanglement"]["style_mixing_psnr_vs_oracle"] = float(np.mean(mix_psnr))
        result["disentanglement"]["style_mixing_layer"] = mix_layer
    return result
