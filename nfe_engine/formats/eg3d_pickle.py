"""Import of official EG3D / NeRFFaceEditing network pickles without executing anything they contain.

Those pickles are made by `torch_utils.persistence`: every network object is stored as a call to
`_reconstruct_persistent_obj(meta)` whose `meta` carries the Python *source code* of the class
(`module_src`), which the official loader executes. Here a restricted unpickler resolves only a
fixed list of globals -- the persistent-object reconstructor (replaced by a function that keeps
`meta` as plain data and never looks at the source), tensor and storage rebuilders (storages are read
with `torch.load(weights_only=True)`), plain containers, numpy scalars and a few torch.nn container
classes (replaced by inert records). Anything else -- `posix.system`, `builtins.eval`, `subprocess`,
an unknown class -- stops the load with an error naming it. The state dict is then rebuilt by walking
the records' `_parameters`, `_buffers` and `_modules`.
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import io
import math
import os
import pickle
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..errors import CheckpointError
from ..model.config import GeneratorConfig, RenderingConfig, preset
from .safe_pickle import NUMPY_GLOBALS


@dataclasses.dataclass
class PersistentRecord:
    """A persistence-pickled object kept as data: its class name and state (never its source)."""

    class_name: str
    state: dict


class ModuleRecord:
    """Stand-in for a plain torch.nn class (Sequential, Softplus, ...): keeps the pickled state only."""

    torch_name = "Module"

    def __init__(self, *args, **kwargs):
        self.state: dict = {}

    def __setstate__(self, state):
        self.state = state if isinstance(state, dict) else {}


class EasyDict(dict):
    """Stand-in for dnnlib.util.EasyDict (a dict with attribute access)."""


def _module_record(name: str) -> type:
    return type(f"Record_{name}", (ModuleRecord,), {"torch_name": name})


def _fresh_easydict() -> type:
    return type("EasyDict", (EasyDict,), {})


def _reconstruct_persistent_obj(meta: Any) -> PersistentRecord:
    if not isinstance(meta, dict) or meta.get("type") != "class" or not isinstance(meta.get("state"), dict):
        raise CheckpointError("persistent object in the pickle has an unexpected layout")
    return PersistentRecord(str(meta.get("class_name")), dict(meta["state"]))


def _load_storage_bytes(data: bytes):
    return torch.load(io.BytesIO(data), weights_only=True, map_location="cpu")


def _rebuild_parameter(data, requires_grad=False, backward_hooks=None, *state):
    return data


def _rebuild_from_type_v2(func, new_type, args, state):
    if getattr(func, "__name__", None) not in _SAFE_TENSOR_FUNCS or getattr(func, "__module__", None) != __name__:
        raise CheckpointError("tensor in the pickle is rebuilt by an unexpected function")
    return func(*args)


def _copyreg_reconstructor(cls, base, state):
    if isinstance(cls, type) and issubclass(cls, (ModuleRecord, EasyDict)):
        return cls()
    raise CheckpointError(f"refusing to reconstruct {getattr(cls, '__name__', cls)!r} from the pickle")


MAX_TENSOR_ELEMENTS = 2**28  # 1 GiB of float32: far above any EG3D weight (the largest holds 2.4 M)


def _rebuild_tensor(storage, storage_offset, size, stride, requires_grad=False, backward_hooks=None, metadata=None):
    """A view of `storage` after checking that it lies inside it and does not repeat its elements: a
    zero-stride tensor of a huge shape is a few bytes in the file and gigabytes once cloned."""
    if not isinstance(storage, (torch.UntypedStorage, torch.TypedStorage)):
        raise CheckpointError("tensor in the pickle is not backed by a tensor storage")
    size, stride = _checked_layout(storage, storage_offset, size, stride)
    return torch._utils._rebuild_tensor_v2(storage, storage_offset, size, stride, False, collections.OrderedDict())


def _checked_layout(storage, offset, size, stride) -> tuple[tuple[int, ...], tuple[int, ...]]:
    def integers(values) -> bool:
        return all(isinstance(v, int) and not isinstance(v, bool) for v in values)

    if not isinstance(size, (tuple, list, torch.Size)) or not isinstance(stride, (tuple, list)):
        raise CheckpointError("tensor in the pickle has no valid size and stride")
    size, stride = tuple(size), tuple(stride)
    if len(size) != len(stride) or len(size) > 8 or not integers((offset, *size, *stride)):
        raise CheckpointError(f"tensor in the pickle has a malformed layout (size {size}, stride {stride})")
    if offset < 0 or any(v < 0 for v in size) or any(v < 0 for v in stride):
        raise CheckpointError(f"tensor in the pickle has a negative size, stride or offset ({size}, {stride})")
    elements = math.prod(size)
    length = storage._size() if isinstance(storage, torch.TypedStorage) else storage.nbytes()  # bytes >= elements
    if elements > MAX_TENSOR_ELEMENTS:
        raise CheckpointError(
            f"tensor in the pickle has {elements} elements (size {size}); accepted: at most {MAX_TENSOR_ELEMENTS}"
        )
    if elements and (offset + sum((n - 1) * st for n, st in zip(size, stride)) >= length or elements > length):
        raise CheckpointError(
            f"tensor in the pickle (size {size}, stride {stride}, offset {offset}) reaches outside or repeats its "
            f"storage of {length} elements; an EG3D weight is a plain view of its own storage"
        )
    return size, stride


_SAFE_TENSOR_FUNCS = {"_rebuild_tensor", "_rebuild_parameter"}

# Classes that EG3D's modules hold but that are not persistent, so pickle stores them by name:
# the renderer pieces (no parameters) and the decoders. Kept as inert records like torch.nn classes.
_PLAIN_EG3D = {
    "training.triplane": ("OSGDecoder", "DisentangledOSGDecoder", "SegmentationOSGDecoder"),
    "training.volumetric_rendering.renderer": ("ImportanceRenderer", "DisentangledImportanceRenderer"),
    "training.volumetric_rendering.ray_sampler": ("RaySampler",),
    "training.volumetric_rendering.ray_marcher": ("MipRayMarcher2", "SegMipRayMarcher2"),
}

_TORCH_NN = {
    "torch.nn.modules.container": ("Sequential", "ModuleList", "ModuleDict"),
    "torch.nn.modules.activation": ("Softplus", "ReLU", "LeakyReLU", "Sigmoid", "Tanh", "SiLU", "GELU"),
    "torch.nn.modules.linear": ("Linear", "Identity"),
    "torch.nn.modules.conv": ("Conv2d",),
    "torch.nn.modules.module": ("Module",),
}

_ALLOWED: dict[tuple[str, str], Any] = {
    ("torch_utils.persistence", "_reconstruct_persistent_obj"): _reconstruct_persistent_obj,
    ("torch._utils", "_rebuild_tensor_v2"): _rebuild_tensor,
    ("torch._utils", "_rebuild_parameter"): _rebuild_parameter,
    ("torch._utils", "_rebuild_parameter_with_state"): _rebuild_parameter,
    ("torch._tensor", "_rebuild_from_type_v2"): _rebuild_from_type_v2,
    ("torch.storage", "_load_from_bytes"): _load_storage_bytes,
    ("torch.nn.parameter", "Parameter"): torch.nn.Parameter,
    ("torch", "Tensor"): torch.Tensor,
    ("torch", "Size"): torch.Size,
    ("collections", "OrderedDict"): collections.OrderedDict,
    ("builtins", "set"): set,
    ("builtins", "frozenset"): frozenset,
    ("builtins", "slice"): slice,
    ("copyreg", "_reconstructor"): _copyreg_reconstructor,
    **NUMPY_GLOBALS,
}
_RECORD_CLASSES = {(mod, name) for table in (_TORCH_NN, _PLAIN_EG3D) for mod, names in table.items() for name in names}


def _fresh(obj):
    """A new wrapper per lookup, so that nothing a pickle is handed is an object shared with the process."""
    if isinstance(obj, type):
        return obj  # classes are handed out as they are: `load_build` refuses to set state on any class
    return functools.wraps(obj)(lambda *args: obj(*args))


class RestrictedUnpickler(pickle._Unpickler):
    """Resolves only the globals above and refuses persistent ids and everything else.

    The pure-Python unpickler is used so that BUILD (which sets attributes or state) can be checked:
    it may only fill instances of the inert records, dicts and numpy arrays/dtypes -- never a class or a
    function, which could otherwise be altered for the rest of the process.
    """

    dispatch = dict(pickle._Unpickler.dispatch)

    def find_class(self, module: str, name: str):
        key = (module, name)
        if key in _RECORD_CLASSES:
            return _module_record(name)
        if key == ("dnnlib.util", "EasyDict"):
            return _fresh_easydict()
        if key in _ALLOWED:
            return _fresh(_ALLOWED[key])
        if module == "torch" and isinstance(getattr(torch, name, None), torch.dtype):
            return getattr(torch, name)
        raise CheckpointError(
            f"refusing to load: the pickle references {module}.{name}, which is not part of an EG3D network "
            "pickle (only tensors, containers and persistent network records are accepted; nothing is executed)"
        )

    def persistent_load(self, pid):
        raise CheckpointError("refusing to load: the pickle uses persistent ids, which EG3D network pickles do not")

    def load_build(self):
        target = self.stack[-2]  # BUILD pops the state (top) and fills the object beneath it
        if not isinstance(target, (ModuleRecord, dict, np.ndarray, np.dtype)):
            raise CheckpointError(f"refusing to load: the pickle tries to set the state of a {type(target).__name__}")
        super().load_build()

    dispatch[pickle.BUILD[0]] = load_build


def read_network_pickle(path: str | os.PathLike) -> dict:
    """The top-level dict of an EG3D network pickle, with networks as PersistentRecord."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"network pickle {path} does not exist")
    with open(path, "rb") as f:
        try:
            data = RestrictedUnpickler(f).load()
        except CheckpointError:
            raise
        except Exception as exc:  # a corrupt or foreign file: say so, never a traceback
            raise CheckpointError(f"{path} is not a readable network pickle: {type(exc).__name__}: {exc}") from exc
    if not isinstance(data, dict):
        raise CheckpointError(f"{path} holds a {type(data).__name__}; an EG3D network pickle holds a dict with 'G_ema'")
    return data


