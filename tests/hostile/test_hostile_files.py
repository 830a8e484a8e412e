"""Hostile model files, EG3D pickles, face-parser files and face files: each refused in one line before
anything is allocated -- the cases run under a memory cap, so an allocation a file asks for blindly
fails the case -- with the old output byte for byte and nothing left beside it."""

from __future__ import annotations

import collections
import io
import json
import pickle

import pytest
import torch
from safetensors.torch import save, save_file

from nfe_engine.formats.model_file import FORMAT_VERSION, MODEL_FORMAT
from nfe_engine.model.config import PRESETS
from nfe_engine.model.generator import TriPlaneGenerator
from nfe_engine.networks.face_parser import BiSeNet

from ..eg3d_pickle_writer import Persistent, _install_fake_modules
from .conftest import TINY, capped_cli, leftovers, memory_cap, old_files, snapshot

# ---------------------------------------------------------------------------------------------- model files
SIZES = [
    "synthesis.resolution",
    "synthesis.channel_base",
    "synthesis.channel_max",
    "superresolution.input_resolution",
    "rendering.neural_rendering_resolution",
    "rendering.depth_resolution",
    "rendering.depth_resolution_importance",
    "mapping.num_layers",
    "mapping.z_dim",
    "mapping.w_dim",
    "decoder_hidden",
]
BAD_SIZES = {"negative": -1, "string": "64", "float": 64.5, "huge": 10**9, "bool": True, "null": None}


def _set(raw: dict, dotted: str, value) -> dict:
    *parents, last = dotted.split(".")
    target = raw
    for part in parents:
        target = target[part]
    target[last] = value
    return raw


def _both(*pairs):
    def mutate(raw):
        for dotted, value in pairs:
            _set(raw, dotted, value)
        return raw

    return mutate


CONFIG_CASES = {
    **{f"{field}={label}": (_both((field, value)), field) for field in SIZES for label, value in BAD_SIZES.items()},
    "resolution not a power of two": (_both(("synthesis.resolution", 100)), "synthesis.resolution"),
    "SR channels huge": (_both(("superresolution.block_channels", [10**9, 32])), "block_channels.0"),
    "SR channels a string": (_both(("superresolution.block_channels", "ab")), "block_channels.0"),
    "SR channels one": (_both(("superresolution.block_channels", [32])), "block_channels"),
    "camera pivot NaN": (_both(("rendering.camera_pivot", [0, float("nan"), 0])), "camera_pivot.1"),
    "ray start after end": (_both(("rendering.ray_start", 4.0)), "ray_start"),
    "focal negative": (_both(("rendering.focal", -1.0)), "rendering.focal"),
    "clamp a string": (_both(("synthesis.conv_clamp", "256")), "conv_clamp"),
    "noise mode unknown": (_both(("superresolution.noise_mode", "loud")), "noise_mode"),
    "decoder variant unknown": (_both(("decoder_variant", "other")), "decoder variant"),
    "flag a string": (_both(("disentangled", "yes")), "disentangled"),
    "memory: rays": (
        _both(
            ("rendering.neural_rendering_resolution", 512),
            ("rendering.depth_resolution", 512),
            ("rendering.depth_resolution_importance", 512),
        ),
        "GiB",
    ),
    "memory: super-resolution": (
        _both(("superresolution.input_resolution", 1024), ("superresolution.block_channels", [2048, 2048])),
        "GiB",
    ),
    "memory: synthesis": (
        _both(("synthesis.resolution", 2048), ("synthesis.channel_base", 2**20), ("synthesis.channel_max", 2048)),
        "GiB",
    ),
    "section missing": (lambda raw: {k: v for k, v in raw.items() if k != "rendering"}, "lacks 'rendering'"),
    "section a list": (_both(("mapping", [1, 2])), "model config is not valid"),
    "config a list": (lambda raw: [raw], "model config is not valid"),
    "unknown field": (_both(("rendering.depth", 3)), "model config is not valid"),
}


def _model_file(path, config_text: str, tensors: dict | None = None):
    meta = {"format": MODEL_FORMAT, "format_version": FORMAT_VERSION, "config": config_text, "source": "hostile"}
    path.write_bytes(save(tensors or {}, metadata=meta))  # the config is refused before any tensor is read
    return path


