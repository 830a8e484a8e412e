"""Benchmarks (`nfe bench ...`): seconds per frame, fast paths against their references, in one run.

Timings on shared machines are noisy; the report gives medians and the fast/reference ratio measured
in the same process, which is the figure to compare across machines.
"""

from __future__ import annotations

import resource
import statistics
import time

import torch

from .camera import Camera
from .engine import Engine


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _timed(fn, repeats: int) -> tuple[float, object]:
    times, result = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), result


def bench_render(preset_name: str, repeats: int = 3, device: str = "cpu", reference: bool = True) -> dict:
    """Full frame (synthesis + neural rendering + super-resolution) and cached-plane frame at the preset's
    output size, with the stage breakdown, for the fast path and (optionally) the reference path."""
    engine = Engine.load(f"init:{preset_name}", device=device)
    g = engine.generator
    face = engine.generate(seed=0)
    cam = Camera.orbit(20.0, 5.0)
    c2w = torch.from_numpy(cam.cam2world).to(engine.device)[None]
    K = torch.from_numpy(cam.intrinsics).to(engine.device)[None]
    ws = face.ws.to(engine.device)

    def stages(ref: bool) -> dict:
        with torch.no_grad():
            t_syn, (normalised, stats) = _timed(lambda: g.normalised_planes(ws, reference=ref), repeats)
            field = g.field(normalised, stats, reference=ref)
            t_ren, out = _timed(lambda: g.render_field(field, c2w, K, generator=torch.Generator().manual_seed(0)), repeats)
            t_sr, _ = _timed(lambda: g.superresolve(out["feature_image"], ws, reference=ref), repeats)
            t_field = _timed(lambda: g.field(normalised, stats, reference=ref), repeats)[0]
        cached = t_field + t_ren + t_sr
        return {"synthesis_s": t_syn, "render_s": t_ren, "superresolution_s": t_sr,
                "cached_frame_s": cached, "full_frame_s": t_syn + cached}

    report = {"benchmark": "render", "preset": preset_name, "device": str(engine.device),
              "threads": torch.get_num_threads(), "output_size": g.cfg.image_resolution,
              "neural_rendering_resolution": g.cfg.rendering.neural_rendering_resolution,
              "samples_per_ray": g.cfg.rendering.depth_resolution + g.cfg.rendering.depth_resolution_importance,
              "repeats": repeats}
    stages(False)  # warm-up: allocator, oneDNN kernels
    report["fast"] = stages(False)
    report["fast"]["frames_per_s_cached"] = 1.0 / report["fast"]["cached_frame_s"]
    if reference:
        report["reference"] = stages(True)
        report["speedup_full"] = report["reference"]["full_frame_s"] / report["fast"]["full_frame_s"]
        report["speedup_cached"] = report["reference"]["cached_frame_s"] / report["fast"]["cached_frame_s"]
    report["peak_rss_mb"] = _peak_rss_mb()
    return report
