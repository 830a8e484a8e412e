"""Editing and inversion measured against the synthetic oracle (the figures of docs/editing.md).

Edits. For a held-out head s and an oracle edit (hair longer, glasses, nose, mouth, brows), the world
renders the head before and after the edit at the edit camera; the pixels whose true label changes to
or from one of the edit's labels (`PAINTED_LABELS`: the edit's own, and the lips for an opened mouth)
are painted onto the model's own mask of the face, and for an edit that grows or moves a part (nose,
brows) that part whole as the edited head has it (so the target is the model's mask with the oracle's
change, as a user paints it; the oracle's edit also moves parts nobody would paint, such as
hair strands and necklaces that hang on the moved mesh), and `Engine.edit` runs with that target. Measured:
- IoU of the edit's label between the edited face's mask and the target at the edit camera;
- IoU of that label between the edited face's mask and the oracle's edited head at cameras 30 deg to
  either side (multi-view consistency), beside the same IoU of the unedited face vs the unedited head
  (what the model's masks reach at all at those views);
- PSNR of the edited face's image vs the unedited one outside the region of interest (the changed
  pixels grown as the edit grows them).

Inversion. A held-out head rendered by the world at a known camera is inverted with `framed=True`
and that camera (the optimisation alone, no landmark error); PSNR of the inverted face's render vs the
world at the input camera and at cameras 30 deg to either side.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from ..camera import Camera
from ..editing.mask_edit import EditConfig, dilate_mask
from ..engine import Engine
from ..labels import NUM_LABELS, label_index
from ..synthetic.world import SyntheticWorld
from .model_eval import image_psnr

# edit name -> the label whose region the edit changes
EDIT_LABELS = {
    "hair_longer": "hair",
    "add_glasses": "glasses",
    "bigger_nose": "nose",
    "open_mouth": "mouth",
    "raise_brows": "brow",
}
# edit name -> the labels a user paints for it (an opened mouth also moves the lower lip)
PAINTED_LABELS = {**{edit: (label,) for edit, label in EDIT_LABELS.items()}, "open_mouth": ("mouth", "lip")}
# edits that grow or move a part: the oracle's change is the ring by which the part grew (or the
# crescents by which it moved), but a user paints the part whole where it should be and erases it
# where it should not, wherever the model's mask had it
WHOLE_PART_EDITS = {"bigger_nose": "nose", "raise_brows": "brow"}
FIRST_SEED = 900_100  # held out: the model trains on 1,000,000+, `nfe eval` uses 900,000..900,049


@dataclass
class EditCase:
    seed: int
    edit: str
    label: str
    source_rgb: np.ndarray  # (S, S, 3) the face at the edit camera before the edit
    source_mask: np.ndarray  # (S, S) its mask
    target: np.ndarray  # (S, S) that mask with the oracle's change painted in
    result_mask: np.ndarray  # (S, S) after the edit
    views: list[np.ndarray]  # rgb (S, S, 3) of the edited face at the edit camera and 30 deg to each side
    figures: dict


def _iou(a: np.ndarray, b: np.ndarray) -> float | None:
    """IoU of two bool masks; None where both are empty (no label to agree on: neither 0 nor 1)."""
    union = (a | b).sum()
    return float((a & b).sum() / union) if union else None


def _mean(values) -> float | None:
    """Mean of the defined values (None where there is none)."""
    defined = [v for v in values if v is not None]
    return float(np.mean(defined)) if defined else None


def _changed(before: np.ndarray, after: np.ndarray, edit: str) -> np.ndarray:
    """(S, S) bool: the pixels whose true label changes to or from one of the edit's painted labels."""
    labels = [label_index(name) for name in PAINTED_LABELS[edit]]
    return (before != after) & (np.isin(before, labels) | np.isin(after, labels))


def paint_target(model_mask: np.ndarray, before: np.ndarray, after: np.ndarray, edit: str) -> np.ndarray:
    """(S, S) labels: what a user paints for `edit` on the model's mask, given the world's true labels
    before and after it: the changed pixels; for an edit that grows or moves a part, that part whole as
    the edited head has it (painted where it is, erased where only the model's mask has it)."""
    painted = _changed(before, after, edit)
    if edit in WHOLE_PART_EDITS:
        label = label_index(WHOLE_PART_EDITS[edit])
        painted |= (after == label) | (model_mask == label)
    target = model_mask.copy()
    target[painted] = after[painted]
    return target


def fraction_grid_iou(target: np.ndarray, label: int, resolution: int) -> float | None:
    """The IoU of `label` against `target` (S, S) of a mask rendered at `resolution` x `resolution` rays that
    gives each ray its cell's label fractions exactly, once enlarged as the engine enlarges logits
    (bilinear): how far the ray grid alone blurs a painted shape. A reference, not a bound: logits are
    not fractions, and an optimised edit can set a boundary inside a cell. None where neither has the label."""
    onehot = F.one_hot(torch.from_numpy(target.astype(np.int64)), NUM_LABELS).permute(2, 0, 1)[None].float()
    cells = F.interpolate(onehot, size=(resolution, resolution), mode="area")
    drawn = F.interpolate(cells, size=target.shape, mode="bilinear", align_corners=False).argmax(1)[0].numpy()
    return _iou(drawn == label, target == label)


def _find_head(world: SyntheticWorld, edit: str, camera: Camera, size: int, start: int, min_pixels: int):
    """The first seed from `start` whose true mask at `camera` has at least `min_pixels` painted under `edit`:
    (seed, [params before, after], [true labels before, after])."""
    for seed in range(start, start + 200):
        heads = [world.params(seed), world.params(seed, edits=(edit,))]
        labels = world.render(heads, [camera, camera], size)["labels"]
        if _changed(labels[0], labels[1], edit).sum() >= min_pixels:
            return seed, heads, labels
    raise RuntimeError(f"no head from seed {start} changes under {edit}")


