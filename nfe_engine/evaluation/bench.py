"""Benchmarks (`nfe bench ...`): seconds per frame, fast paths against their references, in one run.

Timings on shared machines are noisy; the report gives medians and the fast/reference ratios measured
in the same process, which are the figures to compare across machines.
"""

from __future__ import annotations

import contextlib
import copy
import math
import resource
import statistics
import time

import torch

from ..camera import Camera
from ..engine import EMBEDDED_MODEL, Engine
from ..errors import NFEError
from ..model.precision import resolve_precision
from ..networks.layers import set_modulation
from ..rendering.occupancy import SparseField, cell_centres


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _timed(fn, repeats: int) -> tuple[float, object]:
    times, result = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), result


def psnr(a: torch.Tensor, b: torch.Tensor, value_range: float = 2.0) -> float:
    """PSNR in dB of a against b for images spanning `value_range` ([-1, 1] -> 2)."""
    mse = torch.mean((a.float() - b.float()) ** 2).item()
    return float("inf") if mse == 0 else 10 * math.log10(value_range**2 / mse)


class _LevelSet:
    """A random-weights field made to have a surface: its raw density's level `level` (a quantile of it over
    the box) made a sharp boundary, (sigma - level) * gain. Random weights render a half-transparent fog
    that fills the box, which no occupancy grid can skip; a head leaves most of the box empty."""

    def __init__(self, field, level: float, gain: float):
        self.field, self.level, self.gain = field, level, gain

    def __getattr__(self, name):
        return getattr(self.field, name)

    def __call__(self, points):
        sigma, features = self.field(points)
        return (sigma - self.level) * self.gain, features

    def density(self, points):
        return (self.field.density(points) - self.level) * self.gain

    @classmethod
    def of(cls, field, box: float, empty_share: float = 0.8) -> _LevelSet:
        """Its level at the `empty_share` quantile of the density at a 32³ lattice of the box."""
        pts = cell_centres(32, box, field.planes.device)
        with torch.no_grad():
            sigma = field.density(pts.expand(field.planes.shape[0], -1, -1)).float().flatten()
        level = float(torch.quantile(sigma, empty_share))
        return cls(field, level, 40.0 / max(float(sigma.max()) - level, 1e-6))  # ~40 at the densest point


def bench_render(
    preset_name: str, repeats: int = 3, device: str = "cpu", reference: bool = True, bf16: bool = True
) -> dict:
    """Full frame (synthesis + neural rendering + super-resolution) and cached-plane frame at the preset's
    output size, with the stage breakdown, for: the fast path in fp32 with every sample decoded (`dense`) and
    with the occupancy grid (`sparse`: the grid built in the full frame, cached with the planes in the
    cached one), the fast path with bf16 convolutions (and its PSNR against fp32; `bf16=False` leaves it
    out), and the reference implementations. The random weights' density is made a surface first
    (`_LevelSet`: 20 % of the box inside), the same for every path."""
    engine = Engine.load(f"init:{preset_name}", device=device, precision="fp32")
    g = engine.generator
    face = engine.generate(seed=0)
    cam = Camera.orbit(20.0, 5.0)
    c2w = torch.from_numpy(cam.cam2world).to(engine.device)[None]
    K = torch.from_numpy(cam.intrinsics).to(engine.device)[None]
    ws = face.ws.to(engine.device)
    box = g.cfg.rendering.box_warp
    with torch.no_grad():
        surface = _LevelSet.of(g.field(*g.normalised_planes(ws)), box)

    def stages(ref: bool, precision: str, sparse: bool = False) -> tuple[dict, torch.Tensor]:
        g.set_precision(precision)
        with torch.no_grad():
            t_syn, (normalised, stats) = _timed(lambda: g.normalised_planes(ws, reference=ref), repeats)
            t_field, field = _timed(
                lambda: _LevelSet(g.field(normalised, stats, reference=ref), surface.level, surface.gain), repeats
            )
            t_grid, grid = _timed(lambda: g.occupancy_grid(field), repeats) if sparse else (0.0, None)
            query = SparseField(field, grid) if sparse else field
            t_ren, out = _timed(
                lambda: g.render_field(query, c2w, K, generator=torch.Generator().manual_seed(0)), repeats
            )
            t_sr, image = _timed(lambda: g.superresolve(out["feature_image"], ws, reference=ref), repeats)
        cached = t_field + t_ren + t_sr
        times = {
            "synthesis_s": t_syn,
            "render_s": t_ren,
            "superresolution_s": t_sr,
            "cached_frame_s": cached,
            "full_frame_s": t_syn + t_grid + cached,
            "frames_per_s_cached": 1.0 / cached,
            "opacity_mean": float(out["opacity"].mean()),
        }
        if sparse:
            times.update(grid_s=t_grid, grid_share=grid.share())
        return times, image

    report = {
        "benchmark": "render",
        "preset": preset_name,
        "device": str(engine.device),
        "threads": torch.get_num_threads(),
        "output_size": g.cfg.image_resolution,
        "neural_rendering_resolution": g.cfg.rendering.neural_rendering_resolution,
        "samples_per_ray": g.cfg.rendering.depth_resolution + g.cfg.rendering.depth_resolution_importance,
        "repeats": repeats,
    }
    stages(False, "fp32")  # warm-up: allocator, oneDNN kernels
    report["fast_fp32"], image32 = stages(False, "fp32")
    report["fast_fp32_sparse"], image_sparse = stages(False, "fp32", sparse=True)
    report["sparse_psnr_vs_dense_db"] = psnr(image_sparse, image32)
    variants = ["fast_fp32", "fast_fp32_sparse"]
    if bf16:
        stages(False, "bf16")
        report["fast_bf16"], image16 = stages(False, "bf16")
        report["bf16_psnr_vs_fp32_db"] = psnr(image16, image32)
        report["fast_bf16_sparse"], _ = stages(False, "bf16", sparse=True)
        variants += ["fast_bf16", "fast_bf16_sparse"]
    if reference:
        report["reference"], image_ref = stages(True, "fp32")
        report["fast_fp32_psnr_vs_reference_db"] = psnr(image32, image_ref)
        for variant in variants:
            for frame in ("full", "cached"):
                report[f"speedup_{frame}_{variant}"] = (
                    report["reference"][f"{frame}_frame_s"] / report[variant][f"{frame}_frame_s"]
                )
    g.set_precision(engine.precision)
    report["peak_rss_mb"] = _peak_rss_mb()
    return report


