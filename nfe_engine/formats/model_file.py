"""The project's model file: one safetensors file holding the generator's state dict and its config.

Metadata keys: `format` = "nfe-model", `format_version`, `config` (GeneratorConfig as JSON), `source`
(where the weights came from). Loading is strict: every key of the config's generator must be present
with its shape, and nothing else may be; the error names what differs. Nothing is unpickled.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save

from ..errors import CheckpointError
from ..model.config import GeneratorConfig
from ..model.config_limits import check_config
from ..model.generator import TriPlaneGenerator
from .atomic import write_file
from .state_check import check_tensors

MODEL_FORMAT = "nfe-model"
FORMAT_VERSION = "1"


def save_model(
    path: str | os.PathLike,
    generator: TriPlaneGenerator,
    source: str = "",
    extra: dict | None = None,
    model_id: str = "",
) -> None:
    """Write the generator (weights + config) to `path` atomically. `model_id`: the id faces made with it
    record, where it is not the file's own (a converted pickle keeps the pickle's, so its faces stay its)."""
    tensors = {k: v.detach().to("cpu", torch.float32).contiguous() for k, v in generator.state_dict().items()}
    meta = {
        "format": MODEL_FORMAT,
        "format_version": FORMAT_VERSION,
        "config": generator.cfg.to_json(),
        "source": source,
    }
    if model_id:
        meta["model_id"] = model_id
    if extra:
        meta["extra"] = json.dumps(extra, sort_keys=True)
    write_file(path, save(tensors, metadata=meta))  # made in memory, written with its counts checked


def check_state_dict(generator: TriPlaneGenerator, state: dict[str, torch.Tensor], what: str) -> None:
    """Raise CheckpointError naming missing, unexpected, mis-shaped and non-finite tensors (first few of each)."""
    check_tensors(generator.state_dict(), state, what, f"the {generator.cfg.name!r} generator")


def build_generator(cfg: GeneratorConfig, state: dict[str, torch.Tensor], what: str) -> TriPlaneGenerator:
    """The generator `cfg` describes with `state`'s weights; the config is bounded before anything is built."""
    generator = TriPlaneGenerator(check_config(cfg))
    check_state_dict(generator, state, what)
    generator.load_state_dict(state, strict=True)
    return generator.eval().requires_grad_(False)


def training_config(meta: dict[str, str]) -> dict:
    """The training configuration a trainer recorded in a model file's `extra` metadata ({} if none)."""
    return json.loads(meta.get("extra") or "{}").get("config", {})


def read_metadata(path: str | os.PathLike) -> dict[str, str]:
    from safetensors import safe_open

    try:
        with safe_open(str(path), framework="pt") as f:
            return f.metadata() or {}
    except (SafetensorError, OSError, ValueError) as exc:
        raise CheckpointError(f"{path} is not a safetensors file: {exc}") from exc


def load_model(path: str | os.PathLike) -> tuple[TriPlaneGenerator, dict[str, str]]:
    """Load a model file written by `save_model`; returns the generator (eval, no grad) and its metadata."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"model file {path} does not exist")
    meta = read_metadata(path)
    if meta.get("format") != MODEL_FORMAT:
        raise CheckpointError(
            f"{path} is not an NFE model file (metadata format {meta.get('format')!r}, expected {MODEL_FORMAT!r})"
        )
    if meta.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(
            f"{path} has model format version {meta.get('format_version')!r}; this engine reads {FORMAT_VERSION!r}"
        )
    cfg = GeneratorConfig.from_json(meta.get("config", ""))  # bounded before the tensors are read
    try:
        state = load_file(str(path))
    except (SafetensorError, OSError, ValueError) as exc:
        raise CheckpointError(f"{path} is not a readable safetensors file: {exc}") from exc
    return build_generator(cfg, state, str(path)), meta


def file_digest(path: str | os.PathLike) -> str:
    """First 12 hex digits of the file's SHA-256: the model id recorded in face files."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()[:12]
