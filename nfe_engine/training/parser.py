"""Training Theta (the small BiSeNet) on the synthetic world, and measuring it.

Data: `synthetic.dataset` views (rendered once and cached as .npz). The net: BiSeNet at a quarter
width with the detail decoder (`parsing.DetailDecoder`). Loss: cross-entropy on the main
head plus 0.4 x each auxiliary head (BiSeNet's deep supervision), classes weighted by
sqrt(median frequency / frequency) clipped to [1, 10] so thin parts (earrings, necklaces) count.
Augmentation: horizontal flips (the labels have no left/right) and small scale/shift jitter.
Adam, lr 2e-3 with cosine decay. The result is a safetensors file with its config in the metadata.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from safetensors import safe_open
from safetensors.torch import load_file, save

from .. import weights
from ..errors import CheckpointError, NFEError
from ..evaluation.parser_eval import evaluate_parser
from ..formats.atomic import write_file
from ..formats.image_io import atomic_path
from ..labels import NUM_LABELS
from ..networks.face_parser import DETAIL_LEVELS, IMAGENET_MEAN, IMAGENET_STD, BiSeNet, FaceParser
from .configs import ParserTrainConfig
from .loop import set_cosine_lr

PARSER_FORMAT = "nfe-parser"
EMBEDDED_PARSER = weights.PARSER
# Θ adapted to the embedded base's images (`nfe train parser --base`): the default model's stage-2 teacher
EMBEDDED_TEACHER = weights.TEACHER


def save_parser(path: str | os.PathLike, net: BiSeNet, input_size: int, extra: dict | None = None) -> None:
    meta = {
        "format": PARSER_FORMAT,
        "n_classes": str(net.n_classes),
        "width": str(net.width),
        "input_size": str(input_size),
        "detail": str(net.detail_level),
        "extra": json.dumps(extra or {}),
    }
    tensors = {k: v.detach().cpu().contiguous() for k, v in net.state_dict().items()}
    write_file(path, save(tensors, metadata=meta))  # in memory: safetensors would hide ENOSPC in its own error


def load_parser(path: str | os.PathLike = EMBEDDED_PARSER) -> FaceParser:
    """Our parser file, or the public BiSeNet `.pth` (19 classes) when the path ends in .pth."""
    path = Path(path)
    if path.suffix == ".pth":
        from ..networks.face_parser import load_bisenet_pth

        return load_bisenet_pth(path)
    if not path.is_file():
        raise CheckpointError(
            f"face parser {path} does not exist"
            + (" (train it with `nfe train parser`)" if path == EMBEDDED_PARSER else "")
        )
    from safetensors import SafetensorError

    from ..formats.state_check import check_tensors
    from ..networks.face_parser import bisenet_from_metadata

    try:
        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
        if meta.get("format") != PARSER_FORMAT:
            raise CheckpointError(f"{path} is not a face-parser file (format {str(meta.get('format'))[:40]!r})")
        net, input_size = bisenet_from_metadata(path, meta, DETAIL_LEVELS)  # bounded before anything is built
        state = load_file(str(path))
    except (SafetensorError, OSError, ValueError) as exc:
        raise CheckpointError(f"{path} is not a face-parser file (safetensors): {exc}") from exc
    check_tensors(net.state_dict(), state, str(path), f"a face parser of width {net.width}")
    net.load_state_dict(state, strict=True)
    return FaceParser(net, input_size=input_size)


def teacher_of(model_meta: dict[str, str]) -> Path | None:
    """Which shipped Θ taught a stage-2 model (the `parser_digest` its training recorded): the embedded
    teacher or parser file, or None when neither did (or the file does not say)."""
    from ..formats.model_file import file_digest, training_config

    digest = training_config(model_meta).get("parser_digest")
    return next(
        (p for p in (EMBEDDED_TEACHER, EMBEDDED_PARSER) if digest and p.is_file() and file_digest(p) == digest), None
    )


def _init_from(net: BiSeNet, path: str | os.PathLike) -> None:
    """Copy a parser file's weights into `net`; only the detail decoder may be missing from it."""
    start = load_parser(path).net
    if start.n_classes != net.n_classes or start.width != net.width:
        raise NFEError(
            f"{path} is a parser of width {start.width} with {start.n_classes} classes; "
            f"this run trains width {net.width}, {net.n_classes} classes"
        )
    missing, unexpected = net.load_state_dict(start.state_dict(), strict=False)
    if unexpected or any(not k.startswith("detail.") for k in missing):
        raise NFEError(f"{path} does not fit this parser: missing {missing[:3]}, unexpected {unexpected[:3]}")


