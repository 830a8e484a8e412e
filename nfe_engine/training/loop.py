"""What the training stages share: resumable checkpoints, progress with ETA, a JSONL log, a loss
curve, a clean stop after `--max-minutes`, and multi-process runs under `torchrun`.

Checkpoints hold state dicts, optimiser states, the step and every process's RNG states as plain
tensors and containers, so they load with `torch.load(weights_only=True)` and a resumed run, one
process or several, draws what the uninterrupted run would have drawn.
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from torch import nn

from ..errors import NFEError
from ..formats.image_io import atomic_path
from ..model.precision import training_autocast
from ..rendering.renderer import coarse_gradients

# -------------------------------------------------------------------------------------------------
# processes
_OWN_GROUP = False  # whether init_distributed created the process group (end_distributed leaves only that)


def init_distributed(device: str) -> tuple[int, int, torch.device]:
    """(rank, world size, device). Under torchrun (WORLD_SIZE set) joins the process group: nccl on
    GPUs (one per LOCAL_RANK), gloo on the CPU. Without torchrun: rank 0 of 1."""
    global _OWN_GROUP
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if device == "cuda" and not torch.cuda.is_available():
        from ..errors import NFEError

        raise NFEError("--device cuda was asked for but this PyTorch sees no CUDA GPU; use --device cpu")
    if world == 1:
        return 0, 1, torch.device(device)
    local = int(os.environ.get("LOCAL_RANK", "0"))
    if device == "cuda":
        torch.cuda.set_device(local)
    if not dist.is_initialized():
        dist.init_process_group("nccl" if device == "cuda" else "gloo")
        _OWN_GROUP = True
    dev = torch.device("cuda", local) if device == "cuda" else torch.device("cpu")
    return dist.get_rank(), dist.get_world_size(), dev


def _all_reduce(t: torch.Tensor, op=dist.ReduceOp.SUM) -> torch.Tensor:
    """In place across processes; nccl only reduces GPU tensors, so CPU values travel through the GPU."""
    if dist.get_backend() == "nccl":
        d = t.cuda()
        dist.all_reduce(d, op=op)
        t.copy_(d.cpu())
    else:
        dist.all_reduce(t, op=op)
    return t


def all_reduce_mean(values: dict[str, float], world: int) -> dict[str, float]:
    if world == 1:
        return values
    t = _all_reduce(torch.tensor(list(values.values()), dtype=torch.float64))
    return dict(zip(values, (t / world).tolist()))


def stop_together(deadline: Deadline) -> bool:
    """`deadline.expired()` agreed by every process: clocks differ, a STOP file appears between two
    processes' looks, and a process that left the loop alone would leave the others waiting in the
    next step's gradient all-reduce."""
    expired = deadline.expired()
    if not dist.is_initialized() or (
        deadline.end is None and deadline.stop_file is None
    ):  # every process runs to the same step
        return expired
    return bool(_all_reduce(torch.tensor([float(expired)]), dist.ReduceOp.MAX).item())


def end_distributed() -> None:
    """Every process waits for rank 0's final writes, then leaves the process group; a process that
    simply exits tears gloo's connections down under the others (a SIGABRT in the peer). A group the
    caller made itself is left to the caller."""
    global _OWN_GROUP
    if dist.is_initialized() and _OWN_GROUP:
        dist.barrier()
        dist.destroy_process_group()
        _OWN_GROUP = False


# -------------------------------------------------------------------------------------------------
# checkpoints
def save_checkpoint(
    path: str | os.PathLike,
    step: int,
    modules: dict[str, nn.Module],
    optimisers: dict[str, torch.optim.Optimizer],
    rng: np.random.Generator,
    extra: dict | None = None,
) -> None:
    """Every process calls it at the same step: under torchrun it gathers each process's RNG states (a
    collective), and rank 0 writes the file."""
    own = {"torch_rng": torch.get_rng_state(), "numpy_rng": json.dumps(rng.bit_generator.state)}
    if torch.cuda.is_available() and torch.cuda.is_initialized():  # ray jitter on a GPU draws from its own generator
        own["cuda_rng"] = torch.cuda.get_rng_state()
    ranks = [own]
    if dist.is_initialized():
        ranks = [None] * dist.get_world_size()
        dist.all_gather_object(ranks, own)
        if dist.get_rank():
            return
    state = {
        "step": step,
        "modules": {k: m.state_dict() for k, m in modules.items()},
        "optimisers": {k: o.state_dict() for k, o in optimisers.items()},
        "rank_rngs": ranks,  # each process's; rank 0's first
        "extra": json.dumps(extra or {}),
    }
    with atomic_path(path) as tmp:
        torch.save(state, tmp)


