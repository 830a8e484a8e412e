"""The tensors of a TorchScript archive (`torch.jit.save`), read as data: nothing in the file is executed.

A TorchScript archive is a zip holding `<name>/data.pkl` (the module tree: one object per submodule,
its attributes and tensors), `<name>/data/<key>` (the raw bytes of each storage) and `<name>/code/`
(the modules' TorchScript source, plain text). `torch.jit.load` compiles and runs that source; here
only `data.pkl` is read, with a restricted unpickler: `__torch__.*` classes become inert records
(`eg3d_pickle.ModuleRecord`, the same stand-ins the EG3D importer uses), the only functions resolved
are the tensor rebuilder and `build_intlist`, storages come from the zip by key with their byte length,
and every tensor's size, stride and offset are checked against its storage before it is made. The
code folder is never looked at; the network it describes is written as plain torch elsewhere
(e.g. `networks/inception.py`) and checked against the attributes read here.
"""

from __future__ import annotations

import collections
import os
import re
import zipfile
from pathlib import Path
from typing import Any

import torch

from ..errors import CheckpointError
from .eg3d_pickle import ModuleRecord, RestrictedUnpickler, _module_record

_STORAGE_DTYPES = {
    "FloatStorage": torch.float32,
    "DoubleStorage": torch.float64,
    "HalfStorage": torch.float16,
    "BFloat16Storage": torch.bfloat16,
    "LongStorage": torch.int64,
    "IntStorage": torch.int32,
    "ByteStorage": torch.uint8,
    "BoolStorage": torch.bool,
}
_SCRIPT_CLASS = re.compile(r"__torch__(\.[A-Za-z_][A-Za-z0-9_]*)+")
_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")
_SKIPPED_ATTRIBUTES = {"training", "_is_full_backward_hook"}


class StorageType:
    """What `torch FloatStorage` and its kin resolve to: the element type, nothing callable."""

    def __init__(self, name: str):
        self.name, self.dtype = name, _STORAGE_DTYPES[name]


class Storage:
    """One storage of the archive: a flat tensor of `numel` elements, read from `data/<key>`."""

    def __init__(self, flat: torch.Tensor):
        self.flat = flat


def _is_int_tuple(value: Any) -> bool:
    return isinstance(value, tuple) and all(isinstance(v, int) and not isinstance(v, bool) and v >= 0 for v in value)


def _rebuild_tensor(storage, storage_offset, size, stride, requires_grad=False, backward_hooks=None, metadata=None):
    """A tensor over `storage`, after checking that every element it addresses lies inside it."""
    if not isinstance(storage, Storage):
        raise CheckpointError("tensor in the archive is not backed by one of its storages")
    if not (_is_int_tuple(size) and _is_int_tuple(stride) and len(size) == len(stride)):
        raise CheckpointError("tensor in the archive has a malformed size or stride")
    if not isinstance(storage_offset, int) or storage_offset < 0:
        raise CheckpointError("tensor in the archive has a malformed storage offset")
    numel = storage.flat.numel()
    if 0 not in size:
        last = storage_offset + sum((n - 1) * s for n, s in zip(size, stride))
        if last >= numel:
            raise CheckpointError(f"tensor of size {list(size)} reaches element {last} of a storage of {numel}")
    elif storage_offset > numel:
        raise CheckpointError("tensor in the archive starts beyond its storage")
    return storage.flat.as_strided(size, stride, storage_offset).clone(memory_format=torch.contiguous_format)


def _build_intlist(values):
    if not isinstance(values, list) or not all(isinstance(v, int) and not isinstance(v, bool) for v in values):
        raise CheckpointError("an int list in the archive holds something other than ints")
    return list(values)


_ALLOWED: dict[tuple[str, str], Any] = {
    ("torch._utils", "_rebuild_tensor_v2"): _rebuild_tensor,
    ("torch.jit._pickle", "build_intlist"): _build_intlist,
    ("collections", "OrderedDict"): collections.OrderedDict,
}


