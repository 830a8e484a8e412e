"""Multi-view training and evaluation data for the base generator, rendered from the synthetic world.

Head h of a set is seed `first_seed + h` exactly as the world defines it (no extra parts), so its
latent is the generator's latent for that seed. Each head is seen from `views` cameras drawn from a
generator seeded by the seed alone: yaw uniform in +-`yaw_range`, pitch N(0, 8 deg) clipped to +-20.
Sets are rendered in chunks of heads, each cached as one .npz (rgb uint8, depth float16, opacity
uint8, camera labels float32), by worker processes with one thread each.
"""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing
import os
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ..camera import Camera
from ..formats.image_io import atomic_path

CHUNK_HEADS = 100


@dataclass(frozen=True)
class ViewSet:
    first_seed: int
    heads: int
    views: int
    size: int
    yaw_range: float = 40.0

    def cameras(self, seed: int) -> list[Camera]:
        rng = np.random.default_rng([seed, 11])
        yaws = rng.uniform(-self.yaw_range, self.yaw_range, self.views)
        pitches = np.clip(rng.normal(0.0, 8.0, self.views), -20.0, 20.0)
        return [Camera.orbit(float(y), float(p)) for y, p in zip(yaws, pitches)]


def _head_views(world, vs: ViewSet, seed: int, views: list[int] | None = None) -> dict[str, np.ndarray]:
    """The world's renders of head `seed` from its cameras `views` (all by default), stored as the cache
    stores them: rgb (V, S, S, 3) and opacity (V, S, S) uint8, depth (V, S, S) float16, labels (V, S, S),
    cameras (V, 25)."""
    from ..synthetic.world import SyntheticWorld

    cams = vs.cameras(seed)
    cams = cams if views is None else [cams[v] for v in views]
    r = world.render([SyntheticWorld.params(seed=seed)] * len(cams), cams, vs.size)
    return {
        "rgb": np.round(r["rgb"] * 255).astype(np.uint8),
        "depth": r["depth"].astype(np.float16),
        "opacity": np.round(r["opacity"] * 255).astype(np.uint8),
        "labels": r["labels"],
        "cameras": np.stack([c.label() for c in cams]).astype(np.float32),
    }


class LiveViews:
    """A view set rendered when asked instead of cached: the world renders a head in tens of milliseconds,
    less than a training step's tenth, and a run then starts at once and can draw many views of each head."""

    def __init__(self, vs: ViewSet):
        from ..synthetic.world import SyntheticWorld

        self.vs, self.world = vs, SyntheticWorld()

    def views(self, heads: np.ndarray, views: np.ndarray) -> dict[str, np.ndarray]:
        """View `views[i]` of head `heads[i]` (indices into the set) as a view set of one view per head:
        arrays shaped (B, 1, ...) and seeds (B,), for `view_targets(..., np.arange(B), ...)`."""
        seeds = self.vs.first_seed + np.asarray(heads)
        rows = [_head_views(self.world, self.vs, int(s), [int(v)]) for s, v in zip(seeds, views)]
        return {"seeds": seeds, **{k: np.stack([r[k] for r in rows]) for k in rows[0]}}

    def cameras(self, heads: np.ndarray, views: np.ndarray) -> np.ndarray:
        """(B, 25) camera labels of those views, without rendering them."""
        return np.stack([self.vs.cameras(self.vs.first_seed + int(h))[int(v)].label() for h, v in zip(heads, views)])


def _render_chunk(args) -> str:
    vs, start, count, path = args
    torch.set_num_threads(1)  # one thread a chunk: the chunks are the parallelism
    from ..synthetic.world import SyntheticWorld

    world = SyntheticWorld()
    rows = [_head_views(world, vs, vs.first_seed + h) for h in range(start, start + count)]
    out = {k: [r[k] for r in rows] for k in rows[0]}
    with atomic_path(path) as tmp:
        np.savez(
            tmp,
            seeds=np.arange(vs.first_seed + start, vs.first_seed + start + count),
            **{k: np.stack(v) for k, v in out.items()},
        )
    return str(path)


def render_view_set(vs: ViewSet, cache: str | os.PathLike, workers: int = 2, log=None) -> dict[str, np.ndarray]:
    """All views of a set as arrays shaped (heads, views, ...); renders missing chunks in `workers` processes."""
    cache = Path(cache)
    cache.mkdir(parents=True, exist_ok=True)
    jobs = []
    for start in range(0, vs.heads, CHUNK_HEADS):
        count = min(CHUNK_HEADS, vs.heads - start)
        name = f"heads_{vs.first_seed + start}_{count}_v{vs.views}_s{vs.size}_y{vs.yaw_range:g}.npz"
        jobs.append((vs, start, count, cache / name))
    todo = [j for j in jobs if not j[3].exists()]
    if todo:
        threads = torch.get_num_threads()
        pool = None
        if workers > 1:
            pool = cf.ProcessPoolExecutor(min(workers, len(todo)), mp_context=multiprocessing.get_context("spawn"))
        try:  # in worker processes, or in this one (workers <= 1) with its thread count restored after
            for i, path in enumerate((pool.map if pool else map)(_render_chunk, todo), 1):
                if log:
                    log(f"rendered {Path(path).name} ({i}/{len(todo)})")
        finally:
            torch.set_num_threads(threads)
            if pool:
                pool.shutdown()
    parts = [np.load(j[3]) for j in jobs]
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0].files}


if (
    __name__ == "__main__"
):  # pragma: no cover - manual pre-rendering: python -m nfe_engine.training.view_sets FIRST HEADS VIEWS SIZE DIR
    a = sys.argv[1:]
    render_view_set(ViewSet(int(a[0]), int(a[1]), int(a[2]), int(a[3])), a[4], log=print)