class LossModule(nn.Module):
    """A network with its loss function, so that DistributedDataParallel sees the whole step's forward:
    `module(*args)` = `fn(net, *args)` -> (loss, terms); gradients are averaged across processes."""

    def __init__(self, net: nn.Module, fn):
        super().__init__()
        self.net = net
        self.fn = fn

    def forward(self, *args):
        return self.fn(self.net, *args)


def optimiser_step(loss: torch.Tensor, opt: torch.optim.Optimizer) -> bool:
    """Backward and step, unless the loss or a gradient is not finite (then the step is skipped, the
    weights stay as they were, and False is returned so the caller can count it)."""
    opt.zero_grad(set_to_none=True)
    finite = torch.isfinite(loss.detach()).float()
    if dist.is_initialized():  # every process skips together, or DDP's gradient all-reduce would wait forever
        dist.all_reduce(finite, op=dist.ReduceOp.MIN)
    if not finite:
        return False
    loss.backward()
    grads = [p.grad for group in opt.param_groups for p in group["params"] if p.grad is not None]
    if grads and not torch.isfinite(torch.stack([g.abs().sum() for g in grads]).sum()):
        opt.zero_grad(set_to_none=True)
        return False
    opt.step()
    return True


def training_step(
    model, args: tuple, opt, cfg, dev, step: int, skipped: int, progress, world: int, save
) -> tuple[int, int]:
    """One step of any stage: `model(*args)` -> (loss, terms) under the stage's autocast and coarse-pass
    setting (cfg.precision, cfg.coarse_grad), the guarded optimiser step, the progress line, and
    `save(step)` every cfg.checkpoint_every steps. -> (step, skipped) after it."""
    with training_autocast(dev, cfg.precision), coarse_gradients(cfg.coarse_grad):
        loss, terms = model(*args)
    skipped += not optimiser_step(loss, opt)
    step += 1
    progress.update(step, all_reduce_mean({**terms, "skipped": float(skipped)}, world))
    if step % cfg.checkpoint_every == 0:
        save(step)
    return step, skipped


def param_groups(net: nn.Module, lr_scale: dict[str, float] | None = None) -> list[dict]:
    """The trainable parameters as optimiser groups; a parameter whose name starts with a key of
    `lr_scale` gets that learning-rate factor (kept in the group as "lr_scale", see `set_cosine_lr`)."""
    lr_scale = lr_scale or {}
    groups: dict[float, list] = {}
    for name, p in net.named_parameters():
        if p.requires_grad:
            scale = next((v for k, v in lr_scale.items() if name.startswith(k)), 1.0)
            groups.setdefault(scale, []).append(p)
    return [{"params": ps, "lr_scale": scale} for scale, ps in sorted(groups.items())]


def set_cosine_lr(opt: torch.optim.Optimizer, lr: float, step: int, total_steps: int) -> float:
    """Cosine decay from `lr` to 0 over `total_steps`, times each group's "lr_scale"; returns the base rate."""
    now = lr * 0.5 * (1 + math.cos(math.pi * step / total_steps))
    for group in opt.param_groups:
        group["lr"] = now * group.get("lr_scale", 1.0)
    return now


