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
from safetensors.torch import load_file, save

from .conventions import TUNING_SUFFIX, tuning_file_name
from .errors import NFEError
from .formats.atomic import atomic_group, write_file
from .model.disentangle import AppearanceStats

FACE_FORMAT = "nfe-face"
FACE_VERSION = "1"


# the largest magnitude a face's values may have: W+ latents of a StyleGAN lie within about ±10 (the mapping's
# outputs, and inversions that stay near them), plane statistics within the same; a tuning's weight offsets
# are smaller still. Far beyond, the generator's activations overflow to NaN (an edit of a 3e38 latent).
LATENT_LIMIT = 1e4
TUNING_LIMIT = 1e4


def _values_problem(tensors: dict[str, torch.Tensor], limit: float = LATENT_LIMIT) -> str:
    """What is wrong with a face's tensors ('' when nothing): NaN or infinite values, or values over `limit`."""
    for name, value in tensors.items():
        if not isinstance(value, torch.Tensor) or not value.is_floating_point():
            return f"{name} is not a tensor of numbers"
        if not bool(torch.isfinite(value).all()):
            return f"{name} holds NaN or infinite values; accepted: finite values"
        if value.numel() and float(value.detach().abs().max()) > limit:
            return f"{name} holds values up to {float(value.detach().abs().max()):.3g}; accepted: at most {limit:g}"
    return ""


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

    def save(self, path: str | os.PathLike, claim=None) -> None:
        """Write the face file (and its tuning file) atomically, bit-exact tensors. `claim`: an
        `atomic_group`'s, when the face is one of several outputs that are written together."""
        if claim is None:
            with atomic_group() as claim:
                return self.save(path, claim)
        path = Path(path)
        values = {"ws": self.ws, "appearance_mean": self.appearance.mean, "appearance_std": self.appearance.std}
        problem = _values_problem(values) or _values_problem(self.tuning or {}, TUNING_LIMIT)
        if problem:  # an inversion of a NaN image, an edit that diverged: never a face that renders black
            raise NFEError(f"the face for {path.name} was not written: {problem}")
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
        face_tmp = claim(path)  # claimed first, renamed last: the face never refers to a tuning not yet in place
        if self.tuning:
            sidecar = path.with_name(tuning_file_name(path.name))
            tuning = {k: v.detach().cpu().contiguous() for k, v in self.tuning.items()}
            write_file(claim(sidecar), save(tuning, metadata={"format": "nfe-tuning"}))
            meta["tuning"] = sidecar.name
        write_file(face_tmp, save(tensors, metadata=meta))  # in memory: safetensors would hide ENOSPC in its own error

    @classmethod
    def load(cls, path: str | os.PathLike) -> Face:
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
            raise NFEError(
                f"{path} is not a face file: metadata format {meta.get('format')!r}, expected {FACE_FORMAT!r}"
            )
        missing = {"ws", "appearance_mean", "appearance_std"} - set(tensors)
        if missing:
            raise NFEError(f"face file {path} lacks {', '.join(sorted(missing))}")
        ws, mean, std = tensors["ws"], tensors["appearance_mean"], tensors["appearance_std"]
        if ws.ndim != 3 or ws.shape[0] != 1 or mean.shape != std.shape or mean.ndim != 3 or mean.shape[:2] != (1, 3):
            raise NFEError(
                f"face file {path} is damaged: ws {tuple(ws.shape)}, "
                f"appearance {tuple(mean.shape)} / {tuple(std.shape)}; "
                "a face holds ws (1, num_ws, w_dim) and appearance statistics (1, 3, channels)"
            )
        problem = _values_problem({"ws": ws, "appearance_mean": mean, "appearance_std": std})
        if problem:
            raise NFEError(f"face file {path} is damaged: {problem}")
        try:
            seed, truncation, history = (
                json.loads(meta.get(k, d)) for k, d in (("seed", "null"), ("truncation", "null"), ("history", "[]"))
            )
        except ValueError as exc:
            raise NFEError(f"face file {path} is damaged: its metadata is not valid JSON ({exc})") from exc
        tuning = None
        if meta.get("tuning"):
            name = meta["tuning"]
            if Path(name).name != name or not name.endswith(TUNING_SUFFIX):
                raise NFEError(
                    f"face file {path} names its tuning file {name!r}; "
                    f"it must be a file name beside it (*{TUNING_SUFFIX})"
                )
            sidecar = path.with_name(name)
            if not sidecar.is_file():
                raise NFEError(
                    f"face file {path} refers to its generator tuning {sidecar.name}, which is missing; "
                    "keep the two files together"
                )
            try:
                tuning = load_file(str(sidecar))
            except (SafetensorError, OSError, ValueError) as exc:
                raise NFEError(f"{sidecar} (the generator tuning of {path}) is not a safetensors file: {exc}") from exc
            problem = _values_problem(tuning, TUNING_LIMIT)
            if problem:
                raise NFEError(f"{sidecar} (the generator tuning of {path}) is damaged: {problem}")
        return cls(
            ws=ws,
            appearance=AppearanceStats(mean, std),
            model_id=meta.get("model_id", ""),
            seed=seed,
            truncation=truncation,
            history=history if isinstance(history, list) else [],
            tuning=tuning,
        )
