"""A tri-plane field taught at points against the synthetic world's 3-D truth, with no rendering.

Ψgeo's density and 15 labels come from the normalised planes, Ψapp's colour from the de-normalised
ones (`TriPlaneField` does both), so each term reaches the decoder the paper gives it:
  occupancy  cross-entropy (less the target's entropy: 0 when matched) of the opacity a ray sample of
             length δ would have there, α = 1 - exp(-softplus(σ - 1) δ) as the ray marcher computes it,
             against the opacity of `surface_density`, at points near the surface and anywhere in the box;
             at points more than FREE_BEYOND outside every surface, the opacity of a whole ray through such
             density (length L = ray_end - ray_start) against 0: a ray meets all of its samples' fog, so
             measured over one sample free space would be held ~100x too weakly;
  free_space the occupancy term at the points more than FREE_BEYOND outside alone (fog away from the head,
             which the renders teach only where a view's silhouette ends);
  colour     L1 of Ψapp's RGB (colour features 0..2, in [0, 1]) to the world's shaded colour;
  labels     cross-entropy of Ψgeo's logits to the surface's label;
colour and labels at visible surface points moved inside by up to `SHELL` along the normal (where a
ray's weight falls), rare labels drawn more often (eyes and brows are small).
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from ..labels import NUM_LABELS
from ..model.generator import TriPlaneField
from ..synthetic.point_truth import SHELL, box_points

# The density the occupancy term teaches near a surface: sigmoid(-(sdf + SURFACE_DEPTH) / SURFACE_WIDTH) / SURFACE_WIDTH
# of the signed distance. A step at the surface cannot be found by a coarse pass of 24 samples 0.044 apart: the
# world's own geometry rendered so (`tiny`, 20 held-out heads, 128², scripts/geometry_probe.py truth:step
# truth:taught) is 2.7 % of the depth range off, this profile 1.3 %, silhouette IoU 0.94 and 0.93.
SURFACE_WIDTH = 0.003
SURFACE_DEPTH = 0.004
# A point this far outside is free space, held to a whole ray's opacity: held to one sample's, the space just
# off the surface fogs (a run's median density 0.01-0.02 outside: 6.4, the target's 0.1).
FREE_BEYOND = 0.01


def point_batch(
    truth: dict[str, np.ndarray], heads: np.ndarray, counts: tuple[int, int, int], rng: np.random.Generator
) -> dict[str, torch.Tensor]:
    """Points of `heads` (B,) of a point set (`build_point_set`); counts = (surface, near, free) per head,
    the free points drawn anywhere in the box (`box_points`). Returns surface (B, S, 3), rgb (B, S, 3) in [0, 1],
    label (B, S) long, occupancy_points (B, N + F, 3) and their signed distance sdf (B, N + F)."""
    n_surface, n_near, n_free = counts
    surf_idx = np.stack([_balanced(truth["surface_label"][h], n_surface, rng) for h in heads])
    rows = heads[:, None]
    pos = truth["surface_pos"][rows, surf_idx].astype(np.float32)
    normal = truth["surface_normal"][rows, surf_idx].astype(np.float32) / 127
    pos = pos - normal * rng.uniform(0, SHELL, size=pos.shape[:2] + (1,)).astype(np.float32)
    near_idx = rng.integers(0, truth["near_pos"].shape[1], size=(len(heads), n_near))
    box, box_sdf = box_points(truth, heads, n_free, rng)
    occ_pts = np.concatenate([truth["near_pos"][rows, near_idx].astype(np.float32), box], axis=1)
    sdf = np.concatenate([truth["near_sdf"][rows, near_idx].astype(np.float32), box_sdf], axis=1)
    return {
        "surface": torch.from_numpy(pos),
        "rgb": torch.from_numpy(truth["surface_rgb"][rows, surf_idx].astype(np.float32) / 255),
        "label": torch.from_numpy(truth["surface_label"][rows, surf_idx].astype(np.int64)),
        "occupancy_points": torch.from_numpy(occ_pts),
        "sdf": torch.from_numpy(sdf),
    }


def _balanced(labels: np.ndarray, count: int, rng: np.random.Generator) -> np.ndarray:
    """Indices into one head's surface points, each label drawn in proportion to the square root of its share."""
    freq = np.bincount(labels, minlength=NUM_LABELS).astype(np.float64)
    weight = 1 / np.sqrt(freq[labels])
    return rng.choice(len(labels), size=count, p=weight / weight.sum())