@pytest.mark.parametrize("case", sorted(CONFIG_CASES))
def test_model_config_is_bounded_before_anything_is_built(nfe, tmp_path, case):
    mutate, needle = CONFIG_CASES[case]
    raw = json.loads(PRESETS["tiny"].to_json())
    model = _model_file(tmp_path / "bad.safetensors", json.dumps(mutate(raw)))
    before = old_files(tmp_path, "out/keep.nfe")
    with memory_cap():
        line = nfe("generate", "--model", model, "--seed", "1", "--out", tmp_path / "out/keep.nfe").assert_one_line(
            needle
        )
    assert "accepted" in line or "lacks" in line or "not valid" in line, line
    assert snapshot(tmp_path) == {**before, "bad.safetensors": model.read_bytes()} and not leftovers(tmp_path)


@pytest.fixture(scope="module")
def tiny_state():
    torch.manual_seed(0)
    return {k: v.contiguous() for k, v in TriPlaneGenerator(PRESETS["tiny"]).state_dict().items()}


def _spoiled(state: dict, how: str) -> dict:
    state = dict(state)
    name = next(k for k, v in state.items() if v.is_floating_point() and v.numel() > 4)
    if how == "nan":
        state[name] = state[name].clone().view(-1).index_fill(0, torch.tensor([1]), float("nan")).view_as(state[name])
    elif how == "inf":
        state[name] = torch.full_like(state[name], float("inf"))
    elif how == "shape":
        state[name] = state[name].reshape(-1)[:-1].clone()
    elif how == "missing":
        del state[name]
    return state


@pytest.mark.parametrize(
    "how,needle", [("nan", "NaN"), ("inf", "NaN or infinite"), ("shape", "wrong shape"), ("missing", "missing")]
)
def test_model_weights_are_checked_before_use(nfe, tmp_path, tiny_state, how, needle):
    model = _model_file(tmp_path / "bad.safetensors", PRESETS["tiny"].to_json(), _spoiled(tiny_state, how))
    before = old_files(tmp_path, "out/keep.nfe")
    with memory_cap():
        nfe("generate", "--model", model, "--seed", "1", "--out", tmp_path / "out/keep.nfe").assert_one_line(needle)
    assert snapshot(tmp_path) == {**before, "bad.safetensors": model.read_bytes()} and not leftovers(tmp_path)


def test_model_config_over_budget_is_refused_in_a_capped_process(tmp_path):
    """As a user runs it: a child process with a capped address space, a model file of a few hundred bytes
    that asks for tens of gigabytes."""
    raw = _both(("superresolution.input_resolution", 1024), ("superresolution.block_channels", [2048, 2048]))(
        json.loads(PRESETS["tiny"].to_json())
    )
    model = _model_file(tmp_path / "bad.safetensors", json.dumps(raw))
    before = old_files(tmp_path, "keep.nfe")
    capped_cli("generate", "--model", model, "--seed", "1", "--out", tmp_path / "keep.nfe").assert_one_line("GiB")
    assert snapshot(tmp_path) == {**before, "bad.safetensors": model.read_bytes()} and not leftovers(tmp_path)


# ---------------------------------------------------------------------------------------------- EG3D pickles
class Tensor:
    """Pickles as torch's own tensor rebuild over a storage of `length` floats, with any layout."""

    def __init__(self, size, stride, offset=0, length=4):
        self.size, self.stride, self.offset, self.length = size, stride, offset, length

    def __reduce__(self):
        storage = torch.zeros(self.length)._typed_storage()  # as pickle stores a tensor: a typed storage
        return torch._utils._rebuild_tensor_v2, (
            storage,
            self.offset,
            self.size,
            self.stride,
            False,
            collections.OrderedDict(),
        )


class NumpyArray:
    def __init__(self, shape):
        self.shape = shape

    def __reduce__(self):
        import numpy as np

        reconstruct = np.zeros(1).__reduce__()[0]  # numpy's own, under its 1.x or 2.x module name
        return reconstruct, (np.ndarray, self.shape, b"b")


def _generator_pickle(path, parameters=None, **settings):
    _install_fake_modules()
    state = {
        "_parameters": collections.OrderedDict(parameters or {}),
        "_buffers": collections.OrderedDict(),
        "_modules": collections.OrderedDict(),
        "_init_kwargs": {},
        **settings,
    }
    with open(path, "wb") as f:
        pickle.dump({"G_ema": Persistent("training.triplane.TriPlaneGenerator", state)}, f)
    return path