def _resize(x: torch.Tensor, y: torch.Tensor, size: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Images x (N, 3, H, W) float bilinearly with antialiasing, labels y (N, H, W) nearest, to size²."""
    x = F.interpolate(x, size=(size, size), mode="bilinear", align_corners=False, antialias=True)
    y = F.interpolate(y[:, None].float(), size=(size, size), mode="nearest")[:, 0].to(y.dtype)
    return x, y


def _batch(rgb: np.ndarray, labels: np.ndarray, idx: np.ndarray, rng: np.random.Generator, size: int):
    x = torch.from_numpy(rgb[idx]).permute(0, 3, 1, 2).float() / 255.0
    y = torch.from_numpy(labels[idx]).long()
    if x.shape[-1] != size:
        x, y = _resize(x, y, size)
    flip = torch.from_numpy(rng.random(len(idx)) < 0.5)
    x[flip], y[flip] = x[flip].flip(-1), y[flip].flip(-1)
    # scale / shift jitter by an affine grid (labels nearest)
    n = len(idx)
    scale = torch.from_numpy(rng.uniform(0.9, 1.1, n)).float()
    shift = torch.from_numpy(rng.uniform(-0.06, 0.06, (n, 2))).float()
    theta = torch.zeros(n, 2, 3)
    theta[:, 0, 0] = theta[:, 1, 1] = scale
    theta[:, :, 2] = shift
    grid = F.affine_grid(theta, (n, 3, size, size), align_corners=False)
    x = F.grid_sample(x, grid, mode="bilinear", padding_mode="border", align_corners=False)
    y = F.grid_sample(y[:, None].float(), grid, mode="nearest", padding_mode="border", align_corners=False)[:, 0].long()
    x = (x - torch.tensor(IMAGENET_MEAN).reshape(1, 3, 1, 1)) / torch.tensor(IMAGENET_STD).reshape(1, 3, 1, 1)
    return x, y


def class_weights(labels: np.ndarray) -> torch.Tensor:
    freq = np.bincount(labels.reshape(-1), minlength=NUM_LABELS).astype(np.float64)
    freq = freq / freq.sum()
    present = freq > 0
    median = np.median(freq[present])
    w = np.ones(NUM_LABELS)
    w[present] = np.clip(np.sqrt(median / freq[present]), 1.0, 10.0)
    return torch.tensor(w, dtype=torch.float32)


def train_parser(
    rgb: np.ndarray,
    labels: np.ndarray,
    cfg: ParserTrainConfig,
    out: str | os.PathLike,
    max_minutes: float | None = None,
    log=print,
    eval_data: tuple[np.ndarray, np.ndarray] | None = None,
    eval_generator: tuple[np.ndarray, np.ndarray] | None = None,
) -> dict:
    """rgb (N, H, W, 3) uint8, labels (N, H, W) -> trains, writes `out`, returns the training record
    (`eval`: on `eval_data`, the world's held-out renders; `eval_generator`: on a base's images of held-out heads)."""
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    net = BiSeNet(NUM_LABELS, cfg.width, detail=cfg.detail)
    if cfg.init:
        _init_from(net, cfg.init)
    net.train()
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    weights = class_weights(labels)
    t0 = time.time()
    record = {"config": asdict(cfg), "images": int(len(rgb)), "log": []}
    step = 0
    for step in range(1, cfg.steps + 1):
        lr = set_cosine_lr(opt, cfg.lr, step, cfg.steps)
        x, y = _batch(rgb, labels, rng.integers(0, len(rgb), cfg.batch), rng, cfg.size)
        main, aux = net(x, aux=True)
        loss = F.cross_entropy(main, y, weight=weights) + cfg.aux_weight * sum(
            F.cross_entropy(a, y, weight=weights) for a in aux
        )
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        elapsed = time.time() - t0
        if step % 50 == 0 or step == 1:
            eta = elapsed / step * (cfg.steps - step)
            value = float(loss.detach())
            record["log"].append({"step": step, "loss": round(value, 4), "lr": lr, "elapsed_s": round(elapsed, 1)})
            log(
                f"parser step {step}/{cfg.steps} loss {value:.4f} lr {lr:.2e} "
                f"elapsed {elapsed / 60:.1f} min eta {eta / 60:.1f} min"
            )
        if max_minutes is not None and elapsed > max_minutes * 60:
            log(f"parser: stopping at step {step} after {max_minutes} minutes")
            break
    record["steps_done"] = step
    record["minutes"] = (time.time() - t0) / 60
    net.eval()
    if eval_data is not None:
        record["eval"] = evaluate_parser(FaceParser(net, input_size=cfg.size), *eval_data)
    if eval_generator is not None:
        record["eval_generator"] = evaluate_parser(FaceParser(net, input_size=cfg.size), *eval_generator)
    save_parser(out, net, cfg.size, {k: v for k, v in record.items() if k != "log"})
    return record


def load_views_npz(paths) -> tuple[np.ndarray, np.ndarray]:
    parts = [np.load(p) for p in paths]
    if not parts:
        raise NFEError("no training data files given")
    return np.concatenate([p["rgb"] for p in parts]), np.concatenate([p["labels"] for p in parts])


def cached_views(
    first_seed: int, count: int, size: int, cache: str | os.PathLike, name: str, log=None
) -> tuple[np.ndarray, np.ndarray]:
    """`count` synthetic views from `first_seed` at size² (rgb (N, S, S, 3) uint8, labels (N, S, S)),
    rendered once into `cache` in files of 500 views (`name`_first_count_size.npz) and read from there after."""
    from ..synthetic.dataset import render_views, sample_views
    from ..synthetic.world import SyntheticWorld

    cache = Path(cache)
    cache.mkdir(parents=True, exist_ok=True)
    world, files = None, []
    for start in range(0, count, 500):
        n = min(500, count - start)
        path = cache / f"{name}_{first_seed + start}_{n}_{size}.npz"
        if not path.exists():
            world = world or SyntheticWorld()
            data = render_views(world, sample_views(first_seed + start, n), size)
            with atomic_path(path) as tmp:
                np.savez(tmp, rgb=data["rgb"], labels=data["labels"])
            if log:
                log(f"parser: rendered {path.name}")
        files.append(path)
    return load_views_npz(files)


@torch.no_grad()
def generator_views(G, data: dict[str, np.ndarray], batch: int = 8, log=None) -> tuple[np.ndarray, np.ndarray]:
    """G's images of the world's heads (`base.render_views`: each head's latent, mapped with the frontal
    camera as the engine's faces are) at the world's cameras, paired with the world's labels of those
    views: what Θ must read in stage 2 is G's image, blurrier than any render, so it learns that image
    as the world's truth. Images are brought to the labels' size.
    data: a `base_data` view set (heads, views, ...) -> rgb (N, S, S, 3) uint8, labels (N, S, S) uint8;
    `log` hears of every tenth of the views done (rendering 4,000 takes minutes on a CPU)."""
    from .base import render_views

    G = G.eval()
    heads, views, size = data["labels"].shape[:3]
    total = heads * views
    rgb = np.empty((total, size, size, 3), np.uint8)
    started, tenth = time.time(), 0
    for start in range(0, total, batch):
        idx = np.arange(start, min(start + batch, total))
        image = render_views(G, data, idx)["image"]
        rgb[idx] = ((image.clamp(-1, 1) * 0.5 + 0.5) * 255).round().byte().permute(0, 2, 3, 1).numpy()
        if log and (idx[-1] + 1) * 10 // total > tenth:
            tenth = (idx[-1] + 1) * 10 // total
            log(f"parser: G's images {idx[-1] + 1}/{total} ({time.time() - started:.0f} s)")
    return rgb, data["labels"].reshape(heads * views, size, size)


def resized_views(rgb: np.ndarray, labels: np.ndarray, size: int, chunk: int = 256) -> tuple[np.ndarray, np.ndarray]:
    """Views brought to size² (as `_batch` brings them), so views of several sizes can share one training set."""
    if rgb.shape[1] == size:
        return rgb, labels
    out_rgb = np.empty((len(rgb), size, size, 3), np.uint8)
    out_labels = np.empty((len(rgb), size, size), labels.dtype)
    for i in range(0, len(rgb), chunk):
        x, y = _resize(
            torch.from_numpy(rgb[i : i + chunk]).permute(0, 3, 1, 2).float(),
            torch.from_numpy(labels[i : i + chunk].astype(np.int64)),
            size,
        )
        out_rgb[i : i + chunk] = x.round().clamp(0, 255).byte().permute(0, 2, 3, 1).numpy()
        out_labels[i : i + chunk] = y.numpy().astype(labels.dtype)
    return out_rgb, out_labels


def cached_generator_views(
    base: str | os.PathLike, view_set, data_dir: str | os.PathLike, cache: str | os.PathLike, log=None
) -> tuple[np.ndarray, np.ndarray]:
    """`generator_views` of `view_set` (rendered by the world into `data_dir` first where missing) for the
    model file `base`, computed once into `cache` (named by the file's digest)."""
    from ..formats.model_file import file_digest, load_model
    from .view_sets import render_view_set

    vs = view_set
    path = (
        Path(cache)
        / f"generator_{file_digest(base)}_{vs.first_seed}_{vs.heads}_v{vs.views}_s{vs.size}_y{vs.yaw_range:g}.npz"
    )
    if not path.exists():
        rgb, labels = generator_views(load_model(base)[0], render_view_set(view_set, data_dir, log=log), log=log)
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(path) as tmp:
            np.savez(tmp, rgb=rgb, labels=labels)
        if log:
            log(f"parser: rendered {path.name} with {base}")
    with np.load(path) as f:
        return f["rgb"], f["labels"]