def surface_density(sdf: torch.Tensor) -> torch.Tensor:
    """The density (per unit length) the occupancy term asks for at signed distance `sdf` (any shape)."""
    return torch.sigmoid(-(sdf + SURFACE_DEPTH) / SURFACE_WIDTH) / SURFACE_WIDTH


def truth_field(inside, density=surface_density):
    """The world's geometry as a field the renderer marches: points (N, M, 3) -> raw density (N, M, 1) whose
    softplus(x - 1) is `density` of `inside`'s signed distance (`point_truth.Inside`), and that density as
    the one feature. What a renderer can make of perfect geometry."""

    def field(points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        sdf = inside.signed_distance(points.reshape(-1, 3).numpy())
        d = density(torch.from_numpy(sdf).float().reshape(points.shape[:-1]))[..., None]
        return torch.where(d > 20, d + 1, torch.log(torch.expm1(d.clamp(min=1e-6))) + 1), d

    return field


def field_losses(
    field: TriPlaneField, batch: dict[str, torch.Tensor], delta: float, ray_length: float
) -> dict[str, torch.Tensor]:
    """The three point terms for the heads of `field` (batch from `point_batch`, on the field's device);
    `delta`: the ray-sample length the occupancy's opacity is measured over near the surface, `ray_length`
    the length it is measured over in free space."""
    n_surface = batch["surface"].shape[1]
    points = torch.cat([batch["surface"], batch["occupancy_points"]], dim=1)
    sigma, features = field(points)
    density = F.softplus(sigma[:, n_surface:, 0].float() - 1) * delta  # -log(1 - alpha)
    free = batch["sdf"] > FREE_BEYOND
    target = torch.where(free, 0.0, surface_density(batch["sdf"]) * delta)
    length = 1 + free * (ray_length / delta - 1)  # one sample, or a whole ray
    kl = _opacity_kl(density * length, target * length)
    colour = features[:, :n_surface, :3].float()
    logits = features[:, :n_surface, -NUM_LABELS:].float()
    return {
        "occupancy": kl.mean(),
        "free_space": (kl * free).sum() / free.sum().clamp(min=1),
        "colour": (colour - batch["rgb"]).abs().mean(),
        "labels": F.cross_entropy(logits.reshape(-1, NUM_LABELS), batch["label"].reshape(-1)),
    }


def _opacity_kl(optical: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Binary cross-entropy of opacity 1 - exp(-optical) against 1 - exp(-target), less the target's entropy."""

    def log_opacity(x):
        return torch.log(-torch.expm1(-x.clamp(min=1e-6)))

    t = -torch.expm1(-target)
    return t * (log_opacity(target) - log_opacity(optical)) + (1 - t) * (optical - target)


@torch.no_grad()
def point_metrics(field: TriPlaneField, batch: dict[str, torch.Tensor], delta: float) -> dict[str, float]:
    """How well a field holds the truth at points: occupancy accuracy (opacity > 0.5 over a sample of
    length `delta`), label accuracy and colour error at surface points."""
    n_surface = batch["surface"].shape[1]
    sigma, features = field(torch.cat([batch["surface"], batch["occupancy_points"]], dim=1))
    alpha = 1 - torch.exp(-F.softplus(sigma[:, n_surface:, 0].float() - 1) * delta)
    correct = (alpha > 0.5) == (batch["sdf"] < 0)
    labels = features[:, :n_surface, -NUM_LABELS:].argmax(-1)
    return {
        "occupancy_accuracy": float(correct.float().mean()),
        "label_accuracy": float((labels == batch["label"]).float().mean()),
        "colour_l1": float((features[:, :n_surface, :3] - batch["rgb"]).abs().mean()),
    }
