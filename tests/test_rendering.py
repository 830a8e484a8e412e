"""Volume rendering against closed forms, rays and sampling."""

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from nfe_engine.camera import Camera
from nfe_engine.model.config import RenderingConfig
from nfe_engine.rendering.ray_marcher import march
from nfe_engine.rendering.rays import pixel_rays
from nfe_engine.rendering.renderer import render_rays
from nfe_engine.rendering.sampling import importance_depths, stratified_depths


def test_constant_density_matches_closed_form():
    s, start, end, raw = 64, 2.25, 3.3, 1.7
    depths = torch.linspace(start, end, s).reshape(1, 1, s, 1).double()
    sigma = F.softplus(torch.tensor(raw - 1.0)).item()
    colour = torch.tensor([0.2, 0.5, 0.9]).double()
    feats = colour.expand(1, 1, s, 3)
    comp, depth, weights = march(feats, torch.full((1, 1, s, 1), raw).double(), depths)
    d = (end - start) / (s - 1)
    q = math.exp(-sigma * d)
    mids = start + d * (np.arange(s - 1) + 0.5)
    w = q ** np.arange(s - 1) * (1 - q)  # transmittance to the interval times its alpha
    np.testing.assert_allclose(weights.flatten().numpy(), w, rtol=1e-4)  # the 1e-10 of EG3D accumulates
    opacity = 1 - math.exp(-sigma * (end - start))
    assert weights.sum().item() == pytest.approx(opacity, rel=1e-6)
    assert depth.item() == pytest.approx((w * mids).sum() / w.sum(), rel=1e-6)
    np.testing.assert_allclose(comp.flatten().numpy(), colour.numpy() * opacity, rtol=1e-6)


def test_slab_transmittance_and_depth_through_importance_renderer():
    a, b, raw_in = 0.1, 0.3, 8.0  # slab a < z < b (world), looked at from the frontal camera
    sigma = F.softplus(torch.tensor(raw_in - 1.0)).item()

    def field(pts):
        inside = (pts[..., 2:3] > a) & (pts[..., 2:3] < b)
        raw = torch.where(inside, torch.full_like(pts[..., :1], raw_in), torch.full_like(pts[..., :1], -60.0))
        return raw, torch.ones_like(pts[..., :1]).expand(-1, -1, 2)

    cfg = RenderingConfig(depth_resolution=400, depth_resolution_importance=200)
    cam = Camera.orbit(0, 0)
    o, d = pixel_rays(torch.from_numpy(cam.cam2world)[None], torch.from_numpy(cam.intrinsics)[None], 1)
    feats, depth, opacity = render_rays(field, o, d, cfg, jitter=False)
    expected_opacity = 1 - math.exp(-sigma * (b - a))  # ray along -z: path length b - a
    assert opacity.item() == pytest.approx(expected_opacity, abs=0.03)
    # depth of an exponentially attenuating slab entered at distance 2.7 - b
    t0 = 2.7 - b
    L = b - a
    mean_depth = t0 + (1 / sigma - L * math.exp(-sigma * L) / (1 - math.exp(-sigma * L)))
    assert depth.item() == pytest.approx(mean_depth, abs=0.01)
    torch.testing.assert_close(feats, opacity.expand(-1, -1, 2))


def test_centre_ray_of_frontal_camera_points_down_minus_z():
    cam = Camera.frontal()
    o, d = pixel_rays(torch.from_numpy(cam.cam2world)[None], torch.from_numpy(cam.intrinsics)[None], 1)
    torch.testing.assert_close(o[0, 0], torch.tensor([0.0, 0.0, 2.7]))
    torch.testing.assert_close(d[0, 0], torch.tensor([0.0, 0.0, -1.0]))


def test_rays_run_row_by_row_with_y_down():
    cam = Camera.frontal()
    _, d = pixel_rays(torch.from_numpy(cam.cam2world)[None], torch.from_numpy(cam.intrinsics)[None], 4)
    assert d[0, 0, 0] < 0 and d[0, 0, 1] > 0  # first pixel: image top-left = world left (-x), up (+y)
    assert d[0, 3, 0] > 0 and d[0, 3, 1] > 0  # end of first row: right, still up
    assert d[0, 15, 1] < 0  # last pixel: bottom


