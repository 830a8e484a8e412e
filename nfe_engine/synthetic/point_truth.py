"""The synthetic world's 3-D truth at points: what a tri-plane field is taught directly, with no rendering.

Per head: points on its visible surfaces (position, colour as the world shades it, label, normal),
points near them and points anywhere in the box, each with its signed distance to the inside's boundary.
Points anywhere in the box are drawn fresh at every step (`box_points`): a coarse grid of cell states
(free, inside, or a band near a surface) answers those away from the surfaces, and those that fall in the
band take a point of the head's band pool instead, whose signed distance was measured. Without the pool
the band (up to ~0.06 from every surface) was never taught, and a field fogged it; a pool alone, reused
at every step, is learnt point by point and fogs the space between.

Inside is libigl's fast winding number > 0.5 over Anny's head and the parts that are closed, and a
shell of `SHELL` units around the parts that are open (hair sheets, cloth, earrings, an eye piece),
measured with libigl's AABB tree. libigl because it does both queries robustly on meshes that are
not closed (Anny's head is open at the neck) and fast: a head's ~60 k queries take about 0.2 s.

Heads are cached in chunks (.npz, as the view sets are); a chunk written with other settings, or
that cannot be read, is rebuilt with a message.
"""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing
import os
import zipfile
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from ..formats.image_io import atomic_path

VERSION = 3  # of the sampling below; a cache of another version is rebuilt
SHELL = 0.004  # half thickness, in engine units, of the inside given to open parts
VISIBLE_OFFSET = 0.006  # a surface point is visible if a step this long to one side of it is free
BOX = 0.5  # the field's box is [-BOX, BOX]^3 (box_warp 1)
CHUNK_HEADS = 100
FREE, INSIDE, BAND = 0, 1, 2  # grid cell states


@dataclass(frozen=True)
class PointSet:
    """Which heads and how many points of each: head h is world seed `first_seed + h`."""

    first_seed: int
    heads: int
    surface: int = 8192  # visible surface points per head
    near: int = 8192  # points near the surface, with their signed distance
    grid: int = 32  # cells per side of the free / inside / band grid
    band: int = 16384  # points uniform in the band cells, with their signed distance
    near_sigma: tuple[float, ...] = (0.003, 0.01, 0.03)  # spreads of the near points, in equal shares

    def bytes_per_head(self) -> int:
        """What one head takes in the cache and in memory."""
        return self.surface * (6 + 3 + 1 + 3) + (self.near + self.band) * (6 + 2) + self.grid**3

    def key(self) -> str:
        s = asdict(self)
        return (
            f"v{VERSION}_"
            + "_".join(f"{k}{s[k]}" for k in ("surface", "near", "grid", "band"))
            + "_"
            + "-".join(f"{x:g}" for x in self.near_sigma)
        )


class Inside:
    """Occupancy of one scene at points: winding number over the closed parts, shells around the open ones."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, part_faces: tuple[int, ...]):
        import igl

        self._igl = igl
        v = np.ascontiguousarray(vertices, dtype=np.float64)
        bounds = np.cumsum((0, *part_faces))
        solid, shell = [], []
        for i, (a, b) in enumerate(zip(bounds[:-1], bounds[1:])):
            f = np.ascontiguousarray(faces[a:b], dtype=np.int64)
            # Anny's head is open only at the neck cut: its winding number still holds
            (solid if i == 0 or _closed(f) else shell).append(f)
        self.v = v
        self.solid = np.ascontiguousarray(np.concatenate(solid)) if solid else np.zeros((0, 3), np.int64)
        self.shell = np.ascontiguousarray(np.concatenate(shell)) if shell else None
        self.solid_tree = igl.AABB()
        self.solid_tree.init(v, self.solid)
        if self.shell is not None:  # one tree over every open part: a point is in a shell if near any
            self.tree = igl.AABB()
            self.tree.init(v, self.shell)
            used = v[np.unique(self.shell)]
            self.lo, self.hi = used.min(0) - SHELL, used.max(0) + SHELL

    def __call__(self, points: np.ndarray, shells: bool = True) -> np.ndarray:
        """points (N, 3) -> inside (N,) bool; `shells=False` asks the closed parts alone."""
        q = np.ascontiguousarray(points, dtype=np.float64)
        inside = self._igl.fast_winding_number(self.v, self.solid, q) > 0.5
        if shells and self.shell is not None:
            ask = np.flatnonzero(~inside & (q >= self.lo).all(1) & (q <= self.hi).all(1))
            if len(ask):
                d2 = self.tree.squared_distance(self.v, self.shell, q[ask])[0]
                inside[ask[d2 < SHELL**2]] = True
        return inside

    def signed_distance(self, points: np.ndarray) -> np.ndarray:
        """points (N, 3) -> (N,) distance to the inside's boundary, negative inside: the closed parts' surface
        (signed by the winding number) united with the shells around the open parts."""
        q = np.ascontiguousarray(points, dtype=np.float64)
        inside = self._igl.fast_winding_number(self.v, self.solid, q) > 0.5
        distance = np.sqrt(self.solid_tree.squared_distance(self.v, self.solid, q)[0])
        sdf = np.where(inside, -distance, distance)
        if self.shell is not None:
            sdf = np.minimum(sdf, np.sqrt(self.tree.squared_distance(self.v, self.shell, q)[0]) - SHELL)
        return sdf


def _closed(faces: np.ndarray) -> bool:
    """Every edge shared by exactly two triangles."""
    edges = np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    return bool((counts == 2).all())


def _surface_samples(scene, count: int, rng: np.random.Generator):
    """Area-weighted points on the scene's triangles -> (triangle index (N,), barycentrics (N, 3))."""
    v, f = scene.vertices.numpy().astype(np.float64), scene.faces.numpy()
    area = 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)
    tri = rng.choice(len(f), size=count, p=area / area.sum())
    r1, r2 = np.sqrt(rng.random(count)), rng.random(count)
    return tri, np.stack([1 - r1, r1 * (1 - r2), r1 * r2], axis=1)


