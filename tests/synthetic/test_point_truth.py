"""The world's 3-D truth at points: inside of closed and open parts, agreement with the world's renders,
the cache's budget, stale and corrupt chunks, and the signed distance of points near the surface and in the box."""

import dataclasses

import igl
import numpy as np
import pytest
import torch
import trimesh

from nfe_engine.camera import Camera
from nfe_engine.errors import NFEError
from nfe_engine.labels import label_index
from nfe_engine.rendering.rays import pixel_rays
from nfe_engine.synthetic import point_truth
from nfe_engine.synthetic.point_truth import (
    BAND,
    FREE,
    INSIDE,
    SHELL,
    Inside,
    PointSet,
    box_points,
    build_point_set,
    head_truth,
)
from nfe_engine.synthetic.world import SyntheticWorld

SEED = 900_003  # a held-out head
SMALL = PointSet(SEED, 1, surface=1024, near=1024, grid=32, band=1024)


@pytest.fixture(scope="module")
def world():
    return SyntheticWorld()


@pytest.fixture(scope="module")
def scene(world):
    return world.scenes([SyntheticWorld.params(seed=SEED)])[0]


@pytest.fixture(scope="module")
def truth(scene):
    return head_truth(scene, SMALL, np.random.default_rng(0))


def test_closed_parts_by_winding_number_open_parts_by_a_shell():
    ball = trimesh.creation.icosphere(subdivisions=3, radius=0.1)
    sheet = trimesh.Trimesh(
        [[0.3, -0.1, -0.1], [0.3, 0.1, -0.1], [0.3, 0.1, 0.1], [0.3, -0.1, 0.1]], [[0, 1, 2], [0, 2, 3]]
    )
    v = np.concatenate([ball.vertices, sheet.vertices])
    f = np.concatenate([ball.faces, sheet.faces + len(ball.vertices)])
    inside = Inside(v, f, (len(ball.faces), len(sheet.faces)))
    q = np.array(
        [
            [0.0, 0.0, 0.0],  # the ball's centre
            [0.09, 0.0, 0.0],  # just inside its surface
            [0.11, 0.0, 0.0],  # just outside
            [0.3 + SHELL / 2, 0.0, 0.0],  # within the sheet's shell, either side
            [0.3 - SHELL / 2, 0.05, 0.0],
            [0.3 + 2 * SHELL, 0.0, 0.0],  # beyond it
            [0.3, 0.15, 0.0],  # in the sheet's plane, past its edge
        ]
    )
    assert inside(q).tolist() == [True, True, False, True, True, False, False]
    assert inside(q, shells=False).tolist() == [True, True, False, False, False, False, False]


def test_surface_points_lie_on_the_world_visible_and_labelled(scene, truth):
    pos = truth["surface_pos"].astype(np.float64)
    v, f = scene.vertices.numpy().astype(np.float64), scene.faces.numpy().astype(np.int64)
    dist = np.sqrt(igl.point_mesh_squared_distance(pos, v, f)[0])
    assert np.quantile(dist, 0.99) < 2e-3  # on a triangle, up to float16 storage
    normal = truth["surface_normal"].astype(np.float64) / 127
    assert np.allclose(np.linalg.norm(normal, axis=1), 1, atol=0.02)
    inside = Inside(scene.vertices.numpy(), scene.faces.numpy(), scene.part_faces)
    assert (~inside(pos + point_truth.VISIBLE_OFFSET * normal)).mean() > 0.97  # the normal faces free space
    labels = set(np.unique(truth["surface_label"]).tolist())
    assert {label_index("skin"), label_index("nose"), label_index("hair")} <= labels
    assert truth["surface_rgb"].dtype == np.uint8 and truth["surface_rgb"].std() > 10


