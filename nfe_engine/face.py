"""A face: its W+ latent (geometry and everything the synthesis makes) plus its appearance F_app.

Saved as a `.nfe` file: safetensors with tensors `ws` (1, num_ws, w_dim), `appearance_mean` and
`appearance_std` (1, 3, 32), and JSON metadata (format, model id, seed, truncation, history of
operations). Written atomically. With the same model it renders the same face again.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from .disentangle import AppearanceStats
from .errors import NFEError
from .image_io import atomic_path

FACE_FORMAT = "nfe-face"
FACE_VERSION = "1"


@dataclass
class Face:
    ws: torch.Tensor
    appearance: AppearanceStats
    model_id: str
    seed: int | None = None
    truncation: float | None = None
    history: list[dict] = field(default_factory=list)
    # pivotal tuning of a photo inversion: weight offsets of the generator for this face (name -> tensor),
    # stored beside the face file as <face>.tuning.safetensors and referenced from its metadata
    tuning: dict[str, torch.Tensor] | None = None
    _tuning_digest: str | None = field(default=None, init=False, repr=False, compare=False)

    def tuning_digest(self) -> str:
        """SHA-1 of the tuning tensors (computed once: the engine keys its tuned generators by it)."""
        if self._tuning_digest is None:
            h = hashlib.sha1()
            for name in sorted(self.tuning or {}):
                h.update(name.encode())
                h.update(self.tuning[name].detach().cpu().numpy().tobytes())
            self._tuning_digest = h.hexdigest()
        return self._tuning_digest

    def save(self, path: str | os.PathLike) -> None:
        """Write the face file atomically (bit-exact tensors)."""
        path = Path(path)
        tensors = {
            "ws": self.ws.detach().cpu().contiguous(),
            "appearance_mean": self.appearance.mean.detach().cpu().contiguous(),
            "appearance_std": self.appearance.std.detach().cpu().contiguous(),
        }
        meta = {
            "format": FACE_FORMAT,
            "format_version": FACE_VERSION,
            "model_id": self.model_id,
            "seed": json.dumps(self.seed),
            "truncation": json.dumps(self.truncation),
            "history": json.dumps(self.history),
        }
        if self.tuning:
            sidecar = path.with_name(path.name + ".tuning.safetensors")
            with atomic_path(sidecar) as tmp:
                save_file({k: v.detach().cpu().contiguous() for k, v in self.tuning.items()}, str(tmp), metadata={"format": "nfe-tuning"})
            meta["tuning"] = sidecar.name
        with atomic_path(path) as tmp:
            save_file(tensors, str(tmp), metadata=meta)

    @classmethod
    def load(cls, path: str | os.PathLike) -> "Face":
        path = Path(path)
        if not path.is_file():
            raise NFEError(f"face file {path} does not exist")
        try:
            from safetensors import safe_open

            with safe_open(str(path), framework="pt") as f:
                meta = f.metadata() or {}
            tensors = load_file(str(path))
        except (SafetensorError, OSError, ValueError) as exc:
            raise NFEError(f"{path} is not a face file (.nfe, safetensors): {exc}") from exc
        if meta.get("format") != FACE_FORMAT:
            raise NFEError(f"{path} is not a face file: metadata format {meta.get('format')!r}, expected {FACE_FORMAT!r}")
        missing = {"ws", "appearance_mean", "appearance_std"} - set(tensors)
        if missing:
            raise NFEError(f"face file {path} lacks {', '.join(sorted(missing))}")
        tuning = None
        if meta.get("tuning"):
            sidecar = path.with_name(meta["tuning"])
            if not sidecar.is_file():
                raise NFEError(f"face file {path} refers to its generator tuning {sidecar.name}, which is missing; "
                               "keep the two files together")
            tuning = load_file(str(sidecar))
        return cls(
            ws=tensors["ws"],
            appearance=AppearanceStats(tensors["appearance_mean"], tensors["appearance_std"]),
            model_id=meta.get("model_id", ""),
            seed=json.loads(meta.get("seed", "null")),
            truncation=json.loads(meta.get("truncation", "null")),
            history=json.loads(meta.get("history", "[]")),
            tuning=tuning,
        )