def head_truth(scene, ps: PointSet, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """One head's truth: surface_pos (S, 3), surface_rgb (S, 3) in [0, 1], surface_label (S,),
    surface_normal (S, 3), near_pos (N, 3) and near_sdf (N,), grid (G, G, G) of FREE / INSIDE / BAND,
    band_pos (P, 3) and band_sdf (P,) (`Inside.signed_distance`: negative inside)."""
    import torch

    from .world import shade

    inside = Inside(scene.vertices.numpy(), scene.faces.numpy(), scene.part_faces)
    v, f = scene.vertices.numpy().astype(np.float64), scene.faces.numpy()
    vn = scene.normals.numpy().astype(np.float64)

    # visible surface points: more are drawn than kept, hidden ones (inside another part) are dropped
    tri, bary = _surface_samples(scene, ps.surface * 2, rng)
    pos = np.einsum("nk,nkd->nd", bary, v[f[tri]])
    normal = np.einsum("nk,nkd->nd", bary, vn[f[tri]])
    normal /= np.linalg.norm(normal, axis=1, keepdims=True).clip(1e-9)
    free_out = ~inside(pos + VISIBLE_OFFSET * normal)
    free_in = ~inside(pos - VISIBLE_OFFSET * normal)
    keep = np.flatnonzero(free_out | free_in)[: ps.surface]
    if len(keep) < ps.surface:  # a head is mostly visible: top up with repeats rather than fail
        keep = np.resize(keep, ps.surface)
    tri, pos, normal = tri[keep], pos[keep], normal[keep]
    normal = np.where((free_out[keep] | ~free_in[keep])[:, None], normal, -normal)  # towards the free side
    t = torch.from_numpy(tri)
    rgb = shade(
        scene, t, torch.ones(len(t), dtype=torch.bool), torch.from_numpy(normal).float(), torch.from_numpy(pos).float()
    ).numpy()

    # near points: the surface jittered at a few spreads
    sig = np.repeat(np.asarray(ps.near_sigma), -(-ps.near // len(ps.near_sigma)))[: ps.near]
    base = pos[rng.integers(0, len(pos), ps.near)]
    near = base + rng.normal(size=(ps.near, 3)) * sig[:, None]
    near_sdf = inside.signed_distance(near)

    # grid: cell centres' occupancy; cells whose neighbourhood mixes both, or holds a surface, are a band
    g = ps.grid
    centres = (np.arange(g) + 0.5) / g * 2 * BOX - BOX
    cc = np.stack(np.meshgrid(centres, centres, centres, indexing="ij"), axis=-1).reshape(-1, 3)
    occ = inside(cc, shells=False).reshape(g, g, g)  # a cell a shell reaches holds surface: in the band anyway
    dense_tri, dense_bary = _surface_samples(scene, 40 * g * g, rng)
    dense = np.einsum("nk,nkd->nd", dense_bary, v[f[dense_tri]])
    cells = np.clip(((dense + BOX) / (2 * BOX) * g).astype(int), 0, g - 1)
    touched = np.zeros((g, g, g), bool)
    touched[cells[:, 0], cells[:, 1], cells[:, 2]] = True
    any_in, all_in = _dilate(occ, np.maximum), ~_dilate(~occ, np.maximum)
    band = _dilate(touched, np.maximum) | (any_in & ~all_in)
    grid = np.where(band, BAND, np.where(occ, INSIDE, FREE)).astype(np.uint8)

    # the band pool: uniform in the band's cells
    band_cells = np.argwhere(band)[rng.integers(0, int(band.sum()), ps.band)]
    band_pos = (band_cells + rng.random((ps.band, 3))) / g * 2 * BOX - BOX
    return {
        "surface_pos": pos.astype(np.float16),
        "surface_rgb": np.round(rgb * 255).astype(np.uint8),
        "surface_label": scene.labels.numpy()[tri].astype(np.uint8),
        "surface_normal": np.round(normal * 127).astype(np.int8),
        "near_pos": near.astype(np.float16),
        "near_sdf": near_sdf.astype(np.float16),
        "grid": grid,
        "band_pos": band_pos.astype(np.float16),
        "band_sdf": inside.signed_distance(band_pos).astype(np.float16),
    }


def _dilate(a: np.ndarray, op) -> np.ndarray:
    """3x3x3 neighbourhood reduction of a boolean grid (edges padded with the edge)."""
    p = np.pad(a, 1, mode="edge")
    out = a.copy()
    n = a.shape[0]
    for dx in range(3):
        for dy in range(3):
            for dz in range(3):
                out = op(out, p[dx : dx + n, dy : dy + n, dz : dz + n])
    return out


def _chunk_path(ps: PointSet, cache: Path, start: int, count: int) -> Path:
    return cache / f"points_{ps.first_seed + start}_{count}_{ps.key()}.npz"


def _one_thread() -> None:
    """A pool worker's start: one thread each, the pool is the parallelism."""
    os.environ["OMP_NUM_THREADS"] = "1"
    import torch

    torch.set_num_threads(1)


def _build_chunk(args) -> str:
    ps, start, count, path = args
    from .world import SyntheticWorld

    world = SyntheticWorld()
    heads = []
    for h in range(start, start + count):
        seed = ps.first_seed + h
        scene = world.scenes([SyntheticWorld.params(seed=seed)])[0]
        heads.append(head_truth(scene, ps, np.random.default_rng([seed, 23])))
    with atomic_path(path) as tmp:
        np.savez(
            tmp,
            seeds=np.arange(ps.first_seed + start, ps.first_seed + start + count),
            **{k: np.stack([h[k] for h in heads]) for k in heads[0]},
        )
    return str(path)


def _readable(path: Path, count: int) -> bool:
    try:
        with np.load(path) as z:
            return len(z["seeds"]) == count and z["band_sdf"].shape[0] == count
    except (OSError, ValueError, KeyError, zipfile.BadZipFile, EOFError):
        return False


def build_point_set(
    ps: PointSet, cache: str | os.PathLike, budget_gb: float, workers: int = 2, log=None
) -> dict[str, np.ndarray]:
    """Every head's truth as arrays shaped (heads, ...), building the chunks that are missing or unreadable
    in `workers` processes. Refuses (ValueError) before any work if the set would exceed `budget_gb`."""
    from ..errors import NFEError

    need = ps.heads * ps.bytes_per_head() / 1e9
    if need > budget_gb:
        raise NFEError(
            f"the 3-D truth of {ps.heads} heads needs {need:.1f} GB of cache, over the budget of {budget_gb:g} GB; "
            "raise --point-cache-gb or lower --heads"
        )
    cache = Path(cache)
    cache.mkdir(parents=True, exist_ok=True)
    jobs = []
    for start in range(0, ps.heads, CHUNK_HEADS):
        count = min(CHUNK_HEADS, ps.heads - start)
        jobs.append((ps, start, count, _chunk_path(ps, cache, start, count)))
    todo = []
    for job in jobs:
        path = job[3]
        stale = sorted(cache.glob(f"points_{ps.first_seed + job[1]}_{job[2]}_*.npz"))
        for old in stale:
            if old != path:
                if log:
                    log(f"{old.name}: written with other settings; rebuilding it as {path.name}")
                old.unlink()
        if path.exists() and not _readable(path, job[2]):
            if log:
                log(f"{path.name}: cannot be read (cut or corrupt); rebuilding it")
            path.unlink()
        if not path.exists():
            todo.append(job)
    if todo:
        if log:
            log(f"3-D truth: building {len(todo)} chunks of {CHUNK_HEADS} heads in {cache} ({need:.2f} GB in all)")
        if workers <= 1:
            done = map(_build_chunk, todo)
        else:
            ctx = multiprocessing.get_context("spawn")
            pool = cf.ProcessPoolExecutor(min(workers, len(todo)), mp_context=ctx, initializer=_one_thread)
            done = pool.map(_build_chunk, todo)
        for i, path in enumerate(done, 1):
            if log:
                log(f"built {Path(path).name} ({i}/{len(todo)})")
        if workers > 1:
            pool.shutdown()
    parts = [np.load(j[3]) for j in jobs]
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0].files}


def box_points(truth: dict[str, np.ndarray], heads: np.ndarray, count: int, rng: np.random.Generator):
    """Fresh points uniform in the box for `heads` (B,) -> points (B, count, 3) float32 and their signed
    distance (B, count): -1 or 1 in the grid's inside or free cells (far from every surface), measured for
    those in the band (each replaced by a random point of its head's band pool, so the band keeps its share)."""
    g = truth["grid"].shape[1]
    pts = rng.uniform(-BOX, BOX, size=(len(heads), count, 3)).astype(np.float32)
    cell = np.clip(((pts + BOX) / (2 * BOX) * g).astype(int), 0, g - 1)
    state = truth["grid"][heads[:, None], cell[..., 0], cell[..., 1], cell[..., 2]]
    sdf = np.where(state == INSIDE, -1.0, 1.0).astype(np.float32)
    b, i = np.nonzero(state == BAND)
    pick = rng.integers(0, truth["band_pos"].shape[1], len(b))
    pts[b, i] = truth["band_pos"][heads[b], pick]
    sdf[b, i] = truth["band_sdf"][heads[b], pick]
    return pts, sdf
