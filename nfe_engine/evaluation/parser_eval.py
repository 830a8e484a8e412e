"""The face parser Theta against labelled views: per-label IoU."""

from __future__ import annotations

import numpy as np
import torch

from ..labels import LABEL_NAMES, NUM_LABELS
from ..networks.face_parser import FaceParser


@torch.no_grad()
def evaluate_parser(parser: FaceParser, rgb: np.ndarray, labels: np.ndarray, batch: int = 16) -> dict:
    """Per-label IoU over the whole set (intersection and union summed over images) and their mean
    over the labels that occur in the set."""
    inter = np.zeros(NUM_LABELS)
    union = np.zeros(NUM_LABELS)
    for i in range(0, len(rgb), batch):
        x = torch.from_numpy(rgb[i : i + batch]).permute(0, 3, 1, 2).float() / 255.0
        pred = parser.labels(x).numpy()
        y = labels[i : i + batch]
        for c in range(NUM_LABELS):
            p, t = pred == c, y == c
            inter[c] += np.logical_and(p, t).sum()
            union[c] += np.logical_or(p, t).sum()
    present = union > 0
    iou = {LABEL_NAMES[c]: float(inter[c] / union[c]) for c in range(NUM_LABELS) if present[c]}
    return {"miou": float(np.mean(list(iou.values()))), "iou": iou, "images": int(len(rgb))}