PICKLE_CASES = {
    "zero stride, 2^40 elements": (dict(parameters={"w": Tensor((2**20, 2**20), (0, 0))}), "elements"),
    "zero stride, repeats its storage": (dict(parameters={"w": Tensor((2**14, 2**14), (0, 0))}), "repeats"),
    "reaches past its storage": (dict(parameters={"w": Tensor((4, 4), (4, 1))}), "outside"),
    "offset past its storage": (dict(parameters={"w": Tensor((2,), (1,), offset=10**12)}), "outside"),
    "negative stride": (dict(parameters={"w": Tensor((2,), (-1,))}), "negative"),
    "negative size": (dict(parameters={"w": Tensor((-2,), (1,))}), "negative"),
    "stride shorter than size": (dict(parameters={"w": Tensor((2, 2), (1,))}), "malformed"),
    "size of strings": (dict(parameters={"w": Tensor(("2",), (1,))}), "malformed"),
    "nine dimensions": (dict(parameters={"w": Tensor((1,) * 9, (1,) * 9)}), "malformed"),
    "numpy array of 2^60": (dict(parameters={}, extra=NumpyArray((2**30, 2**30))), "numpy"),
    "neural resolution huge": (dict(neural_rendering_resolution=10**6), "neural_rendering_resolution"),
    "neural resolution a string": (dict(neural_rendering_resolution="big"), "wrong type"),
    "depth samples huge": (dict(rendering_kwargs={"depth_resolution": 10**6}), "depth_resolution"),
    "depth samples negative": (dict(rendering_kwargs={"depth_resolution": -5}), "depth_resolution"),
    "ray start a list": (dict(rendering_kwargs={"ray_start": [1, 2]}), "wrong type"),
    "radius NaN": (dict(rendering_kwargs={"avg_camera_radius": float("nan")}), "camera_radius"),
}


@pytest.mark.parametrize("case", sorted(PICKLE_CASES))
def test_pickled_tensors_and_settings_are_checked_before_they_are_materialised(nfe, tmp_path, case):
    settings, needle = PICKLE_CASES[case]
    bad = _generator_pickle(tmp_path / "bad.pkl", **settings)
    before = old_files(tmp_path, "out/old.safetensors")
    with memory_cap():
        nfe("convert", bad, tmp_path / "out").assert_one_line(needle)
    assert snapshot(tmp_path) == {**before, "bad.pkl": bad.read_bytes()} and not leftovers(tmp_path)


def test_zero_stride_pickle_is_refused_in_a_capped_process(tmp_path):
    """The 576-byte pickle that made `convert` clone 40 GB, as a user runs it."""
    bad = _generator_pickle(tmp_path / "bad.pkl", parameters={"w": Tensor((2**17, 2**17), (0, 0))})
    capped_cli("convert", bad, tmp_path / "out").assert_one_line("elements")
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())


# ---------------------------------------------------------------------------------------------- parser files
PARSER_META = {"format": "nfe-parser", "n_classes": "15", "width": "0.25", "input_size": "256", "detail": "0"}
PARSER_META_CASES = {
    **{f"{key} missing": ({key: None}, key) for key in ("n_classes", "width", "input_size")},
    "format missing": ({"format": None}, "not a face-parser file"),
    "width 500": ({"width": "500"}, "width"),
    "width negative": ({"width": "-1"}, "width"),
    "width a word": ({"width": "wide"}, "width"),
    "width NaN": ({"width": "nan"}, "width"),
    "width infinite": ({"width": "inf"}, "width"),
    "input size huge": ({"input_size": str(10**7)}, "input_size"),
    "input size zero": ({"input_size": "0"}, "input_size"),
    "input size a float": ({"input_size": "256.5"}, "input_size"),
    "classes 7": ({"n_classes": "7"}, "classes"),
    "classes huge": ({"n_classes": str(10**9)}, "n_classes"),
    "detail 9": ({"detail": "9"}, "detail level"),
}


def _parser_file(path, changes: dict, tensors=None):
    meta = {k: v for k, v in {**PARSER_META, **changes}.items() if v is not None}
    path.write_bytes(save(tensors or {}, metadata=meta))
    return path


@pytest.fixture(scope="module")
def parser_state():
    torch.manual_seed(0)
    return {k: v.contiguous() for k, v in BiSeNet(15, 0.25).state_dict().items()}