def bench_synth(batch: int = 8, size: int = 128, repeats: int = 3) -> dict:
    """Seconds to build and render a batch of synthetic heads (RGB, labels, depth, opacity), 2x2 supersampled."""
    import numpy as np

    from ..camera import PoseDistribution
    from ..synthetic.world import SyntheticWorld

    t0 = time.perf_counter()
    world = SyntheticWorld()
    load = time.perf_counter() - t0
    params = [world.params(seed=s) for s in range(batch)]
    cams = PoseDistribution().sample(np.random.default_rng(0), batch)
    world.render(params, cams, size)  # warm-up
    t_batch, _ = _timed(lambda: world.render(params, cams, size), repeats)
    t_build, _ = _timed(lambda: world.scenes(params), repeats)
    return {
        "benchmark": "synth",
        "batch": batch,
        "size": size,
        "supersample": 2,
        "threads": torch.get_num_threads(),
        "load_s": load,
        "batch_s": t_batch,
        "build_s": t_build,
        "per_head_s": t_batch / batch,
        "repeats": repeats,
        "peak_rss_mb": _peak_rss_mb(),
    }


def bench_mesh(
    model: str = "default",
    resolution: int = 256,
    texture_size: int = 2048,
    grid_preset: str = "ffhq512",
    seed: int = 0,
    precision: str = "auto",
) -> dict:
    """The whole mesh pipeline on `model` (grid + marching cubes + UVs + bake, seconds per stage), and the
    density grid of `grid_preset` (untrained weights drawn from `seed`) coarse-to-fine against dense
    sampling of every voxel, with the Chamfer distance between their surfaces."""
    import numpy as np

    from ..mesh import grid, surface

    engine = Engine.load(model, precision=precision)
    face = engine.generate(seed=seed, truncation=0.7)
    t0 = time.perf_counter()
    mesh = engine.mesh(face, resolution, texture_size)
    pipeline = {
        "model": engine.model_id,
        "precision": engine.precision,
        "resolution": resolution,
        "texture_size": texture_size,
        "seconds": round(time.perf_counter() - t0, 2),
        "stages": mesh.stats["seconds"],
        "faces": mesh.stats["faces"],
        "uv_coverage": mesh.stats["uv_coverage"],
        "watertight": mesh.stats["watertight"],
    }

    big = Engine.load(f"init:{grid_preset}", init_seed=seed)
    bface = big.generate(seed=seed)
    normalised, _ = big._synthesise(bface.ws)
    field = big.generator.field(normalised, bface.appearance)

    def density(points):
        with torch.no_grad():
            return field.density(points[None])[0, :, 0].float()

    t0 = time.perf_counter()
    dense = grid.dense_grid(density, resolution)
    t_dense = time.perf_counter() - t0
    level = float(np.percentile(dense, 95))  # untrained weights: a surface inside their fog
    t0 = time.perf_counter()
    fast, counts = grid.coarse_to_fine_grid(density, resolution, level=level)
    t_fast = time.perf_counter() - t0
    va, _ = surface.marching_cubes(dense, level)
    vb, _ = surface.marching_cubes(fast, level)
    chamfer = _chamfer(va, vb)
    return {
        "pipeline": pipeline,
        "grid": {
            "preset": grid_preset,
            "resolution": resolution,
            "dense_s": round(t_dense, 2),
            "coarse_to_fine_s": round(t_fast, 2),
            "speedup": round(t_dense / t_fast, 2),
            "evaluated": counts,
            "chamfer_box_fraction": chamfer,
            "level": level,
        },
    }


