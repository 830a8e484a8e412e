"""Anny's head model (PyPI `anny`, Apache-2.0 code, CC0 assets) as the synthetic world's head shapes.

Anny gives 4,538 vertices / 9,014 triangles in metres, z up, face toward -y, relative to the neck01
joint. Here its vertices are turned into the engine's frame (y up, face toward +z) and every triangle
gets a label, defined once on the default head so that labels follow the surface through every
shape change:
- eyes, mouth interior (mouth cavity + tongue), eye cavities (skin): Anny's own UV segmentation;
- lips and ears: the MPFB2 skin-material masks (`mpfb_lips.jpg`, `mpfb_ears.jpg`, in the UV layout);
- nose: where the nose shape targets (trans-forward, scale vert/horiz/depth) move a vertex by more
  than 40% of their largest displacement;
- brows: likewise for the brow facial actions, with a threshold that is a geometry parameter (thickness);
- neck: below the jaw line (a plane from under the chin to under the ears), skin elsewhere.
Anny's cache (built once, ~1 minute) lives in $NFE_CACHE_DIR/anny (default ~/.cache/nfe/anny).
"""

from __future__ import annotations

import functools
import os
import sys
import tempfile
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ..errors import NFEError
from ..labels import label_index

# Anny (x, y, z) -> engine (x, z, -y): y up, the face toward +z, +x the head's left.
ANNY_TO_ENGINE = torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])

NOSE_TARGETS = ("nose-trans-forward", "nose-scale-vert-incr", "nose-scale-horiz-incr", "nose-scale-depth-incr")
BROW_ACTIONS = ("browDownLeft", "browDownRight", "browInnerUp", "browOuterUpLeft", "browOuterUpRight")


@functools.lru_cache(maxsize=1)
def cache_dir() -> Path:
    """$NFE_CACHE_DIR, else ~/.cache/nfe; where that cannot be written (a read-only HOME, a sandbox), a folder
    in the temporary directory instead, with one warning: the cache is rebuilt there, the work goes on."""
    wanted = Path(os.environ.get("NFE_CACHE_DIR") or Path.home() / ".cache" / "nfe")
    if _writable(wanted):
        return wanted
    fallback = Path(tempfile.gettempdir()) / f"nfe-cache-{os.getuid() if hasattr(os, 'getuid') else 'user'}"
    if not _writable(fallback):
        raise NFEError(f"no folder for the cache: neither {wanted} nor {fallback} can be written; set NFE_CACHE_DIR")
    print(
        f"nfe: warning: {wanted} cannot be written; caching in {fallback} (set NFE_CACHE_DIR to keep it)",
        file=sys.stderr,
    )
    return fallback


def _writable(folder: Path) -> bool:
    try:
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=folder):
            return True
    except OSError:
        return False


@dataclass
class HeadTopology:
    """Per-triangle data fixed for every head: faces (F, 3), base labels (F,), brow strength (F,)."""

    faces: torch.Tensor
    labels: torch.Tensor
    brow_strength: torch.Tensor  # min over the triangle's vertices of the brow footprint, 0..1
    lip_vertices: torch.Tensor  # vertex indices of the lips (for the mouth landmark)
    eye_front: torch.Tensor  # (F,) bool: the visible eyeball halves (iris colouring)


