"""Labelled image sets drawn from the synthetic world (for Theta and for evaluation).

A set is defined by its first seed, its size and its image size: view i is head s = `first_seed + i`,
a camera with yaw uniform in +-`yaw_range` degrees and pitch N(0, 8 deg) clipped to +-20, and optional
parts switched on with fixed probabilities so that rare labels (earrings, necklaces, hats, glasses,
open mouths) are well represented. The choices of view i are drawn from a generator seeded by s alone,
so a set can be rendered in parts (by several processes) and give the same images.
"""

from __future__ import annotations

import numpy as np

from ..camera import Camera
from .params import HeadParams
from .world import SyntheticWorld

RARE_PARTS = (
    ("add_glasses", 0.3),
    ("add_earrings", 0.25),
    ("add_necklace", 0.25),
    ("add_hat", 0.15),
    ("open_mouth", 0.25),
)
TRAIN_FIRST_SEED = 1_000_000
HELD_OUT_FIRST_SEED = 900_000


def sample_views(first_seed: int, count: int, yaw_range: float = 45.0) -> list[tuple[HeadParams, Camera]]:
    views = []
    for i in range(count):
        rng = np.random.default_rng([first_seed + i, 7])
        edits = tuple(name for name, p in RARE_PARTS if rng.random() < p)
        params = SyntheticWorld.params(seed=first_seed + i, edits=edits)
        yaw = float(rng.uniform(-yaw_range, yaw_range))
        pitch = float(np.clip(rng.normal(0.0, 8.0), -20.0, 20.0))
        views.append((params, Camera.orbit(yaw, pitch)))
    return views


def render_views(world: SyntheticWorld, views, size: int, batch: int = 8) -> dict[str, np.ndarray]:
    """rgb (N, H, W, 3) uint8, labels (N, H, W) uint8, depth (N, H, W) float32, opacity (N, H, W) float32."""
    parts = []
    for i in range(0, len(views), batch):
        chunk = views[i : i + batch]
        parts.append(world.render([p for p, _ in chunk], [c for _, c in chunk], size))
    out = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    out["rgb"] = np.round(out["rgb"] * 255).astype(np.uint8)
    return out
