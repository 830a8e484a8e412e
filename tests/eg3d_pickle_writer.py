"""Writes network pickles in the layout of EG3D's `torch_utils.persistence`, for the import tests.

The official modules are not available (and must not be): fake `torch_utils.persistence` and
`dnnlib.util` modules give pickle the global names the real files reference.
"""

from __future__ import annotations

import collections
import pickle
import sys
import types

import numpy as np
import torch
from torch import nn

MODULE_SRC = "import torch\n# class source the official loader would execute\n"
CLASS_NAMES = {
    "TriPlaneGenerator": "training.triplane.TriPlaneGenerator",
    "Backbone": "training.networks_stylegan2.Generator",
    "MappingNetwork": "training.networks_stylegan2.MappingNetwork",
    "SynthesisNetwork": "training.networks_stylegan2.SynthesisNetwork",
    "SynthesisBlock": "training.networks_stylegan2.SynthesisBlock",
    "SynthesisLayer": "training.networks_stylegan2.SynthesisLayer",
    "ToRGBLayer": "training.networks_stylegan2.ToRGBLayer",
    "FullyConnectedLayer": "training.networks_stylegan2.FullyConnectedLayer",
    "Superresolution": "training.superresolution.SuperresolutionHybrid8XDC",
}
# Not persistent in the official code: pickled by plain global name.
PLAIN_NAMES = {
    "OSGDecoder": ("training.triplane", "OSGDecoder"),
    "DisentangledDecoder": ("training.triplane", "DisentangledOSGDecoder"),
}


def _plain_class(module: str, name: str) -> type:
    parts = module.split(".")
    for i in range(1, len(parts) + 1):  # parents first: pickle imports the dotted name
        sys.modules.setdefault(".".join(parts[:i]), types.ModuleType(".".join(parts[:i])))
    mod = sys.modules[module]
    if not hasattr(mod, name):
        cls = type(name, (), {"__module__": module, "__qualname__": name})
        setattr(mod, name, cls)
    return getattr(mod, name)


def _plain(module: str, name: str, state: dict):
    obj = _plain_class(module, name).__new__(_plain_class(module, name))
    obj.__dict__.update(state)
    return obj


def _module_state(params=None, buffers=None, children=None) -> dict:
    return {
        "training": False,
        "_parameters": params or collections.OrderedDict(),
        "_buffers": buffers or collections.OrderedDict(),
        "_non_persistent_buffers_set": set(),
        "_modules": children or collections.OrderedDict(),
        "_init_args": (),
        "_init_kwargs": {},
    }


def _install_fake_modules():
    if "torch_utils.persistence" in sys.modules:
        return sys.modules["torch_utils.persistence"], sys.modules["dnnlib.util"]
    persistence = types.ModuleType("torch_utils.persistence")

    def _reconstruct_persistent_obj(meta):  # pragma: no cover - only its name is pickled
        raise RuntimeError("the fake persistence module is for writing only")

    _reconstruct_persistent_obj.__module__ = "torch_utils.persistence"
    _reconstruct_persistent_obj.__qualname__ = "_reconstruct_persistent_obj"
    persistence._reconstruct_persistent_obj = _reconstruct_persistent_obj
    util = types.ModuleType("dnnlib.util")

    class EasyDict(dict):
        pass

    EasyDict.__module__ = "dnnlib.util"
    EasyDict.__qualname__ = "EasyDict"
    util.EasyDict = EasyDict
    for name, mod in (
        ("torch_utils", types.ModuleType("torch_utils")),
        ("torch_utils.persistence", persistence),
        ("dnnlib", types.ModuleType("dnnlib")),
        ("dnnlib.util", util),
    ):
        sys.modules[name] = mod
    return persistence, util


class Persistent:
    """Pickles as `_reconstruct_persistent_obj(meta)`, exactly as a persistent EG3D object does."""

    def __init__(self, class_name: str, state: dict, module_src: str = MODULE_SRC):
        self.class_name, self.state, self.module_src = class_name, state, module_src

    def __reduce__(self):
        persistence, _ = _install_fake_modules()
        meta = dict(type="class", version=6, module_src=self.module_src, class_name=self.class_name, state=self.state)
        return (persistence._reconstruct_persistent_obj, (meta,))


def to_persistent(module: nn.Module, module_src: str = MODULE_SRC, extra_state: dict | None = None):
    """Our module tree -> EG3D's pickled layout: persistent records, with real torch.nn containers inside."""
    children = collections.OrderedDict((k, to_persistent(v, module_src)) for k, v in module._modules.items())
    kind = type(module).__name__
    if kind == "TriPlaneGenerator":  # the official generator also holds its (parameter-free) renderer
        marcher = _plain("training.volumetric_rendering.ray_marcher", "MipRayMarcher2", _module_state())
        renderer = _plain(
            "training.volumetric_rendering.renderer",
            "ImportanceRenderer",
            {**_module_state(children=collections.OrderedDict(ray_marcher=marcher)), "plane_axes": torch.eye(3)},
        )
        sampler = _plain("training.volumetric_rendering.ray_sampler", "RaySampler", _module_state())
        children = collections.OrderedDict([("renderer", renderer), ("ray_sampler", sampler), *children.items()])
    if kind not in CLASS_NAMES and kind not in PLAIN_NAMES:  # nn.Sequential, nn.Softplus: pickled as the real classes
        clone = type(module)() if not isinstance(module, nn.Softplus) else nn.Softplus()
        clone.__dict__["_modules"] = children
        return clone
    params = collections.OrderedDict(
        (k, nn.Parameter(v.detach().clone(), requires_grad=False)) for k, v in module._parameters.items()
    )
    buffers = collections.OrderedDict((k, v.detach().clone()) for k, v in module._buffers.items())
    state = _module_state(params, buffers, children)
    if kind in PLAIN_NAMES:
        return _plain(*PLAIN_NAMES[kind], state)
    if hasattr(module, "weight_gain"):
        state["weight_gain"] = np.float64(module.weight_gain)  # numpy scalars appear in real pickles
    state.update(extra_state or {})
    return Persistent(CLASS_NAMES[type(module).__name__], state, module_src)


def write_network_pickle(
    path, generator, neural_rendering_resolution=128, module_src: str = MODULE_SRC, extra_entries=None
):
    _, util = _install_fake_modules()
    rk = util.EasyDict(
        depth_resolution=48,
        depth_resolution_importance=48,
        ray_start=2.25,
        ray_end=3.3,
        box_warp=1,
        avg_camera_radius=2.7,
        avg_camera_pivot=[0, 0, 0.2],
        c_scale=1.0,
        c_gen_conditioning_zero=False,
        superresolution_module="training.superresolution.SuperresolutionHybrid8XDC",
    )
    extra = {
        "neural_rendering_resolution": neural_rendering_resolution,
        "rendering_kwargs": rk,
        "_init_kwargs": {
            "z_dim": 512,
            "c_dim": 25,
            "w_dim": 512,
            "rendering_kwargs": rk,
            "conv_clamp": None,
            "sr_num_fp16_res": 4,
        },
    }
    data = {
        "G_ema": to_persistent(generator, module_src, extra),
        "D": Persistent("training.dual_discriminator.DualDiscriminator", {}),
        "training_set_kwargs": util.EasyDict(resolution=512),
        "augment_pipe": None,
    }
    data.update(extra_entries or {})
    with open(path, "wb") as f:
        pickle.dump(data, f)