def test_jitter_is_seeded_and_can_be_switched_off():
    a = stratified_depths(1, 4, 2.0, 3.0, 8, True, torch.Generator().manual_seed(5))
    b = stratified_depths(1, 4, 2.0, 3.0, 8, True, torch.Generator().manual_seed(5))
    c = stratified_depths(1, 4, 2.0, 3.0, 8, False)
    torch.testing.assert_close(a, b)
    torch.testing.assert_close(c[0, 0, :, 0], torch.linspace(2.0, 3.0, 8))


def test_importance_samples_concentrate_where_weights_are():
    depths = torch.linspace(2.0, 3.0, 33).reshape(1, 1, 33, 1)
    weights = torch.zeros(1, 1, 32, 1)
    weights[0, 0, 20] = 1.0
    fine = importance_depths(depths, weights, 64, jitter=False)
    inside = ((fine > depths[0, 0, 19]) & (fine < depths[0, 0, 23])).float().mean().item()
    assert inside > 0.7


def test_fast_marching_equals_reference_renderer():
    torch.manual_seed(0)
    centres = torch.randn(5, 3) * 0.2

    def field(pts):  # a few soft blobs with colours varying in space
        d2 = ((pts.unsqueeze(-2) - centres) ** 2).sum(-1)
        raw = 12 * torch.exp(-d2 / 0.02).sum(-1, keepdim=True) - 4
        return raw, torch.cat([torch.sin(5 * pts), torch.cos(3 * pts)], dim=-1)

    cam = Camera.orbit(20, 10)
    o, d = pixel_rays(torch.from_numpy(cam.cam2world)[None], torch.from_numpy(cam.intrinsics)[None], 16)
    cfg = RenderingConfig(depth_resolution=24, depth_resolution_importance=24)
    fast = render_rays(field, o, d, cfg, generator=torch.Generator().manual_seed(3))
    ref = render_rays(field, o, d, cfg, generator=torch.Generator().manual_seed(3), reference=True)
    assert ref[2].max() > 0.5  # the blobs are hit
    for a, b in zip(fast, ref):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)


def test_empty_rays_give_finite_depth_gradients():
    """A ray whose weights are all zero has depth inf (clamped later, as EG3D) and no NaN gradient."""
    from nfe_engine.rendering.ray_marcher import composite_depth

    w = torch.zeros(1, 2, 5, 1)
    w[0, 0] = 0.1
    w.requires_grad_()
    mids = torch.linspace(2, 3, 5).reshape(1, 1, 5, 1).expand(1, 2, 5, 1)
    depth = composite_depth(w, mids)
    assert depth[0, 0, 0].item() == pytest.approx(2.5) and depth[0, 1, 0].item() == float("inf")
    depth.clamp(2, 3).sum().backward()
    assert torch.isfinite(w.grad).all()


def test_coarse_gradients_off_renders_the_same_and_differentiates_only_the_importance_pass():
    from nfe_engine.rendering.renderer import coarse_gradients

    scale = torch.tensor(1.0, requires_grad=True)
    seen = []  # per query: does its output carry a gradient?

    def field(pts):
        r = pts.norm(dim=-1, keepdim=True)
        raw = (0.6 - r) * 40 * scale  # a ball of radius 0.6 at the origin
        seen.append(raw.requires_grad)
        return raw, torch.cat([pts, r], -1) * scale

    cam = Camera.orbit(10, 5)
    o, d = pixel_rays(torch.from_numpy(cam.cam2world)[None], torch.from_numpy(cam.intrinsics)[None], 8)
    cfg = RenderingConfig(depth_resolution=24, depth_resolution_importance=24)
    grads = {}
    for on in (True, False):
        seen.clear()
        with coarse_gradients(on):
            feats, depth, opacity = render_rays(field, o, d, cfg, jitter=False)
        assert seen == [on, True]  # the coarse query, then the importance query
        (grads[on],) = torch.autograd.grad(feats.sum() + depth.sum() + opacity.sum(), scale)
        grads[on, "out"] = (feats.detach(), depth.detach(), opacity.detach())
    for a, b in zip(grads[True, "out"], grads[False, "out"]):
        torch.testing.assert_close(a, b, rtol=0, atol=0)  # the same render
    assert grads[False] != 0 and grads[False] != grads[True]
    seen.clear()
    with coarse_gradients(False):  # without an importance pass the coarse one is all there is: still differentiated
        render_rays(field, o, d, RenderingConfig(depth_resolution=24, depth_resolution_importance=0), jitter=False)
    assert seen == [True]