def start_run(
    out_dir: Path,
    name: str,
    net: nn.Module,
    loss_fn,
    lr: float,
    betas: tuple[float, float],
    seed: int,
    rank: int,
    world: int,
    resume: bool,
    total_steps: int,
    log,
    lr_scale: dict[str, float] | None = None,
) -> tuple[nn.Module, torch.optim.Optimizer, np.random.Generator, int, Progress]:
    """Optimiser over the trainable parameters (per-name lr factors, `param_groups`), per-rank RNG,
    resume from out_dir/checkpoint.pt, progress.
    Returns (the loss module, DDP-wrapped under torchrun; optimiser; rng; step; progress)."""
    model = LossModule(net, loss_fn)
    if world > 1:
        model = torch.nn.parallel.DistributedDataParallel(model, find_unused_parameters=True)
    opt = torch.optim.Adam(param_groups(net, lr_scale), lr=lr, betas=tuple(betas))
    scales = [g["lr_scale"] for g in opt.param_groups]
    rng = np.random.default_rng([seed, rank])
    step, exact = 0, False
    if resume and (out_dir / "checkpoint.pt").exists():
        try:
            step, _, exact = load_checkpoint(out_dir / "checkpoint.pt", {name: net}, {name: opt}, rng, rank, world)
        except ValueError as exc:  # torch: the optimiser's parameter groups differ from the checkpoint's
            raise NFEError(
                f"{out_dir / 'checkpoint.pt'} was written with other learning-rate groups ({exc}); "
                "start a new run (--no-resume, or another --out; --init takes its weights)"
            ) from None
        for group, scale in zip(opt.param_groups, scales):  # this run's factors, not the checkpoint's
            group["lr_scale"] = scale
        log(f"resumed at step {step}")
    if (
        rank and not exact
    ):  # a fresh run seeded every rank alike, or a checkpoint without this rank's states: its own stream
        rng = np.random.default_rng([seed, rank, step])
        torch.manual_seed(int(rng.integers(2**62)))
    return model, opt, rng, step, Progress(total_steps, out_dir / "log.jsonl", step, enabled=rank == 0)


def finish_run(
    out_dir: Path,
    step: int,
    modules: dict[str, nn.Module],
    optimisers: dict[str, torch.optim.Optimizer],
    rng: np.random.Generator,
    config: dict,
    model_name: str,
    generator: nn.Module,
    source: str,
    stage: str,
) -> Path:
    """End of a run: last checkpoint (every process calls it, `save_checkpoint`), then on rank 0 the model
    file and the loss curve. Returns the model's path."""
    from ..formats.model_file import save_model

    save_checkpoint(out_dir / "checkpoint.pt", step, modules, optimisers, rng, {"config": config})
    if dist.is_initialized() and dist.get_rank():
        return out_dir / model_name
    save_model(
        out_dir / model_name, generator.eval(), source=source, extra={"stage": stage, "steps": step, "config": config}
    )
    if (out_dir / "log.jsonl").exists():
        loss_curve_png(out_dir / "log.jsonl", out_dir / "loss_curve.png")
    return out_dir / model_name


def load_checkpoint(
    path: str | os.PathLike,
    modules: dict[str, nn.Module],
    optimisers: dict[str, torch.optim.Optimizer],
    rng: np.random.Generator,
    rank: int = 0,
    world: int = 1,
) -> tuple[int, dict, bool]:
    """Restore modules, optimisers and RNGs in place: process `rank` of `world` takes its own RNG states
    where the checkpoint has them for that many processes, else rank 0's. Returns (step, extra, whether
    this process's own states were restored)."""
    state = torch.load(path, map_location="cpu", weights_only=True)
    for k, m in modules.items():
        m.load_state_dict(state["modules"][k])
    for k, o in optimisers.items():
        o.load_state_dict(state["optimisers"][k])
    # checkpoints from before per-process states kept rank 0's alone, at the top level
    ranks = state.get("rank_rngs") or [{"torch_rng": state["torch_rng"], "numpy_rng": state["numpy_rng"]}]
    exact = len(ranks) == world and rank < world
    own = ranks[rank] if exact else ranks[0]
    torch.set_rng_state(own["torch_rng"])
    if "cuda_rng" in own and torch.cuda.is_available():
        torch.cuda.set_rng_state(own["cuda_rng"])
    rng.bit_generator.state = json.loads(own["numpy_rng"])
    return int(state["step"]), json.loads(state["extra"]), exact