def _segment(nfe, tmp_path, photo_file, parser, *needles):
    before = old_files(tmp_path, "out/keep.png")
    inputs = {p.name: p.read_bytes() for p in tmp_path.iterdir() if p.is_file()}
    with memory_cap():
        nfe("segment", photo_file, "--parser", parser, "--out", tmp_path / "out/keep.png").assert_one_line(*needles)
    assert snapshot(tmp_path) == {**before, **inputs} and not leftovers(tmp_path)


@pytest.mark.parametrize("case", sorted(PARSER_META_CASES))
def test_parser_metadata_is_bounded_before_the_network_is_built(nfe, tmp_path, photo_file, case):
    changes, needle = PARSER_META_CASES[case]
    _segment(nfe, tmp_path, photo_file, _parser_file(tmp_path / "parser.safetensors", changes), needle)


@pytest.mark.parametrize("how,needle", [("nan", "NaN"), ("shape", "wrong shape"), ("missing", "missing")])
def test_parser_weights_are_checked(nfe, tmp_path, photo_file, parser_state, how, needle):
    parser = _parser_file(tmp_path / "parser.safetensors", {}, _spoiled(parser_state, how))
    _segment(nfe, tmp_path, photo_file, parser, needle)


@pytest.mark.parametrize(
    "name,content,needle",
    [
        ("parser.safetensors", b"this is a text file, not a parser\n" * 40, "not a face-parser file"),
        ("parser.safetensors", b"", "not a face-parser file"),
        ("parser.pth", b"this is a text file\n", "not a readable PyTorch state dict"),
    ],
)
def test_a_foreign_file_as_parser_is_one_line(nfe, tmp_path, photo_file, name, content, needle):
    (tmp_path / name).write_bytes(content)
    _segment(nfe, tmp_path, photo_file, tmp_path / name, needle)


def _pth(path, obj):
    buffer = io.BytesIO()
    torch.save(obj, buffer)
    path.write_bytes(buffer.getvalue())
    return path


@pytest.mark.parametrize(
    "obj,needle",
    [
        ({"foo": torch.zeros(1)}, "does not match the public BiSeNet"),
        ([torch.zeros(1)], "not the weights of"),
        ({"cp.resnet.conv1.weight": "text"}, "not tensors"),
    ],
)
def test_public_parser_file_is_checked(nfe, tmp_path, photo_file, obj, needle):
    _segment(nfe, tmp_path, photo_file, _pth(tmp_path / "79999_iter.pth", obj), needle)


# ---------------------------------------------------------------------------------------------- face files
def _face_variant(face_file, path, ws=None, std=None, tuning=None):
    from safetensors import safe_open

    with safe_open(str(face_file), framework="pt") as f:
        meta = dict(f.metadata())
        tensors = {k: f.get_tensor(k) for k in f.keys()}
    if ws is not None:
        tensors["ws"] = torch.full_like(tensors["ws"], ws)
    if std is not None:
        tensors["appearance_std"] = torch.full_like(tensors["appearance_std"], std)
    if tuning is not None:
        meta["tuning"] = path.name.removesuffix(".nfe") + ".tuning.safetensors"
        save_file(tuning, str(path.with_name(meta["tuning"])), metadata={"format": "nfe-tuning"})
    save_file(tensors, str(path), metadata=meta)
    return path


FACE_CASES = {
    "latent 3e38": (dict(ws=3e38), "accepted: at most"),
    "latent -1e5": (dict(ws=-1e5), "accepted: at most"),
    "appearance 1e30": (dict(std=1e30), "appearance_std"),
    "tuning NaN": (dict(tuning={"w": torch.tensor([float("nan"), 0.0])}), "NaN"),
    "tuning infinite": (dict(tuning={"w": torch.tensor([float("inf")])}), "NaN or infinite"),
    "tuning huge": (dict(tuning={"w": torch.tensor([1e20])}), "accepted: at most"),
    "tuning of integers": (dict(tuning={"w": torch.tensor([1, 2])}), "not a tensor of numbers"),
}


@pytest.mark.parametrize("case", sorted(FACE_CASES))
def test_face_values_are_finite_and_bounded(nfe, tmp_path, face_file, case):
    changes, needle = FACE_CASES[case]
    face = _face_variant(face_file, tmp_path / "bad.nfe", **changes)
    inputs = snapshot(tmp_path)
    before = old_files(tmp_path, "out/keep.png")
    nfe("render", *TINY, face, "--out", tmp_path / "out/keep.png").assert_one_line(needle)
    assert snapshot(tmp_path) == {**before, **inputs} and not leftovers(tmp_path)
