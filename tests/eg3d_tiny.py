"""A small EG3D-config model (tiny's shapes, EG3D's one decoder, no labels) with a surface to mesh.

Random weights render a see-through fog whose raw density never reaches EG3D's level 10. Here the density
output of the decoder is set, for one face, to k * (sigma - its 90th percentile in the box) + 10: the same
field, steepened, so that a tenth of the box is inside the level-10 surface and the face renders opaque
there. The planes (and so the faces) are those of the random weights.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from nfe_engine.engine import Engine
from nfe_engine.formats.model_file import save_model
from nfe_engine.mesh import grid
from nfe_engine.model.config import preset
from nfe_engine.model.generator import TriPlaneGenerator

SEED = 1  # the face whose density gets the surface
STEEPNESS = 40.0


def eg3d_tiny(surface: bool = True, init_seed: int = 0) -> TriPlaneGenerator:
    torch.manual_seed(init_seed)
    g = TriPlaneGenerator(dataclasses.replace(preset("tiny"), name="tiny_eg3d", disentangled=False)).eval()
    if surface:
        engine = Engine(g, "eg3d_tiny:calibration", torch.device("cpu"), precision="fp32")
        face = engine.generate(seed=SEED)
        normalised, _ = engine._synthesise(face.ws)
        field = g.field(normalised, face.appearance)
        with torch.no_grad():
            sigma = grid.dense_grid(lambda p: field.density(p[None])[0, :, 0], 32)
            p90 = float(np.percentile(sigma, 90))
            last = g.decoder.net[2]  # FC(64, 1 + 32): row 0 is the raw density
            last.weight[0] *= STEEPNESS
            last.bias[0] = STEEPNESS * (last.bias[0] - p90 / last.bias_gain) + 10.0 / last.bias_gain
    return g.requires_grad_(False)


def eg3d_tiny_file(path, surface: bool = True) -> str:
    """The model written as a model file (what `--model PATH` and the worker's `load` take)."""
    save_model(path, eg3d_tiny(surface), source="tests/eg3d_tiny.py", model_id="tiny_eg3d:test")
    return str(path)
