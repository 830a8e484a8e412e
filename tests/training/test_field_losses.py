"""The field taught at points: batches drawn from the truth, stable terms, the density it asks for near a
surface (rendered by the model's own sampler, it finds the world's depth), and a field that learns them."""

import dataclasses

import numpy as np
import pytest
import torch

from nfe_engine.camera import Camera
from nfe_engine.labels import NUM_LABELS
from nfe_engine.model.config import preset
from nfe_engine.model.generator import TriPlaneGenerator
from nfe_engine.rendering.rays import pixel_rays
from nfe_engine.rendering.renderer import render_rays
from nfe_engine.synthetic.point_truth import SHELL, Inside, PointSet, head_truth
from nfe_engine.synthetic.world import SyntheticWorld
from nfe_engine.training.field_losses import (
    FREE_BEYOND,
    SURFACE_DEPTH,
    _opacity_kl,
    field_losses,
    point_batch,
    point_metrics,
    surface_density,
    truth_field,
)
from nfe_engine.training.world import ray_length, sample_delta

SEEDS = (900_010, 900_011)


@pytest.fixture(scope="module")
def truth():
    world = SyntheticWorld()
    ps = PointSet(SEEDS[0], len(SEEDS), surface=2048, near=2048, grid=32, band=2048)
    heads = [head_truth(world.scenes([SyntheticWorld.params(seed=s)])[0], ps, np.random.default_rng(s)) for s in SEEDS]
    return {k: np.stack([h[k] for h in heads]) for k in heads[0]}


def test_batches_balance_labels_and_sit_just_inside_the_surface(truth):
    rng = np.random.default_rng(0)
    b = point_batch(truth, np.array([1, 0]), (4096, 256, 256), rng)
    assert b["surface"].shape == (2, 4096, 3) and b["rgb"].shape == (2, 4096, 3) and b["label"].shape == (2, 4096)
    assert b["occupancy_points"].shape == (2, 512, 3) and b["sdf"].shape == (2, 512)
    share_truth = np.bincount(truth["surface_label"][1], minlength=NUM_LABELS) / truth["surface_label"].shape[1]
    share_batch = np.bincount(b["label"][0].numpy(), minlength=NUM_LABELS) / 4096
    rare = np.flatnonzero((share_truth > 0) & (share_truth < 0.02))
    assert len(rare) and (share_batch[rare] > share_truth[rare]).all()  # small parts drawn more often
    common = share_truth.argmax()
    assert share_batch[common] < share_truth[common]
    # each surface point is a truth point moved up to SHELL against its normal
    pos = truth["surface_pos"][1].astype(np.float32)
    d = np.linalg.norm(b["surface"][0].numpy()[:, None] - pos[None], axis=-1).min(1)
    assert d.max() <= SHELL + 1e-3
    assert (b["sdf"][:, :256].abs() < 0.2).all() and (b["sdf"][:, 256:] > 0.05).float().mean() > 0.5  # near, box


def test_terms_are_finite_for_any_density():
    G = TriPlaneGenerator(dataclasses.replace(preset("tiny"), disentangled=True))
    ws = G.backbone.mapping(torch.randn(1, G.cfg.mapping.z_dim), torch.zeros(1, 25))
    normalised, stats = G.normalised_planes(ws)
    field = G.field(normalised, stats)
    pts = torch.rand(1, 64, 3) - 0.5
    batch = {
        "surface": pts[:, :8],
        "rgb": torch.rand(1, 8, 3),
        "label": torch.randint(0, NUM_LABELS, (1, 8)),
        "occupancy_points": pts,
        "sdf": torch.randn(1, 64) * 0.01,
    }
    for shift in (-1e4, 0.0, 1e4):  # empty, ordinary, saturated
        with torch.no_grad():
            G.decoder.geo_net[-1].bias[0] += shift
        terms = field_losses(G.field(normalised.detach(), stats), batch, sample_delta(G), ray_length(G))
        assert all(torch.isfinite(v) for v in terms.values())
        terms["occupancy"].backward()
        assert all(torch.isfinite(p.grad).all() for p in G.decoder.parameters() if p.grad is not None)
        G.zero_grad()
        with torch.no_grad():
            G.decoder.geo_net[-1].bias[0] -= shift
    del field


def test_the_occupancy_term_is_zero_where_matched_and_asks_density_just_inside():
    target = torch.tensor([0.0, 1e-3, 0.5, 3.0, 40.0])
    assert torch.allclose(_opacity_kl(target, target), torch.zeros(5), atol=1e-6)
    assert (_opacity_kl(target * 2 + 0.1, target)[:4] > 0).all()  # (both opacities are 1 at the last)
    assert (_opacity_kl(target / 2, target)[1:4] > 0).all()
    d = surface_density(torch.tensor([0.05, 0.0, -SURFACE_DEPTH, -0.05]))
    assert d[0] < 1e-3 * d[3] and torch.isclose(d[2], d[3] / 2) and d[1] < d[2]  # half of full, SURFACE_DEPTH in