def bench_edit(
    model: str = "default",
    steps: int = 100,
    seed: int = 900_003,
    size: int | None = None,
    precision: str = "auto",
    **options,
) -> dict:
    """One mask-guided edit of `steps` steps at the model's resolution: the hair of a held-out head
    brought 12 rows lower over the forehead at the frontal camera (the edit docs/editing.md times).
    `options`: EditConfig fields (e.g. `lpips_size=None`, the reference path). Also gives the hair's IoU
    and the PSNR outside the region of interest (issue 5's measures) to compare the paths."""
    import numpy as np

    from ..editing.mask_edit import dilate_mask
    from ..labels import label_index
    from .model_eval import image_psnr

    engine = Engine.load(model, precision=precision)
    face = engine.generate(seed=seed, truncation=1.0)
    cam = Camera.orbit(0.0, 0.0)
    size = size or engine.cfg.image_resolution
    target = engine.render(face, cam, size, ("labels",), jitter=False)["labels"].copy()
    skin, hair = label_index("skin"), label_index("hair")
    rows = np.where((target == skin).any(1))[0]
    if rows.size == 0:
        raise NFEError(
            f"the benchmark's face (seed {seed}) shows no skin at the frontal camera with model {engine.model_id}: "
            "the edit benchmark paints hair over the forehead and needs a model that renders skin (a trained one)"
        )
    band = (
        (np.arange(size)[:, None] >= rows.min())
        & (np.arange(size)[:, None] < rows.min() + 12 * size // 128)
        & (target == skin)
    )
    target[band] = hair
    engine.lpips()  # loaded once, as the worker keeps it
    t0 = time.perf_counter()
    edited = engine.edit(face, cam, target, steps=steps, size=size, **options)
    seconds = time.perf_counter() - t0
    roi = dilate_mask(torch.from_numpy(band), 3).numpy()  # the edit's own ROI: the painted pixels, grown by 3
    before, after = (engine.render(f, cam, size, ("rgb",), jitter=False)["rgb"] for f in (face, edited))
    return {
        "model": engine.model_id,
        "precision": engine.precision,
        "steps": steps,
        "size": size,
        "seconds": round(seconds, 2),
        "per_step_s": round(seconds / steps, 3),
        "painted_pixels": int(band.sum()),
        "iou": edited.history[-1]["iou"],
        "psnr_outside_roi": round(image_psnr(after[~roi], before[~roi]), 2),
        "peak_rss_mb": _peak_rss_mb(),
    }


@contextlib.contextmanager
def _path_settings(engine, options: dict):
    """Apply a timed path's engine-wide settings, popped from `options`: `modulate` (`set_modulation`) and
    `precision` (the engine's, for its renders and its optimisations' autocast); restored after."""
    before = engine.precision
    set_modulation(engine.generator, options.pop("modulate", "auto"))
    engine.set_precision(options.pop("precision", before))
    try:
        yield
    finally:
        set_modulation(engine.generator, "auto")
        engine.set_precision(before)


# The mask edit's paths `bench_edit_paths` times: EditConfig fields, and `modulate`, the synthesis layers' form of
# the modulated convolution (networks/layers.py; "weights": per-sample weights; the default, "auto": the activation
# form wherever a gradient is recorded, so in every timed step).
EDIT_PATHS = {
    "reference": {"lpips_size": None, "modulate": "weights", "preserve": "image", "precision": "fp32"},
    "default": {},
    "preserve=image": {"preserve": "image"},
    "modulate=weights": {"modulate": "weights"},
    "coarse_grad=False": {"coarse_grad": False},
}


def bench_edit_paths(
    model: str = "init:nfe_ffhq64",
    steps: int = 4,
    precision: str = "auto",
    rounds: int = 1,
    paths: tuple[str, ...] | None = None,
) -> dict:
    """Seconds per step of a mask edit along each of `EDIT_PATHS` (or the named `paths`; the reference always),
    in one process: a 64-row band painted hair (or skin where it is hair) at the frontal camera, any weights
    (random ones render no face, so no skin is needed). The mean of the steps after the first (whose time holds
    the setup renders); with `rounds` > 1 the paths take turns, one edit each a round, and each path's figure
    is its median over the rounds (a load that drifts meets every path alike)."""
    import numpy as np

    if steps < 2:
        raise NFEError(f"the edit's paths are timed over the steps after the first: steps must be >= 2, got {steps}")

    from ..labels import label_index

    engine = Engine.load(model, precision=precision)
    engine.lpips()
    face = engine.generate(seed=3, truncation=1.0)
    cam = Camera.orbit(0.0, 0.0)
    size = engine.cfg.image_resolution
    own = engine.render(face, cam, size, ("labels",), jitter=False)["labels"]
    rows, cols = slice(3 * size // 16, 5 * size // 16), slice(size // 4, 3 * size // 4)
    hair = label_index("hair")
    target = own.copy()
    target[rows, cols] = hair if (own[rows, cols] != hair).any() else label_index("skin")
    names = ["reference", *(n for n in (paths or EDIT_PATHS) if n != "reference")]
    unknown = [n for n in names if n not in EDIT_PATHS]
    if unknown:
        raise NFEError(f"unknown edit paths {unknown}; known: {list(EDIT_PATHS)}")
    out = {"model": engine.model_id, "precision": engine.precision, "size": size, "steps": steps, "rounds": rounds}
    times: dict[str, list[float]] = {name: [] for name in names}
    for _ in range(rounds):
        for name in names:
            options = dict(EDIT_PATHS[name])
            stamps = [time.perf_counter()]
            with _path_settings(engine, options):
                engine.edit(
                    face,
                    cam,
                    target,
                    steps=steps,
                    size=size,
                    progress=lambda *_, t=stamps: t.append(time.perf_counter()),
                    **options,
                )
            times[name].append(float(np.mean(np.diff(stamps[1:]))))
    out["paths"] = {}
    for name, seconds in times.items():
        per_step = float(np.median(seconds))
        out["paths"][name] = {"per_step_s": round(per_step, 2), "100_steps_min": round(100 * per_step / 60, 1)}
        if rounds > 1:
            out["paths"][name]["rounds_s"] = [round(t, 2) for t in seconds]
    ref = out["paths"]["reference"]["per_step_s"]
    for path in out["paths"].values():
        path["x_reference"] = round(path["per_step_s"] / ref, 2)
    return out


# The inversion's paths `bench_invert_paths` times: InversionConfig fields and `modulate` (as EDIT_PATHS). The
# reference is the path before issue 24 with its steps (200 / 100 / 200); each path's steps give `all_steps_min`.
INVERT_PATHS = {
    "reference": {
        "lpips_size": None,
        "modulate": "weights",
        "precision": "fp32",
        "w_steps": 200,
        "wplus_steps": 100,
        "tune_steps": 200,
    },
    "default": {},
    "default at the reference's steps": {"w_steps": 200, "wplus_steps": 100, "tune_steps": 200},
}


def bench_invert_paths(model: str = "init:nfe_ffhq64", steps: int = 3, precision: str = "auto") -> dict:
    """Seconds per step of a photo inversion's latent stage (W) and its generator tuning along each of
    `INVERT_PATHS`, in one process, on a framed crop of the astronaut photo (no landmarks: any weights): the
    mean of the steps after the first of each stage, `steps` steps a stage, no early stop. With the
    defaults' most steps (`InversionConfig`) it gives `all_steps_min`, the time of a run that never stops early."""
    import numpy as np

    if steps < 2:
        raise NFEError(f"the inversion's paths are timed over the steps after the first: steps >= 2, got {steps}")
    from ..editing.inversion import InversionConfig

    engine = Engine.load(model, precision=precision)
    engine.lpips()
    photo = np.asarray(sample_photo("astronaut"))[:256, 96:352]  # her face, square
    cfg = InversionConfig()
    out = {"model": engine.model_id, "precision": engine.precision, "steps": steps, "paths": {}}
    timed: dict[tuple, dict] = {}
    for name, options in INVERT_PATHS.items():
        options = dict(options)
        most = [options.pop(k, getattr(cfg, k)) for k in ("w_steps", "wplus_steps", "tune_steps")]
        key = tuple(sorted(options.items()))
        if key in timed:  # a path that differs from one timed only by its steps: the same steps' times
            per, seconds = timed[key]["per"], timed[key]["seconds"]
        else:
            with _path_settings(engine, options):
                per, seconds = _time_inversion(engine, photo, steps, options)
            timed[key] = {"per": per, "seconds": seconds}
        ceiling = (most[0] + most[1]) * per["w"] + most[2] * per["tuning"]
        out["paths"][name] = {
            "w_step_s": round(per["w"], 2),
            "tuning_step_s": round(per["tuning"], 2),
            "seconds": round(seconds, 1),
            "steps_at_most": most,
            "all_steps_min": round(ceiling / 60, 1),
        }
    ref = out["paths"]["reference"]
    for path in out["paths"].values():
        path["x_reference"] = {k: round(path[k] / ref[k], 2) for k in ("w_step_s", "tuning_step_s", "all_steps_min")}
    return out


def _time_inversion(engine, photo, steps: int, options: dict) -> tuple[dict[str, float], float]:
    """(mean seconds of the W and the tuning steps after each stage's first, seconds in all) of one framed
    inversion of `steps` + 1 steps a stage, no early stop."""
    import numpy as np

    stamps: dict[str, list[float]] = {}

    def progress(step, total, stage, losses):
        stamps.setdefault(stage, []).append(time.perf_counter())

    t0 = time.perf_counter()
    engine.invert(
        photo,
        framed=True,
        w_steps=steps + 1,
        wplus_steps=0,
        tune_steps=steps + 1,
        patience=None,
        progress=progress,
        **options,
    )
    return {stage: float(np.mean(np.diff(t))) for stage, t in stamps.items()}, time.perf_counter() - t0


def _training_steps(batch: int = 4):
    """One fixed batch of each training stage on the embedded models, as {stage: (loss_fn, params)}:
    loss_fn(precision) -> (loss, terms). The base's targets are its own renders of other latents
    (realistic images without rendering the world); the world stage's are the world's own views and
    3-D truth of a few training heads, made in a temporary folder."""
    import tempfile

    import numpy as np

    from ..camera import PoseDistribution
    from ..formats.model_file import load_model
    from ..losses.lpips import LPIPS
    from ..model.precision import training_autocast
    from ..training.base import BaseTrainConfig, base_losses
    from ..training.finetune import FinetuneConfig, finetune_losses, load_base
    from ..training.parser import EMBEDDED_PARSER, load_parser
    from .model_eval import EMBEDDED_BASE

    rng = np.random.default_rng(0)
    lpips = LPIPS.pretrained()
    G = load_base(EMBEDDED_BASE).eval().requires_grad_(False)
    cams = torch.from_numpy(np.stack([c.label() for c in PoseDistribution().sample(rng, batch)])).float()
    z = torch.from_numpy(rng.standard_normal((2, batch, G.cfg.mapping.z_dim))).float()
    with torch.no_grad():
        out = G(G.mapping(z[1], cams), cams, jitter=False)
    t = {
        "z": z[0],
        "camera": cams,
        "rgb": out["image"].clamp(-1, 1),
        "raw": out["rgb_raw"],
        "opacity_raw": out["opacity"],
        "depth_raw": out["depth"],
        "covered_raw": (out["opacity"] > 0.99).float(),
    }
    learner = copy.deepcopy(G).train().requires_grad_(True)
    G_tuned, _ = load_model(EMBEDDED_MODEL)
    G_tuned = G_tuned.train().requires_grad_(True)
    G_tuned.backbone.mapping.requires_grad_(False)
    parser = load_parser(EMBEDDED_PARSER)
    parser.net.requires_grad_(False)
    base_cfg, nfe_cfg = BaseTrainConfig(), FinetuneConfig()
    world_step = _world_step(G_tuned, lpips, rng, tempfile.mkdtemp(prefix="nfe_bench_"))

    def base(precision):
        learner.set_precision(precision)
        torch.manual_seed(0)
        with training_autocast("cpu", precision):
            return base_losses(learner, t, lpips, base_cfg, cams, update_w_avg=False)

    def nfe(precision):
        G.set_precision(precision)
        G_tuned.set_precision(precision)
        torch.manual_seed(0)
        with training_autocast("cpu", precision):
            return finetune_losses(G, G_tuned, parser, lpips, nfe_cfg, z[0, :3], cams[:3], cams[:3])

    return {
        "base": (base, [p for p in learner.parameters() if p.requires_grad]),
        "nfe": (nfe, [p for p in G_tuned.parameters() if p.requires_grad]),
        "world": world_step,
    }


def _world_step(G_nfe, lpips, rng, folder: str):
    """The world stage's step (`nfe train world`'s defaults) on a copy of the embedded model: (loss_fn, params)."""
    import shutil

    import numpy as np

    from ..model.precision import training_autocast
    from ..synthetic.point_truth import PointSet, build_point_set
    from ..training.base import TRAIN_SET, view_targets
    from ..training.configs import WorldTrainConfig
    from ..training.field_losses import point_batch
    from ..training.view_sets import ViewSet, render_view_set
    from ..training.world import patch_targets, world_losses

    cfg = WorldTrainConfig()
    try:
        truth = build_point_set(PointSet(TRAIN_SET.first_seed, cfg.point_heads), folder, 1.0, workers=1)
        data = render_view_set(ViewSet(TRAIN_SET.first_seed, cfg.point_heads, 1, TRAIN_SET.size), folder, workers=1)
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    G = copy.deepcopy(G_nfe).train().requires_grad_(True)
    heads = np.arange(cfg.point_heads)
    raw_size, white_back = G.cfg.rendering.neural_rendering_resolution, G.cfg.rendering.white_back
    t = view_targets(data, heads, raw_size, white_back)
    t.update(patch_targets(t, cfg.batch, raw_size, white_back, rng))
    points = point_batch(truth, heads, (cfg.surface_points, cfg.near_points, cfg.free_points), rng)

    def world(precision):
        G.set_precision(precision)
        torch.manual_seed(0)
        with training_autocast("cpu", precision):
            return world_losses(G, t, points, lpips, cfg, t["camera"])

    return world, [p for p in G.parameters() if p.requires_grad]


def gradient(loss: torch.Tensor, params: list[torch.Tensor]) -> torch.Tensor:
    """d loss / d params, flattened into one vector (zeros for parameters the loss does not use)."""
    grads = torch.autograd.grad(loss, params, allow_unused=True)
    return torch.cat([(g if g is not None else torch.zeros_like(p)).flatten() for g, p in zip(grads, params)])


def bench_train(repeats: int = 3) -> dict:
    """A training step (forward and backward) of each stage in fp32, under bf16 autocast, and under bf16
    with the coarse pass not differentiated (`--coarse-grad off`), alternated in one run; and, on the same
    batch, how far bf16 moves the loss and the gradient from fp32's, and the frozen coarse pass from bf16's."""
    from ..rendering.renderer import coarse_gradients

    if resolve_precision("auto", "cpu") != "bf16":
        raise NFEError("bench train compares bf16 against fp32, but this CPU has no native bf16 (AVX512-BF16 / AMX)")
    arms = {"fp32": ("fp32", True), "bf16": ("bf16", True), "coarse_off": ("bf16", False)}
    cosine = lambda a, b: round(float(torch.nn.functional.cosine_similarity(grads[a], grads[b], 0)), 4)  # noqa: E731
    report = {}
    for stage, (loss_fn, params) in _training_steps().items():
        times = {arm: [] for arm in arms}
        grads, losses = {}, {}
        for i in range(repeats + 1):  # the first round warms up and is not timed
            for arm, (precision, coarse) in arms.items():
                t0 = time.perf_counter()
                with coarse_gradients(coarse):
                    loss, _ = loss_fn(precision)
                    grads[arm] = gradient(loss, params)
                if i:
                    times[arm].append(time.perf_counter() - t0)
                losses[arm] = float(loss.detach())
        fp32, bf16, off = (statistics.median(times[arm]) for arm in arms)
        report[stage] = {
            "fp32_s": round(fp32, 3),
            "bf16_s": round(bf16, 3),
            "speedup": round(fp32 / bf16, 2),
            "loss_relative_change": round(losses["bf16"] / losses["fp32"] - 1, 4),
            "gradient_cosine": cosine("fp32", "bf16"),
            "gradient_norm_ratio": round(float(grads["bf16"].norm() / grads["fp32"].norm()), 3),
            "coarse_off_s": round(off, 3),
            "coarse_off_speedup_over_bf16": round(bf16 / off, 2),
            "coarse_off_gradient_cosine_with_bf16": cosine("bf16", "coarse_off"),
            "coarse_off_gradient_norm_ratio": round(float(grads["coarse_off"].norm() / grads["bf16"].norm()), 3),
        }
    report["threads"] = torch.get_num_threads()
    return report


def sample_photo(name: str):
    """A public-domain test photo (H, W, 3) uint8: "astronaut" (scikit-image's), "grace_hopper"
    (matplotlib's), or any other name read as an image path."""
    from ..formats.image_io import read_image

    if name == "astronaut":
        from skimage.data import astronaut

        return astronaut()
    if name == "grace_hopper":
        import matplotlib

        return read_image(f"{matplotlib.get_data_path()}/sample_data/grace_hopper.jpg")
    return read_image(name)


def bench_invert(model: str = "default", photo: str = "astronaut", precision: str = "auto", **options) -> dict:
    """Inversion of a photo (`sample_photo`) at the defaults (`InversionConfig`: at most W 100, W+ 50, pivotal
    tuning 100 steps, each stage stopping when its loss stops falling): landmarks, alignment and pose included
    (in the total, and in the first stage's time); the steps each stage ran, each stage's last losses and the
    PSNR of the inverted face at the estimated pose against the aligned crop (as `scripts/edit_report.py
    --part photos`). `options`: InversionConfig fields (the first defaults: `w_steps=200, wplus_steps=100,
    tune_steps=200, lr=0.01, tune_lr=3e-4, patience=None, lpips_size=None`)."""
    from .model_eval import image_psnr

    image = sample_photo(photo)
    engine = Engine.load(model, precision=precision)
    engine.lpips()
    stages: dict[str, float] = {}
    t0 = time.perf_counter()
    last = [t0]

    def progress(step, total, stage, losses):
        now = time.perf_counter()
        stages[stage] = round(stages.get(stage, 0.0) + now - last[0], 2)
        last[0] = now

    face, info = engine.invert(image, progress=progress, **options)
    seconds = time.perf_counter() - t0
    view = engine.render(face, Camera.orbit(info["yaw"], info["pitch"]), None, ("rgb",), jitter=False)["rgb"]
    return {
        "model": engine.model_id,
        "precision": engine.precision,
        "photo": photo,
        "seconds": round(seconds, 1),
        "stages_s": stages,
        "steps": info["steps"],
        "losses": info["losses"],
        "psnr_input_view": round(image_psnr(view, info["aligned"]), 2),
        "yaw": round(info["yaw"], 1),
        "pitch": round(info["pitch"], 1),
        "peak_rss_mb": _peak_rss_mb(),
    }


def _chamfer(a, b, sample: int = 20000) -> float:
    """Symmetric mean nearest-neighbour distance between two point sets (subsampled), in box units."""
    import numpy as np
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(0)
    a = a[rng.choice(len(a), min(sample, len(a)), replace=False)]
    b = b[rng.choice(len(b), min(sample, len(b)), replace=False)]
    return float((cKDTree(b).query(a)[0].mean() + cKDTree(a).query(b)[0].mean()) / 2)


def mesh_run(
    model: str = "default",
    reference: bool = False,
    level_percentile: float = 90.0,
    seed: int = 0,
    resolution: int = 256,
    texture_size: int = 2048,
    out: str | None = None,
) -> dict:
    """One `Engine.mesh` at the given sizes in this process: seconds, stages and peak resident memory (run it in
    a fresh process, as `bench_mesh_large` does, so the peak is the mesh's own). `reference`: the bake of
    `mesh.bake.project_views_reference` (all points at once, renders at the model's output, raster 4x that).
    Untrained weights (`init:...`) render a half-transparent fog: their surface is the level at
    `level_percentile` of their density on a trimmed 64^3 grid (90: a surface spanning the box, more than a
    head's). `out`: the mesh's arrays saved there (npz) for comparison."""
    import numpy as np

    from ..mesh import bake, grid

    engine = Engine.load(model)
    face = engine.generate(seed=seed, truncation=0.7)
    options = {}
    if model.startswith("init:"):
        normalised, _ = engine._synthesise(face.ws)
        field = engine.generator.field(normalised, face.appearance)
        with torch.no_grad():
            values = grid.trim_box(grid.dense_grid(lambda p: field.density(p[None])[0, :, 0].float(), 64))
        options["level"] = float(np.percentile(values, level_percentile))
    if reference:  # this process only: the bake as first written
        size = engine.cfg.image_resolution
        bake.project_views = lambda *a, **k: bake.project_views_reference(*a[:4], size, *a[5:], **k)
    before = _peak_rss_mb()
    cpu0 = resource.getrusage(resource.RUSAGE_SELF)
    t0 = time.perf_counter()
    mesh = engine.mesh(face, resolution, texture_size, **options)
    seconds = time.perf_counter() - t0
    cpu1 = resource.getrusage(resource.RUSAGE_SELF)
    if out:
        np.savez(out, vertices=mesh.vertices, faces=mesh.faces, texture=mesh.texture, label_texture=mesh.label_texture)
    return {
        "model": engine.model_id,
        "path": "reference" if reference else "chunked",
        "seconds": round(seconds, 2),
        # CPU time of this process (the unwrapper's not counted): on a shared machine steadier than the wall clock
        "cpu_seconds": round(cpu1.ru_utime + cpu1.ru_stime - cpu0.ru_utime - cpu0.ru_stime, 2),
        "stages": mesh.stats["seconds"],
        "level": mesh.stats["level"],
        "faces": mesh.stats["faces"],
        "uv_coverage": round(mesh.stats["uv_coverage"], 4),
        "peak_rss_mb": round(_peak_rss_mb()),
        "rss_before_mesh_mb": round(before),
        "unwrapper_peak_rss_mb": round(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024.0),
    }


def bench_template(model: str = "default", seed: int = 0, precision: str = "auto") -> dict:
    """The template head at the defaults (`Engine.mesh(topology="template")`: fit, sculpt, 2048² bake) for one
    face, in a fresh process so that its peak memory is its own: seconds per stage and the peak resident size."""
    import json
    import subprocess
    import sys

    code = (
        "import json, resource, sys, time; from nfe_engine.engine import Engine; "
        "a = json.loads(sys.argv[1]); e = Engine.load(a['model'], precision=a['precision']); "
        "f = e.generate(seed=a['seed']); t = time.perf_counter(); m = e.mesh(f, topology='template'); "
        "print(json.dumps({'seconds': round(time.perf_counter() - t, 2), 'stages': m.stats['seconds'], "
        "'fit': m.stats['fit']['seconds'], 'chamfer_face': m.stats['fit']['chamfer_face'], "
        "'peak_memory_gb': resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20}))"
    )
    args = json.dumps({"model": model, "seed": seed, "precision": precision})
    proc = subprocess.run([sys.executable, "-c", code, args], capture_output=True, text=True, check=False)
    if proc.returncode:
        raise NFEError(f"template benchmark of {model} failed: {proc.stderr.strip()[-400:]}")
    return {"model": model, "seed": seed, **json.loads(proc.stdout.strip().splitlines()[-1])}


def bench_mesh_large(
    models: tuple[str, ...] = ("default", "init:nfe_ffhq64"), resolution: int = 256, texture_size: int = 2048
) -> dict:
    """`mesh_run` for each model, the reference bake and the chunked one each in its own process (so each
    peak is its own), with the chunked mesh against the reference's: vertices and faces equal, texture PSNR
    (over [0, 1]) and maximum difference, label texels equal."""
    import json
    import subprocess
    import sys
    import tempfile

    import numpy as np

    code = (
        "import json, sys; from nfe_engine.evaluation.bench import mesh_run; "
        "print(json.dumps(mesh_run(**json.loads(sys.argv[1]))))"
    )
    report = {}
    with tempfile.TemporaryDirectory() as folder:
        for model in models:
            runs, meshes = {}, {}
            for reference in (True, False):
                path = f"{folder}/{len(report)}_{int(reference)}.npz"
                kwargs = dict(
                    model=model, reference=reference, resolution=resolution, texture_size=texture_size, out=path
                )
                proc = subprocess.run(
                    [sys.executable, "-c", code, json.dumps(kwargs)], capture_output=True, text=True, check=False
                )
                if proc.returncode:
                    raise NFEError(f"mesh benchmark of {model} failed: {proc.stderr.strip()[-400:]}")
                run = json.loads(proc.stdout.strip().splitlines()[-1])
                runs[run["path"]] = run
                meshes[run["path"]] = np.load(path)
            a, b = meshes["chunked"], meshes["reference"]
            same = a["vertices"].shape == b["vertices"].shape and bool(
                (a["vertices"] == b["vertices"]).all() and (a["faces"] == b["faces"]).all()
            )
            diff = np.abs(a["texture"] - b["texture"]) if same else None
            report[model] = {
                **runs,
                "same_vertices_and_faces": same,
                "texture_psnr_db": psnr(torch.from_numpy(a["texture"]), torch.from_numpy(b["texture"]), 1.0)
                if same
                else None,
                "texture_max_difference": float(diff.max()) if same else None,
                "label_texels_equal": float((a["label_texture"] == b["label_texture"]).mean()) if same else None,
                "speedup": round(runs["reference"]["seconds"] / runs["chunked"]["seconds"], 2),
            }
    return report


# `bench_large`'s parts and the issue-24 targets each checks (2 cores, quiet machine): the render's fast frame
# against the reference's in the same run (fast / reference), the edit's 100 steps and the inversion at the
# defaults in minutes, the mesh at the defaults in seconds and GB of peak memory.
LARGE_PARTS = ("render", "edit", "invert", "mesh")
LARGE_TARGETS = {
    "render_full_x_reference": 0.2,
    "render_cached_x_reference": 0.15,
    "edit_100_steps_min": 3.0,
    "invert_default_steps_min": 10.0,
    "mesh_seconds": 60.0,
    "mesh_peak_gb": 3.0,
}


def machine_info(device: str = "cpu") -> dict:
    """The machine a benchmark ran on: CPU model and count, torch's threads, native bf16, load averages."""
    import os
    import platform

    cpu = platform.processor()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), cpu)
    except OSError:
        pass
    return {
        "cpu": cpu,
        "cpu_count": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "native_bf16": resolve_precision("auto", device) == "bf16",
        "torch": torch.__version__,
        "device": device,
        "load_average": [round(x, 2) for x in os.getloadavg()] if hasattr(os, "getloadavg") else None,
    }


