"""A weights file's tensors held to the network they are for: same keys, same shapes, finite values.

Shared by the model file, the EG3D pickle import and both face-parser files, so that each refuses a
foreign, cut or NaN-filled file with one message naming what differs (the first few of each kind),
before `load_state_dict` could fail with a traceback or a NaN network could make black images.
"""

from __future__ import annotations

import torch

from ..errors import CheckpointError


def check_tensors(expected: dict[str, torch.Tensor], state, what: str, network: str) -> None:
    """Raise CheckpointError unless `state` is a dict with exactly `expected`'s keys and shapes, floating
    tensors all finite. `what`: the file, for the message; `network`: what it should hold."""
    if not isinstance(state, dict):
        raise CheckpointError(f"{what} holds a {type(state).__name__}, not the weights of {network}")
    not_tensors = [str(k) for k, v in state.items() if not isinstance(v, torch.Tensor)]
    missing = [k for k in expected if k not in state]
    unexpected = [str(k) for k in state if k not in expected]
    shapes = [
        f"{k} {tuple(state[k].shape)} (expected {tuple(v.shape)})"
        for k, v in expected.items()
        if isinstance(state.get(k), torch.Tensor) and state[k].shape != v.shape
    ]
    problems = []
    for label, items in (("not tensors", not_tensors), ("missing", missing), ("unexpected", unexpected)):
        problems += _listed(label, items)
    problems += _listed("wrong shape", shapes)
    if problems:
        raise CheckpointError(f"{what} does not match {network}: " + "; ".join(problems))
    non_finite = [k for k, v in state.items() if v.is_floating_point() and not bool(torch.isfinite(v).all())]
    if non_finite:
        raise CheckpointError(
            f"{what} is damaged: {'; '.join(_listed('tensors hold NaN or infinite values', non_finite))}; "
            "accepted: finite weights"
        )


def _listed(label: str, items: list[str]) -> list[str]:
    if not items:
        return []
    more = f" and {len(items) - 5} more" if len(items) > 5 else ""
    return [f"{len(items)} {label}: {', '.join(items[:5])}{more}"]