def test_points_well_outside_are_held_as_free_space_and_points_near_to_the_profile():
    def batch(sdf):
        return {
            "surface": torch.zeros(1, 1, 3),
            "rgb": torch.zeros(1, 1, 3),
            "label": torch.zeros(1, 1, dtype=torch.long),
            "occupancy_points": torch.zeros(1, 1, 3),
            "sdf": torch.tensor([[sdf]]),
        }

    def field_of(density):  # a field of one density everywhere (raw sigma through softplus(x - 1))
        raw = float(torch.log(torch.expm1(torch.tensor(density)))) + 1
        return lambda p: (torch.full(p.shape[:-1] + (1,), raw), torch.zeros(p.shape[:-1] + (3 + NUM_LABELS,)))

    delta, length = 0.02, 1.0
    far = field_losses(field_of(2.0), batch(2 * FREE_BEYOND), delta, length)["occupancy"]
    assert torch.isclose(far, torch.tensor(2.0 * length), rtol=1e-4)  # a whole ray's optical depth against 0
    near = 0.5 * FREE_BEYOND
    matched = field_losses(field_of(float(surface_density(torch.tensor(near)))), batch(near), delta, length)
    assert matched["occupancy"].abs() < 1e-5
    # the free-space term: the far points' alone (a near point, however wrong, is not in it)
    assert torch.isclose(field_losses(field_of(2.0), batch(2 * FREE_BEYOND), delta, length)["free_space"], far)
    assert field_losses(field_of(50.0), batch(near), delta, length)["free_space"] == 0


def test_the_taught_density_renders_the_world_depth_better_than_a_step():
    """Through the tiny renderer's 24 + 24 samples, the world's signed distance as `surface_density` lands
    nearer the world's depth than its occupancy as a step, and keeps the silhouette."""
    world, camera, size = SyntheticWorld(), Camera.orbit(25.0, 0.0), 48
    scene = world.scenes([SyntheticWorld.params(seed=SEEDS[0])])[0]
    inside = Inside(scene.vertices.numpy(), scene.faces.numpy(), scene.part_faces)
    ref = world.render([SyntheticWorld.params(seed=SEEDS[0])], [camera], size)
    covered = ref["opacity"][0].reshape(-1) > 0.98
    o, d = pixel_rays(torch.from_numpy(camera.cam2world)[None], torch.from_numpy(camera.intrinsics)[None], size)

    def rendered(density):
        _, depth, opacity = render_rays(truth_field(inside, density), o, d, preset("tiny").rendering, jitter=False)
        mine = opacity[0, :, 0].numpy() > 0.5
        both = mine & covered
        error = np.abs(depth[0, :, 0].numpy() - ref["depth"][0].reshape(-1))[both].mean()
        return error, (mine & covered).sum() / (mine | covered).sum()

    step_error, step_iou = rendered(lambda sdf: torch.where(sdf < 0, 200.0, 0.0))
    soft_error, soft_iou = rendered(surface_density)
    assert soft_error < 0.8 * step_error and soft_iou > 0.9


def test_a_field_learns_the_truth_at_points(truth):
    torch.manual_seed(0)
    G = TriPlaneGenerator(dataclasses.replace(preset("tiny"), disentangled=True))
    z = torch.randn(2, G.cfg.mapping.z_dim)
    opt = torch.optim.Adam(G.parameters(), lr=3e-3, betas=(0.0, 0.99))
    rng = np.random.default_rng(1)
    held = point_batch(truth, np.array([0, 1]), (1024, 1024, 1024), np.random.default_rng(99))
    delta, length = sample_delta(G), ray_length(G)

    @torch.no_grad()
    def metrics():
        ws = G.backbone.mapping(z, torch.zeros(2, 25))
        field = G.field(*G.normalised_planes(ws))
        return {
            **point_metrics(field, held, delta),
            "occupancy": float(field_losses(field, held, delta, length)["occupancy"]),
        }

    before = metrics()
    for _ in range(60):
        batch = point_batch(truth, np.array([0, 1]), (512, 512, 512), rng)
        ws = G.backbone.mapping(z, torch.zeros(2, 25))
        terms = field_losses(G.field(*G.normalised_planes(ws)), batch, delta, length)
        opt.zero_grad()
        (terms["occupancy"] + 5 * terms["colour"] + terms["labels"]).backward()
        opt.step()
    after = metrics()
    # a random field's densities are far too low for opacity > 0.5 in one sample: its loss falls first
    assert after["occupancy"] < 0.8 * before["occupancy"]
    assert after["label_accuracy"] > before["label_accuracy"] + 0.3
    assert after["colour_l1"] < before["colour_l1"]