def bench_large(
    model: str = "init:nfe_ffhq64",
    render_preset: str = "ffhq512",
    parts: tuple[str, ...] = LARGE_PARTS,
    steps: int = 2,
    repeats: int = 1,
    precision: str = "auto",
    device: str = "cpu",
    resolution: int = 256,
    texture_size: int = 2048,
) -> dict:
    """Issue 24's figures for a large configuration in one run, each fast path beside its reference: `render`
    (`bench_render` of `render_preset`'s random weights, the fast frame in fp32 and, where the CPU has native
    bf16, in bf16, as a share of the reference's), `edit` (`bench_edit_paths` of `model`, `steps` steps a
    path, extrapolated to 100 steps), `invert` (`bench_invert_paths`, extrapolated to each path's most
    steps), `mesh` (`bench_mesh_large` of `model` at `resolution` / `texture_size`: seconds and peak memory of
    the reference and the chunked bake, each in its own process). Each target of `LARGE_TARGETS` is given with
    the measured figure and whether it is met (the targets are for a quiet machine: see `machine`)."""
    unknown = [p for p in parts if p not in LARGE_PARTS]
    if unknown or not parts:
        raise NFEError(f"unknown parts {unknown or list(parts)}; known: {', '.join(LARGE_PARTS)}")
    machine = machine_info(device)
    report: dict = {"benchmark": "large", "model": model, "render_preset": render_preset, "steps": steps}
    report["machine"] = machine
    targets: dict[str, dict] = {}

    def target(name: str, value: float, **extra) -> None:
        targets[name] = {"measured": value, "target": LARGE_TARGETS[name], "met": value <= LARGE_TARGETS[name], **extra}

    t_all = time.perf_counter()
    if "render" in parts:
        t0 = time.perf_counter()
        render = bench_render(render_preset, repeats=repeats, device=device, bf16=machine["native_bf16"])
        fast = "fast_bf16_sparse" if machine["native_bf16"] else "fast_fp32_sparse"
        render["x_reference"] = {
            variant: {frame: round(1.0 / render[f"speedup_{frame}_{variant}"], 3) for frame in ("full", "cached")}
            for variant in ("fast_fp32", "fast_fp32_sparse", "fast_bf16", "fast_bf16_sparse")
            if f"speedup_full_{variant}" in render
        }
        render["seconds"] = round(time.perf_counter() - t0, 1)
        report["render"] = render
        for frame in ("full", "cached"):
            target(f"render_{frame}_x_reference", render["x_reference"][fast][frame], path=fast)
    if "edit" in parts:
        t0 = time.perf_counter()
        edit = bench_edit_paths(model, steps=steps, precision=precision, paths=("reference", "default"))
        edit["seconds"] = round(time.perf_counter() - t0, 1)
        report["edit"] = edit
        target("edit_100_steps_min", edit["paths"]["default"]["100_steps_min"], path="default")
    if "invert" in parts:
        t0 = time.perf_counter()
        invert = bench_invert_paths(model, steps=steps, precision=precision)
        invert["seconds"] = round(time.perf_counter() - t0, 1)
        report["invert"] = invert
        target("invert_default_steps_min", invert["paths"]["default"]["all_steps_min"], path="default")
    if "mesh" in parts:
        t0 = time.perf_counter()
        mesh = bench_mesh_large((model,), resolution=resolution, texture_size=texture_size)[model]
        mesh["resolution"], mesh["texture_size"] = resolution, texture_size
        mesh["seconds"] = round(time.perf_counter() - t0, 1)
        report["mesh"] = mesh
        target("mesh_seconds", mesh["chunked"]["seconds"], path="chunked")
        target("mesh_peak_gb", round(mesh["chunked"]["peak_rss_mb"] / 1024, 2), path="chunked")
    report["targets"] = targets
    report["seconds"] = round(time.perf_counter() - t_all, 1)
    machine["load_average_end"] = machine_info(device)["load_average"]
    return report