def evaluate_edits(
    engine: Engine,
    edits=tuple(EDIT_LABELS),
    heads_per_edit: int = 1,
    yaw: float = 15.0,
    away: float = 30.0,
    steps: int = 100,
    size: int = 128,
    min_pixels: int = 40,
    log=None,
    **options,
) -> tuple[dict, list[EditCase]]:
    """Returns (summary figures, the cases with their masks and views for the figure); options as
    `editing.EditConfig` (loss weights)."""
    world = SyntheticWorld()
    cam = Camera.orbit(yaw, 0.0)
    others = [Camera.orbit(yaw - away, 0.0), Camera.orbit(yaw + away, 0.0)]
    dilate = EditConfig().dilate
    cases = []
    for edit in edits:
        label = label_index(EDIT_LABELS[edit])
        seed, found = FIRST_SEED, 0
        while found < heads_per_edit:
            seed, heads, (true_before, true_after) = _find_head(world, edit, cam, size, seed, min_pixels)
            face = engine.generate(seed=seed, truncation=1.0)
            before = engine.render(face, cam, size, ("rgb", "labels"), jitter=False)
            target = paint_target(before["labels"], true_before, true_after, edit)
            changed = target != before["labels"]
            if not changed.any():  # the model's mask shows the change already
                seed += 1
                continue
            roi = dilate_mask(torch.from_numpy(target != before["labels"]), dilate).numpy()
            t0 = time.time()
            edited = engine.edit(face, cam, target, roi=roi, steps=steps, size=size, **options)
            seconds = time.time() - t0
            after = engine.render(edited, cam, size, ("rgb", "labels"), jitter=False)
            truth = world.render(heads * 2, [others[0], others[0], others[1], others[1]], size)["labels"]
            away_iou, away_base = [], []
            views = [after["rgb"]]
            for k, c in enumerate(others):
                e_out = engine.render(edited, c, size, ("rgb", "labels"), jitter=False)
                s_out = engine.render(face, c, size, ("labels",), jitter=False)
                away_iou.append(_iou(e_out["labels"] == label, truth[2 * k + 1] == label))
                away_base.append(_iou(s_out["labels"] == label, truth[2 * k] == label))
                views.append(e_out["rgb"])
            figures = {
                "seed": seed,
                "edit": edit,
                "label": EDIT_LABELS[edit],
                "changed_pixels": int(changed.sum()),
                "iou_edited_view": _iou(after["labels"] == label, target == label),
                "iou_edited_view_before": _iou(before["labels"] == label, target == label),
                "iou_30deg": _mean(away_iou),
                "iou_30deg_unedited_model_vs_world": _mean(away_base),
                "psnr_outside_roi": image_psnr(after["rgb"][~roi], before["rgb"][~roi]) if (~roi).any() else None,
                "seconds": round(seconds, 1),
            }
            if log:
                log(" ".join(f"{k} {v:.3f}" if isinstance(v, float) else f"{k} {v}" for k, v in figures.items()))
            cases.append(
                EditCase(
                    seed,
                    edit,
                    EDIT_LABELS[edit],
                    before["rgb"],
                    before["labels"],
                    target,
                    after["labels"],
                    views,
                    figures,
                )
            )
            seed, found = seed + 1, found + 1
    keys = (
        "iou_edited_view",
        "iou_edited_view_before",
        "iou_30deg",
        "iou_30deg_unedited_model_vs_world",
        "psnr_outside_roi",
        "seconds",
    )
    summary = {k: _mean(c.figures[k] for c in cases) for k in keys}
    return {
        "mean": summary,
        "cases": [c.figures for c in cases],
        "steps": steps,
        "yaw": yaw,
        "away": away,
        "size": size,
        "options": options,
    }, cases


def evaluate_inversion(
    engine: Engine, seeds=(900_150, 900_151), yaw: float = 0.0, away: float = 30.0, size: int = 128, log=None, **options
) -> dict:
    """PSNR of inverted held-out renders at the input camera and `away` deg to each side; options as
    `inversion.InversionConfig` (step counts)."""
    world = SyntheticWorld()
    cams = [Camera.orbit(yaw, 0.0), Camera.orbit(yaw - away, 0.0), Camera.orbit(yaw + away, 0.0)]
    rows = []
    for seed in seeds:
        p = world.params(seed)
        truth = world.render([p] * 3, cams, size)["rgb"]
        t0 = time.time()
        face, _ = engine.invert(truth[0], yaw, 0.0, framed=True, **options)
        seconds = time.time() - t0
        renders = [engine.render(face, c, size, ("rgb",), jitter=False)["rgb"] for c in cams]
        row = {
            "seed": seed,
            "psnr_input_view": image_psnr(renders[0], truth[0]),
            "psnr_30deg": float(np.mean([image_psnr(renders[i], truth[i]) for i in (1, 2)])),
            "seconds": round(seconds, 1),
        }
        if log:
            log(" ".join(f"{k} {v:.2f}" if isinstance(v, float) else f"{k} {v}" for k, v in row.items()))
        rows.append(row)
    mean = {k: float(np.mean([r[k] for r in rows])) for k in ("psnr_input_view", "psnr_30deg", "seconds")}
    return {"mean": mean, "heads": rows, "yaw": yaw, "away": away, "size": size, "options": options}