def test_near_and_box_points_carry_the_signed_distance_of_the_occupancy(scene, truth):
    inside = Inside(scene.vertices.numpy(), scene.faces.numpy(), scene.part_faces)
    near, sdf = truth["near_pos"].astype(np.float64), truth["near_sdf"].astype(np.float64)
    assert 0.2 < (sdf < 0).mean() < 0.8  # both sides of the surface
    assert (inside(near) == (sdf < 0)).mean() > 0.99  # float16 storage moves a few across
    on = truth["surface_pos"].astype(np.float64)
    assert np.abs(inside.signed_distance(on)).max() < point_truth.SHELL + 1e-3  # zero on the closed parts
    out = on + 0.02 * truth["surface_normal"].astype(np.float64) / 127  # a step out into free space
    assert np.median(inside.signed_distance(out)) > 0.015
    assert set(np.unique(truth["grid"]).tolist()) == {FREE, INSIDE, BAND}
    band = truth["band_pos"].astype(np.float64)
    assert (inside(band) == (truth["band_sdf"] < 0)).mean() > 0.99 and np.abs(truth["band_sdf"]).max() < 0.2
    one = {k: v[None] for k, v in truth.items()}
    pts, sdf = box_points(one, np.array([0]), 4000, np.random.default_rng(1))
    assert pts.shape == (1, 4000, 3) and np.abs(pts).max() <= point_truth.BOX
    assert (inside(pts[0].astype(np.float64)) == (sdf[0] < 0)).mean() > 0.99  # grid cells and band pool agree
    assert 0.02 < (sdf < 0).mean() < 0.5 and 0.05 < (np.abs(sdf) < 1).mean() < 0.6  # a head, its band, the rest


def test_the_occupancy_draws_the_world_silhouette_and_depth(world, scene):
    """Rays marched through the truth's occupancy hit where the world's rasteriser does, at its depth."""
    size, camera = 48, Camera.orbit(25.0, 0.0)
    inside = Inside(scene.vertices.numpy(), scene.faces.numpy(), scene.part_faces)
    o, d = pixel_rays(
        torch.from_numpy(camera.cam2world)[None].double(), torch.from_numpy(camera.intrinsics)[None].double(), size
    )
    o, d = o[0].numpy(), d[0].numpy()
    ts = np.arange(2.0, 3.4, 0.0026)
    occupied = inside((o[:, None] + ts[None, :, None] * d[:, None]).reshape(-1, 3)).reshape(len(o), len(ts))
    hit = occupied.any(1)
    hit_t = ts[occupied.argmax(1)]  # the first inside sample, front to back
    ref = world.render([SyntheticWorld.params(seed=SEED)], [camera], size, supersample=1)
    covered = ref["opacity"][0].reshape(-1) > 0.5
    iou = (hit & covered).sum() / (hit | covered).sum()
    assert iou > 0.95
    both = hit & covered
    assert np.median(np.abs(hit_t[both] - ref["depth"][0].reshape(-1)[both])) < 0.005


def test_cache_budget_stale_and_corrupt_chunks(tmp_path, monkeypatch):
    logs = []
    with pytest.raises(NFEError, match="over the budget.*--point-cache-gb"):
        build_point_set(dataclasses.replace(SMALL, heads=100_000), tmp_path, budget_gb=1.0, log=logs.append)
    assert not any(tmp_path.iterdir())  # refused before any work
    built = []
    real = point_truth._build_chunk
    monkeypatch.setattr(point_truth, "_build_chunk", lambda job: built.append(job[1]) or real(job))
    ps = dataclasses.replace(SMALL, heads=2)
    first = build_point_set(ps, tmp_path, 1.0, workers=1, log=logs.append)
    assert first["band_sdf"].shape == (2, SMALL.band) and first["seeds"].tolist() == [SEED, SEED + 1]
    again = build_point_set(ps, tmp_path, 1.0, workers=1, log=logs.append)
    assert len(built) == 1 and np.array_equal(again["near_pos"], first["near_pos"])  # read from the cache
    (chunk,) = tmp_path.glob("points_*.npz")
    chunk.write_bytes(chunk.read_bytes()[:1000])  # cut short
    logs.clear()
    rebuilt = build_point_set(ps, tmp_path, 1.0, workers=1, log=logs.append)
    assert any("cannot be read" in m for m in logs) and len(built) == 2
    assert np.array_equal(rebuilt["near_pos"], first["near_pos"])  # rebuilt the same: seeded per head
    logs.clear()
    other = build_point_set(dataclasses.replace(ps, near=512), tmp_path, 1.0, workers=1, log=logs.append)
    assert any("other settings" in m for m in logs) and other["near_pos"].shape == (2, 512, 3)
    assert len(list(tmp_path.glob("points_*.npz"))) == 1  # the stale chunk is gone
