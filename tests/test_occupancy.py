"""Empty space skipped: renders through a face's occupancy grid against the full renders of the default model."""

import numpy as np
import pytest
import torch

from nfe_engine.camera import Camera
from nfe_engine.engine import Engine
from nfe_engine.rendering.occupancy import GRID_RESOLUTION, OccupancyGrid, SparseField

SEEDS = (900_003, 900_011)
TOLERANCE = 1e-3  # the most a pixel's colour, opacity or depth may move


@pytest.fixture(scope="module")
def engine():
    return Engine.load("default", precision="fp32")


def _field(engine, seeds):
    faces = [engine.generate(s) for s in seeds]
    ws = torch.cat([f.ws for f in faces])
    normalised, stats = engine.generator.normalised_planes(ws)
    return engine.generator.field(normalised, stats)


def _render(engine, field, yaw):
    cam = Camera.orbit(yaw, 5.0)
    n = field.planes.shape[0]
    c2w = torch.from_numpy(cam.cam2world)[None].expand(n, -1, -1)
    k = torch.from_numpy(cam.intrinsics)[None].expand(n, -1, -1)
    with torch.no_grad():
        return engine.generator.render_field(field, c2w, k, jitter=False)


def _assert_close(full, sparse):
    for name in ("rgb_raw", "opacity"):
        assert (full[name] - sparse[name]).abs().max() < TOLERANCE, name
    opaque = full["opacity"] > 0.5
    assert (full["depth"] - sparse["depth"])[opaque].abs().max() < TOLERANCE
    assert torch.equal(full["logits"].argmax(1), sparse["logits"].argmax(1))


def test_a_sparse_render_matches_the_full_one_in_a_batch(engine):
    field = _field(engine, SEEDS)
    grid = engine.generator.occupancy_grid(field)
    assert grid.occupied.shape == (2, GRID_RESOLUTION, GRID_RESOLUTION, GRID_RESOLUTION)
    assert 0.1 < grid.share() < 0.4  # a head leaves most of the box empty
    for yaw in (0.0, 35.0):
        _assert_close(_render(engine, field, yaw), _render(engine, SparseField(field, grid), yaw))


def test_points_out_of_the_box_are_decoded_and_an_empty_grid_decodes_nothing(engine):
    field = _field(engine, SEEDS[:1])
    empty = OccupancyGrid(torch.zeros(1, 4, 4, 4, dtype=torch.bool), 1.0)
    pts = torch.tensor([[[0.0, 0.0, 0.0], [0.7, 0.0, 0.0], [0.0, -0.51, 0.2]]])
    assert empty.lookup(pts).tolist() == [[False, True, True]]
    sigma, feats = SparseField(field, empty)(pts)
    full_sigma, full_feats = field(pts)
    assert torch.allclose(sigma[0, 1:], full_sigma[0, 1:]) and torch.allclose(feats[0, 1:], full_feats[0, 1:])
    assert sigma[0, 0, 0] == SparseField.EMPTY_SIGMA and not feats[0, 0].any()


def test_the_engine_skips_empty_space_where_it_pays_and_renders_the_same(engine):
    face = engine.generate(SEEDS[0])
    cam = Camera.orbit(20.0, 0.0)
    engine._grids.clear()
    engine.render(face, cam, 128, ("rgb",), jitter=False)  # 32² x 48 samples: fewer than the grid's 64³ cells
    assert not engine._grids
    outputs = ("rgb", "depth", "opacity")
    full = engine.render(face, cam, 128, outputs, jitter=False, neural_resolution=128, skip_empty=False)
    assert not engine._grids
    sparse = engine.render(face, cam, 128, outputs, jitter=False, neural_resolution=128)  # 128² x 48: built
    assert [type(g) for g in engine._grids.values()] == [OccupancyGrid]
    again = engine.render(face, cam, 128, outputs, jitter=False, neural_resolution=128)  # the kept grid
    assert len(engine._grids) == 1 and np.array_equal(again["rgb"], sparse["rgb"])
    assert np.abs(sparse["rgb"] - full["rgb"]).max() < 2 * TOLERANCE
    assert np.abs(sparse["opacity"] - full["opacity"]).max() < TOLERANCE