class AnnyHead:
    """Loads the Anny head model once; `forward` gives engine-frame vertices and eye landmarks."""

    def __init__(self):
        os.environ.setdefault("ANNY_CACHE_DIR", str(cache_dir() / "anny"))
        try:
            import anny
        except ImportError:
            raise NFEError(
                "the synthetic world needs the `anny` package: run `scripts/setup_env.sh` "
                "(it installs anny==0.6.2 without its optional GPU dependencies)"
            ) from None
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            model = anny.Anny(
                rig="makehuman-head", topology="head", local_changes="all", facial_actions="all", skinning_method="lbs"
            )
        self.model = model.to(dtype=torch.float32)
        self.phenotype_labels = list(self.model.phenotype_labels)
        self.local_change_labels = list(self.model.local_change_labels)
        self.facial_action_labels = list(self.model.facial_action_labels)
        bones = list(self.model.bone_labels)
        self._eye_bones = (bones.index("eye.L"), bones.index("eye.R"))
        self.topology = self._topology()

    @torch.no_grad()
    def forward(self, phenotype: torch.Tensor, local_changes: torch.Tensor, facial_actions: torch.Tensor) -> dict:
        """phenotype (B, 6) in 0..1, local_changes (B, 256) in -1..1, facial_actions (B, 52) in 0..1 ->
        vertices (B, V, 3) and eyes (B, 2, 3) (left, right eyeball centres), engine frame, metres."""
        out = self.model(
            phenotype_kwargs=phenotype,
            local_changes_kwargs=local_changes,
            facial_actions=facial_actions,
            return_bone_ends=True,
        )
        verts = out["vertices"] @ ANNY_TO_ENGINE.T
        eyes = out["bone_heads"][:, list(self._eye_bones)] @ ANNY_TO_ENGINE.T
        return {"vertices": verts, "eyes": eyes}

    def neutral(self, batch: int = 1) -> dict:
        return self.forward(torch.full((batch, 6), 0.5), torch.zeros(batch, 256), torch.zeros(batch, 52))

    def _footprint(self, names: tuple[str, ...], facial: bool) -> torch.Tensor:
        """Per-vertex max over targets of |displacement| / its largest displacement, 0..1."""
        base = self.neutral()["vertices"][0]
        labels = self.facial_action_labels if facial else self.local_change_labels
        best = torch.zeros(base.shape[0])
        for name in names:
            x = torch.zeros(1, len(labels))
            x[0, labels.index(name)] = 1.0
            args = (
                (torch.full((1, 6), 0.5), torch.zeros(1, 256), x)
                if facial
                else (torch.full((1, 6), 0.5), x, torch.zeros(1, 52))
            )
            d = (self.forward(*args)["vertices"][0] - base).norm(dim=-1)
            best = torch.maximum(best, d / d.max().clamp(min=1e-12))
        return best

    def _topology(self) -> HeadTopology:
        from anny.face_segmentation import get_face_segmentation_mask
        from anny.paths import get_anny_root_dir

        m = self.model
        faces = m.faces.long()

        def seg(names):
            return get_face_segmentation_mask(m, names).cpu()

        labels = torch.full((faces.shape[0],), label_index("skin"), dtype=torch.long)
        eye_front = seg(["eye_front.L", "eye_front.R"])
        labels[eye_front | seg(["eye_back.L", "eye_back.R"])] = label_index("eye")
        labels[seg(["mouth_cavity", "tongue"])] = label_index("mouth")
        head = seg(["head"])
        uv = m.texture_coordinates[m.face_texture_coordinate_indices].mean(dim=1).cpu().numpy()

        def mask(name):
            from PIL import Image

            img = (
                np.asarray(
                    Image.open(get_anny_root_dir() / "data" / "mpfb2" / "textures" / f"{name}.jpg").convert("L"),
                    dtype=np.float32,
                )
                / 255
            )
            h, w = img.shape
            u = np.clip(np.round(uv[:, 0] * w).astype(int), 0, w - 1)
            v = np.clip(np.round((1 - uv[:, 1]) * h).astype(int), 0, h - 1)
            return torch.from_numpy(img[v, u] > 0.5)

        neutral = self.neutral()["vertices"][0]
        centroid = neutral[faces].mean(dim=1)
        # jaw line in the engine frame: from under the chin (front) up to under the ears (back)
        y, z = centroid[:, 1], centroid[:, 2]
        chin_y, chin_z, ear_y, ear_z = 0.060, 0.140, 0.088, 0.020
        t = ((chin_z - z) / (chin_z - ear_z)).clamp(0, 1)
        neck = head & (y < chin_y + t * (ear_y - chin_y))
        labels[neck] = label_index("neck")
        nose = head & (self._footprint(NOSE_TARGETS, False) > 0.4)[faces].all(dim=1)
        labels[nose] = label_index("nose")
        labels[head & mask("mpfb_ears")] = label_index("ear")
        labels[head & mask("mpfb_lips")] = label_index("lip")
        brow = self._footprint(BROW_ACTIONS, True)[faces].amin(dim=1)
        brow = torch.where(head & (labels == label_index("skin")), brow, torch.zeros_like(brow))
        lip_vertices = torch.unique(faces[labels == label_index("lip")])
        return HeadTopology(faces, labels, brow, lip_vertices, eye_front)


@functools.lru_cache(maxsize=1)
def anny_quads() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Anny's head with its quads kept (the "head-quads" topology: the same vertices as the head's triangles)
    -> quads (Q, 4), their corner UV indices (Q, 4) and the UVs (T, 2)."""
    import anny

    anny_head()  # the cache folder is set, the assets are in place
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model = anny.Anny(rig="makehuman-head", topology="head-quads", local_changes="none", facial_actions="none")
    return (
        model.faces.long().numpy(),
        model.face_texture_coordinate_indices.long().numpy(),
        model.texture_coordinates.float().numpy(),
    )


@functools.lru_cache(maxsize=1)
def anny_head() -> AnnyHead:
    """The process-wide head model (loading is the expensive part)."""
    return AnnyHead()