class ScriptUnpickler(RestrictedUnpickler):
    """`data.pkl` of a TorchScript archive: script modules as inert records, storages from the zip by key.
    BUILD is checked as in `RestrictedUnpickler` (it may only fill records, dicts and numpy values)."""

    def __init__(self, file, archive: zipfile.ZipFile, prefix: str):
        super().__init__(file)
        self.archive, self.prefix = archive, prefix
        self.storages: dict[str, Storage] = {}

    def find_class(self, module: str, name: str):
        if module.startswith("__torch__") and _SCRIPT_CLASS.fullmatch(module) and _NAME.fullmatch(name):
            return _module_record(name)
        if module == "torch" and name in _STORAGE_DTYPES:
            return StorageType(name)
        if (module, name) in _ALLOWED:
            return _ALLOWED[(module, name)]
        raise CheckpointError(
            f"refusing to load: the archive references {module}.{name}; only script modules, tensors and int "
            "lists are accepted (nothing is executed)"
        )

    def persistent_load(self, pid):
        if not (isinstance(pid, tuple) and len(pid) == 5 and pid[0] == "storage"):
            raise CheckpointError("refusing to load: the archive uses a persistent id that is not a storage")
        _, kind, key, _location, numel = pid
        if not isinstance(kind, StorageType) or not isinstance(key, str) or not key.isdigit():
            raise CheckpointError("refusing to load: a storage of the archive has a malformed id")
        if not isinstance(numel, int) or numel < 0:
            raise CheckpointError(f"storage {key} of the archive has a malformed length")
        if key not in self.storages:
            member = f"{self.prefix}data/{key}"
            nbytes = numel * torch.empty((), dtype=kind.dtype).element_size()
            try:
                info = self.archive.getinfo(member)
            except KeyError:
                raise CheckpointError(f"the archive has no {member}") from None
            if info.file_size != nbytes:
                raise CheckpointError(f"{member} holds {info.file_size} bytes; its tensor needs {nbytes}")
            data = bytearray(self.archive.read(member))
            flat = torch.frombuffer(data, dtype=kind.dtype) if nbytes else torch.empty(0, dtype=kind.dtype)
            self.storages[key] = Storage(flat)
        return self.storages[key]


def _archive_prefix(archive: zipfile.ZipFile, path: Path) -> str:
    tops = [n[: -len("data.pkl")] for n in archive.namelist() if n.endswith("/data.pkl") and n.count("/") == 1]
    if len(tops) != 1:
        raise CheckpointError(f"{path} is not a TorchScript archive (no single <name>/data.pkl inside)")
    return tops[0]


def _walk(record: ModuleRecord, prefix: str, tensors: dict, attributes: dict) -> None:
    for name, value in record.state.items():
        if name in _SKIPPED_ATTRIBUTES:
            continue
        key = prefix + name
        if isinstance(value, ModuleRecord):
            _walk(value, key + ".", tensors, attributes)
        elif isinstance(value, torch.Tensor):
            tensors[key] = value
        elif (
            value is None
            or isinstance(value, (bool, int, float, str))
            or (isinstance(value, list) and all(isinstance(v, int) for v in value))
        ):
            attributes[key] = value
        else:
            raise CheckpointError(f"{key} in the archive is a {type(value).__name__}, not a tensor or a number")


def read_script_module(path: str | os.PathLike) -> tuple[str, dict[str, torch.Tensor], dict[str, Any]]:
    """A TorchScript archive as data: (the top module's class name, its tensors by dotted name, its plain
    attributes -- ints, int lists, floats, strings, None -- by dotted name). Raises CheckpointError on anything
    that is not a script module tree of tensors and numbers."""
    path = Path(path)
    try:
        with zipfile.ZipFile(path) as archive:
            prefix = _archive_prefix(archive, path)
            with archive.open(prefix + "data.pkl") as f:
                top = ScriptUnpickler(f, archive, prefix).load()
    except CheckpointError:
        raise
    except (OSError, zipfile.BadZipFile) as exc:
        raise CheckpointError(f"{path} is not a readable TorchScript archive: {exc}") from exc
    except Exception as exc:  # a corrupt or foreign pickle inside: say so, never a traceback
        raise CheckpointError(f"{path} is not a readable TorchScript archive: {type(exc).__name__}: {exc}") from exc
    if not isinstance(top, ModuleRecord):
        raise CheckpointError(f"{path} holds a {type(top).__name__}, not a script module")
    tensors: dict[str, torch.Tensor] = {}
    attributes: dict[str, Any] = {}
    _walk(top, "", tensors, attributes)
    return top.torch_name, tensors, attributes