def flatten_state(record: PersistentRecord | ModuleRecord, prefix: str = "") -> dict[str, torch.Tensor]:
    """Rebuild `state_dict()` of a pickled module tree: persistent parameters and buffers, recursively."""
    state = record.state
    out: dict[str, torch.Tensor] = {}
    skip = set(state.get("_non_persistent_buffers_set", ()) or ())
    for group in ("_parameters", "_buffers"):
        for name, value in (state.get(group) or {}).items():
            if value is None or name in skip:
                continue
            if not isinstance(value, torch.Tensor):
                raise CheckpointError(f"{prefix}{name} in the pickle is a {type(value).__name__}, not a tensor")
            out[prefix + name] = value.detach().clone()
    for name, child in (state.get("_modules") or {}).items():
        if child is None:
            continue
        if not isinstance(child, (PersistentRecord, ModuleRecord)):
            raise CheckpointError(f"{prefix}{name} in the pickle is not a network module")
        out.update(flatten_state(child, f"{prefix}{name}."))
    return out


def _config_for(record: PersistentRecord, state: dict[str, torch.Tensor]) -> GeneratorConfig:
    """Pick the preset from the decoder layout, then take settings from the pickle as EG3D's code reads them:
    `rendering_kwargs` from the object (the training loop refreshes it there), SR clamp from `sr_num_fp16_res`."""
    kwargs = record.state.get("_init_kwargs") or {}
    label_branch = "decoder.seg_net.0.weight" in state  # the authors' ablation models (disable_alignment)
    disentangled = "decoder.geo_net.0.weight" in state or label_branch
    cfg = preset("nfe_ffhq64" if disentangled else "ffhq512")
    if disentangled:
        shared = kwargs.get("disable_disentangle", record.state.get("disable_disentangle"))
        variant = "label-branch" if label_branch else "shared" if shared else "disentangled"
        cfg = dataclasses.replace(cfg, decoder_variant=variant)
    rk = record.state.get("rendering_kwargs") or kwargs.get("rendering_kwargs") or {}
    neural_res = int(record.state.get("neural_rendering_resolution") or cfg.rendering.neural_rendering_resolution)
    fields = (
        ("depth_resolution", "depth_resolution"),
        ("depth_resolution_importance", "depth_resolution_importance"),
        ("ray_start", "ray_start"),
        ("ray_end", "ray_end"),
        ("box_warp", "box_warp"),
        ("camera_radius", "avg_camera_radius"),
        ("white_back", "white_back"),
    )
    rendering = dataclasses.replace(
        cfg.rendering,
        neural_rendering_resolution=neural_res,
        **{f: type(getattr(RenderingConfig, f))(rk[k]) for f, k in fields if k in rk and not isinstance(rk[k], str)},
    )
    if isinstance(rk.get("avg_camera_pivot"), (list, tuple)):
        rendering = dataclasses.replace(rendering, camera_pivot=tuple(float(v) for v in rk["avg_camera_pivot"]))
    c_scale = 0.0 if rk.get("c_gen_conditioning_zero") else float(rk.get("c_scale", 0.0))
    mapping = dataclasses.replace(cfg.mapping, c_scale=c_scale)
    clamp = kwargs.get("conv_clamp")
    synthesis = dataclasses.replace(cfg.synthesis, conv_clamp=float(clamp) if clamp is not None else None)
    sr_fp16 = int(kwargs.get("sr_num_fp16_res", 4) or 0)
    superresolution = dataclasses.replace(
        cfg.superresolution,
        conv_clamp=256.0 if sr_fp16 > 0 else None,
        antialias=bool(rk.get("sr_antialias", True)),
        noise_mode=str(rk.get("superresolution_noise_mode", "none")),
    )
    return dataclasses.replace(
        cfg, rendering=rendering, mapping=mapping, synthesis=synthesis, superresolution=superresolution
    )


def import_generator(path: str | os.PathLike, key: str = "G_ema"):
    """Read `key` of an EG3D / NeRFFaceEditing pickle into our generator. Returns (generator, source text)."""
    from .model_file import build_generator

    data = read_network_pickle(path)
    record = data.get(key)
    if not isinstance(record, PersistentRecord):
        raise CheckpointError(f"{path} has no network {key!r}; it holds: {', '.join(map(str, data)) or 'nothing'}")
    state = flatten_state(record)
    try:
        cfg = _config_for(record, state)
    except (TypeError, ValueError, OverflowError) as exc:  # a setting of the wrong kind: bounded after, by type here
        raise CheckpointError(f"{path} [{key}] has rendering settings of the wrong type: {exc}") from exc
    return build_generator(
        cfg, state, f"{path} [{key}]"
    ), f"imported from {Path(path).name} [{key}, {record.class_name}]"
