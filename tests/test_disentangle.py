"""NeRFFaceEditing disentanglement: appearance never reaches geometry."""

import dataclasses

import pytest
import torch

from nfe_engine.camera import Camera
from nfe_engine.model.config import preset
from nfe_engine.model.decoders import DisentangledDecoder, OSGDecoder
from nfe_engine.model.disentangle import AppearanceStats, denormalise, normalise
from nfe_engine.model.generator import TriPlaneGenerator


def test_denormalising_with_own_statistics_gives_planes_back():
    planes = torch.randn(2, 3, 32, 16, 16) * 3 + 1.5
    normalised, stats = normalise(planes)
    assert stats.mean.shape == (2, 3, 32) and stats.std.shape == (2, 3, 32)
    torch.testing.assert_close(normalised.mean(dim=(-1, -2)), torch.zeros(2, 3, 32), atol=1e-5, rtol=0)
    torch.testing.assert_close(normalised.std(dim=(-1, -2)), torch.ones(2, 3, 32), atol=1e-5, rtol=0)
    torch.testing.assert_close(denormalise(normalised, stats), planes)


def _render(gen, ws, stats_from=None, reference=False):
    normalised, stats = gen.normalised_planes(ws)
    if stats_from is not None:
        stats = stats_from
    cam = Camera.orbit(15, 5)
    return gen.render_field(
        gen.field(normalised, stats, reference=reference),
        torch.from_numpy(cam.cam2world)[None],
        torch.from_numpy(cam.intrinsics)[None],
        resolution=24,
        jitter=True,
        generator=torch.Generator().manual_seed(0),
    )


def test_geometry_unchanged_when_appearance_swapped(tiny_generator):
    g = tiny_generator
    c = torch.from_numpy(Camera.frontal().label())[None]
    with torch.no_grad():
        ws_a = g.mapping(torch.randn(1, 128), c)
        ws_b = g.mapping(torch.randn(1, 128), c)
        _, stats_b = g.normalised_planes(ws_b)
        own = _render(g, ws_a)
        swapped = _render(g, ws_a, stats_from=stats_b)
    for key in ("logits", "depth", "opacity"):
        assert torch.equal(own[key], swapped[key]), key
    assert not torch.allclose(own["rgb_raw"], swapped["rgb_raw"])  # appearance did change


def test_field_fast_path_equals_reference(tiny_generator):
    g = tiny_generator
    with torch.no_grad():
        ws = g.mapping(torch.randn(2, 128), torch.from_numpy(Camera.frontal().label())[None].expand(2, -1))
        normalised, stats = g.normalised_planes(ws)
        pts = torch.rand(2, 300, 3) - 0.5
        s_fast, f_fast = g.field(normalised, stats)(pts)
        s_ref, f_ref = g.field(normalised, stats, reference=True)(pts)
    torch.testing.assert_close(s_fast, s_ref, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(f_fast, f_ref, rtol=1e-4, atol=1e-5)


def test_decoders_initialised_from_base_decoder_as_official_code():
    base = OSGDecoder()
    dec = DisentangledDecoder().init_from(base)
    for net in (dec.geo_net, dec.app_net):
        assert torch.equal(net[0].weight, base.net[0].weight)
    assert torch.equal(dec.geo_net[2].weight[0], base.net[2].weight[0])
    assert torch.equal(dec.app_net[2].weight, base.net[2].weight[1:])
    assert torch.equal(dec.app_net[2].bias, base.net[2].bias[1:])
    x = torch.randn(10, 32)
    sigma_base, rgb_base = base(x)
    sigma, _ = dec.geometry(x)
    torch.testing.assert_close(sigma, sigma_base)  # same input -> same density and colour as EG3D's decoder
    torch.testing.assert_close(dec.appearance(x), rgb_base)


def test_appearance_interpolation_endpoints():
    a = AppearanceStats(torch.zeros(1, 3, 32), torch.ones(1, 3, 32))
    b = AppearanceStats(torch.ones(1, 3, 32), torch.full((1, 3, 32), 3.0))
    assert torch.equal(a.lerp(b, 0.0).mean, a.mean) and torch.equal(a.lerp(b, 1.0).std, b.std)


@pytest.mark.parametrize("variant", ["shared", "label-branch"])
def test_editing_ablation_decoders_let_appearance_reach_geometry(variant, tmp_path):
    """The two editing ablations: their geometry (density, labels) moves with another face's
    statistics, which the paper's decoder forbids; both fast and reference sampling agree; the variant
    and its parameter names survive a save and load."""
    from nfe_engine.formats.model_file import load_model, save_model

    torch.manual_seed(0)
    g = TriPlaneGenerator(dataclasses.replace(preset("tiny"), decoder_variant=variant)).eval()
    keys = {k.split(".")[1] for k in g.state_dict() if k.startswith("decoder.")}
    assert keys == ({"geo_net", "app_net"} if variant == "shared" else {"net", "seg_net"})
    c = torch.from_numpy(Camera.frontal().label())[None]
    with torch.no_grad():
        ws_a, ws_b = g.mapping(torch.randn(1, 128), c), g.mapping(torch.randn(1, 128), c)
        _, stats_b = g.normalised_planes(ws_b)
        own, swapped = _render(g, ws_a), _render(g, ws_a, stats_from=stats_b)
        normalised, stats = g.normalised_planes(ws_a)
        pts = torch.rand(1, 200, 3) - 0.5
        fast, ref = g.field(normalised, stats)(pts), g.field(normalised, stats, reference=True)(pts)
    assert not torch.allclose(own["depth"], swapped["depth"]) and not torch.allclose(own["logits"], swapped["logits"])
    for a, b in zip(fast, ref):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)
    save_model(tmp_path / "m.safetensors", g)
    again, _ = load_model(tmp_path / "m.safetensors")
    assert again.cfg.decoder_variant == variant


def test_unknown_decoder_variant_is_refused():
    from nfe_engine.errors import CheckpointError

    with pytest.raises(CheckpointError, match="label-branch"):
        dataclasses.replace(preset("tiny"), decoder_variant="nonsense")


@pytest.mark.parametrize("variant", [None, "disentangled", "shared", "label-branch"])
@pytest.mark.parametrize("reference", [False, True])
def test_density_alone_is_the_fields_density(variant, reference):
    """`TriPlaneField.density` (what meshes sample) skips colour and labels but gives the same sigma."""
    torch.manual_seed(0)
    cfg = dataclasses.replace(
        preset("tiny"), disentangled=variant is not None, **({"decoder_variant": variant} if variant else {})
    )
    g = TriPlaneGenerator(cfg).eval()
    c = torch.from_numpy(Camera.frontal().label())[None]
    with torch.no_grad():
        normalised, stats = g.normalised_planes(g.mapping(torch.randn(1, 128), c))
        field = g.field(normalised, stats, reference=reference)
        pts = torch.rand(1, 300, 3) - 0.5
        torch.testing.assert_close(field.density(pts), field(pts)[0], rtol=0, atol=0)