# -------------------------------------------------------------------------------------------------
# progress
class Progress:
    """One line per `every` steps (losses, s/step, ETA) on stderr and one JSON record per line in `log_path`."""

    def __init__(
        self,
        total: int,
        log_path: str | os.PathLike | None,
        start_step: int = 0,
        every: int = 10,
        enabled: bool = True,
        stream=None,
    ):
        self.total, self.every, self.enabled = total, every, enabled
        self.log_path = Path(log_path) if log_path else None
        self.stream = stream or sys.stderr
        self.t0, self.s0 = time.time(), start_step
        self.sums: dict[str, float] = {}
        # per term: a term some steps leave out (--image-every) is averaged over the steps that have it
        self.counts: dict[str, int] = {}

    def update(self, step: int, losses: dict[str, float]) -> None:
        for k, v in losses.items():
            self.sums[k] = self.sums.get(k, 0.0) + v
            self.counts[k] = self.counts.get(k, 0) + 1
        if not self.enabled or (step % self.every and step != self.total):
            return
        mean = {k: v / self.counts[k] for k, v in self.sums.items()}
        self.sums, self.counts = {}, {}
        elapsed = time.time() - self.t0
        rate = elapsed / max(step - self.s0, 1)
        eta = rate * (self.total - step)
        text = " ".join(f"{k} {v:.4f}" for k, v in mean.items())
        print(f"step {step}/{self.total} | {text} | {rate:.2f} s/step | ETA {_hms(eta)}", file=self.stream, flush=True)
        if self.log_path:
            with open(self.log_path, "a") as f:
                f.write(
                    json.dumps({"step": step, "time": round(elapsed, 1), **{k: round(v, 6) for k, v in mean.items()}})
                    + "\n"
                )

    def log_event(self, record: dict) -> None:
        if self.enabled and self.log_path:
            with open(self.log_path, "a") as f:
                f.write(json.dumps(record) + "\n")


def _hms(seconds: float) -> str:
    s = int(seconds)
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}"


class Deadline:
    """`--max-minutes`, or a file named STOP put in the run folder (`touch RUN/STOP`: a background run,
    torchrun's included, stopped cleanly now, without killing it): `expired()` becomes true then
    (checked between steps). Only a STOP touched since `started` (the command's start, before any
    setup) counts, so one left from an earlier stop does not stop the run that resumes."""

    def __init__(self, minutes: float | None, run_dir: str | os.PathLike | None = None, started: float | None = None):
        self.end = None if minutes is None else time.time() + 60 * minutes
        self.stop_file = None if run_dir is None else Path(run_dir) / "STOP"
        self.started = time.time() if started is None else started

    def expired(self) -> bool:
        if self.end is not None and time.time() >= self.end:
            return True
        try:
            return self.stop_file is not None and self.stop_file.stat().st_mtime >= self.started
        except FileNotFoundError:
            return False


def loss_curve_png(
    log_path: str | os.PathLike, png_path: str | os.PathLike, size: tuple[int, int] = (720, 400)
) -> None:
    """Plot every loss of a JSONL log against its step (log scale) with Pillow; one colour per loss."""
    from PIL import Image, ImageDraw

    records = [json.loads(line) for line in Path(log_path).read_text().splitlines() if line.strip()]
    records = [r for r in records if "step" in r]
    keys = [k for k in (records[0] if records else {}) if k not in ("step", "time", "skipped")]
    img = Image.new("RGB", size, "white")
    draw = ImageDraw.Draw(img)
    w, h = size
    left, top, right, bottom = 50, 20, w - 150, h - 30
    draw.rectangle([left, top, right, bottom], outline=(0, 0, 0))
    if records and keys:
        steps = np.array([r["step"] for r in records], dtype=float)
        colours = [
            (31, 119, 180),
            (255, 127, 14),
            (44, 160, 44),
            (214, 39, 40),
            (148, 103, 189),
            (140, 86, 75),
            (227, 119, 194),
            (127, 127, 127),
        ]
        vals = {k: np.log10(np.clip([r.get(k, np.nan) for r in records], 1e-6, None)) for k in keys}
        lo = min(np.nanmin(v) for v in vals.values())
        hi = max(np.nanmax(v) for v in vals.values())
        hi = hi if hi > lo else lo + 1
        sx = (right - left) / max(steps.max() - steps.min(), 1)
        for i, k in enumerate(keys):
            pts = [
                (left + (s - steps.min()) * sx, bottom - (v - lo) / (hi - lo) * (bottom - top))
                for s, v in zip(steps, vals[k])
                if np.isfinite(v)
            ]
            colour = colours[i % len(colours)]
            if len(pts) > 1:
                draw.line(pts, fill=colour, width=2)
            draw.text((right + 10, top + 16 * i), k, fill=colour)
        draw.text((5, top), f"1e{hi:.1f}", fill=(0, 0, 0))
        draw.text((5, bottom - 10), f"1e{lo:.1f}", fill=(0, 0, 0))
        draw.text((left, bottom + 8), f"step {int(steps.min())}", fill=(0, 0, 0))
        draw.text((right - 70, bottom + 8), f"step {int(steps.max())}", fill=(0, 0, 0))
    with atomic_path(png_path) as tmp:
        img.save(tmp, format="PNG")
