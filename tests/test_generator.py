"""Shapes and dtypes of every stage and output, for both presets."""

import numpy as np
import pytest
import torch

from nfe_engine.camera import Camera
from nfe_engine.model.config import preset
from nfe_engine.model.generator import TriPlaneGenerator


@pytest.mark.parametrize(
    "name,z,w,num_ws,plane_res,out_res", [("tiny", 128, 128, 10, 64, 128), ("ffhq512", 512, 512, 14, 256, 512)]
)
def test_every_stage_has_the_documented_shape(name, z, w, num_ws, plane_res, out_res):
    torch.manual_seed(0)
    g = TriPlaneGenerator(preset(name)).eval()
    assert g.cfg.num_ws == num_ws and g.backbone.synthesis.num_ws == num_ws
    c = torch.from_numpy(Camera.frontal().label())[None].expand(2, -1)
    cam = Camera.orbit(10, 0)
    with torch.no_grad():
        ws = g.mapping(torch.randn(2, z), c, truncation_psi=0.7)
        assert ws.shape == (2, num_ws, w) and ws.dtype == torch.float32
        planes = g.synthesis(ws)
        assert planes.shape == (2, 3, 32, plane_res, plane_res) and planes.dtype == torch.float32
        normalised, stats = g.normalised_planes(ws)
        assert stats.mean.shape == stats.std.shape == (2, 3, 32)
        field = g.field(normalised, stats)
        sigma, feats = field(torch.rand(2, 50, 3) - 0.5)
        assert sigma.shape == (2, 50, 1) and feats.shape == (2, 50, field.feature_channels)
        r = 16  # a small neural render keeps the ffhq512 case quick; the SR resizes it to its input size
        out = g.render_field(
            field,
            torch.from_numpy(cam.cam2world)[None].expand(2, -1, -1),
            torch.from_numpy(cam.intrinsics)[None].expand(2, -1, -1),
            resolution=r,
        )
        assert out["feature_image"].shape == (2, 32, r, r)
        assert out["rgb_raw"].shape == (2, 3, r, r)
        assert out["depth"].shape == out["opacity"].shape == (2, 1, r, r)
        assert ("logits" in out) == g.disentangled
        image = g.superresolve(out["feature_image"], ws)
        assert image.shape == (2, 3, out_res, out_res) and image.dtype == torch.float32
        assert torch.isfinite(image).all()
        d = out["depth"]
        assert (d >= g.cfg.rendering.ray_start).all() and (d <= g.cfg.rendering.ray_end + 0.05).all()
        assert ((out["opacity"] >= 0) & (out["opacity"] <= 1 + 1e-5)).all()


def test_truncation_pulls_towards_w_avg(tiny_generator):
    g = tiny_generator
    with torch.no_grad():
        g.backbone.mapping.w_avg.normal_()
        c = torch.from_numpy(Camera.frontal().label())[None]
        z = torch.randn(1, 128)
        full = g.mapping(z, c)
        none = g.mapping(z, c, truncation_psi=0.0)
        half = g.mapping(z, c, truncation_psi=0.5, truncation_cutoff=4)
    torch.testing.assert_close(none[0], g.backbone.mapping.w_avg.expand(10, -1))
    torch.testing.assert_close(half[0, :4], 0.5 * (full[0, :4] + g.backbone.mapping.w_avg))
    torch.testing.assert_close(half[0, 4:], full[0, 4:])


def test_const_noise_is_deterministic_and_random_noise_is_not(tiny_generator):
    g = tiny_generator
    with torch.no_grad():
        for layer in g.modules():
            if hasattr(layer, "noise_strength"):
                layer.noise_strength.fill_(0.5)
        ws = torch.randn(1, 10, 128)
        assert torch.equal(g.synthesis(ws, "const"), g.synthesis(ws, "const"))
        assert not torch.equal(g.synthesis(ws, "random"), g.synthesis(ws, "random"))
        assert not torch.equal(g.synthesis(ws, "none"), g.synthesis(ws, "const"))


def test_bf16_convolutions_stay_close_to_fp32(tiny_generator):
    g = tiny_generator
    ws = torch.randn(1, 10, 128)
    feats = torch.tanh(torch.randn(1, 32, 32, 32))
    with torch.no_grad():
        ref = g.superresolve(feats, ws)
        g.set_precision("bf16")
        low = g.superresolve(feats, ws)
        g.set_precision("fp32")
    assert low.dtype == torch.float32
    mse = torch.mean((low - ref) ** 2).item()
    assert 10 * torch.log10(torch.tensor(4.0 / mse)).item() > 40.0  # PSNR over the [-1, 1] range


def test_the_background_vote_is_the_config_s_and_the_authors_models_take_the_plain_argmax():
    """Models trained here add 10 x (1 - opacity) to the background logit (their label loss saw it); the authors'
    NeRFFaceEditing preset renders the plain composited logits, as their code labels pixels."""
    import dataclasses
    import json

    from nfe_engine.engine import EMBEDDED_MODEL, Engine
    from nfe_engine.model.config import GeneratorConfig
    from nfe_engine.model.generator import BACKGROUND_LOGIT

    assert preset("tiny").rendering.background_vote and not preset("nfe_ffhq64").rendering.background_vote
    tiny = preset("tiny")
    plain_cfg = dataclasses.replace(tiny, rendering=dataclasses.replace(tiny.rendering, background_vote=False))
    assert not GeneratorConfig.from_json(plain_cfg.to_json()).rendering.background_vote
    older = json.loads(plain_cfg.to_json())
    del older["rendering"]["background_vote"]  # a model file written before the field: trained here, with the vote
    assert GeneratorConfig.from_json(json.dumps(older)).rendering.background_vote
    torch.manual_seed(0)
    voting = TriPlaneGenerator(tiny).eval()
    plain = TriPlaneGenerator(plain_cfg).eval()
    plain.load_state_dict(voting.state_dict())
    cam = Camera.orbit(20, 5)
    c = torch.from_numpy(cam.label())[None]
    with torch.no_grad():
        ws = voting.mapping(torch.randn(1, 128), c)
        a, b = (g(ws, c, jitter=False) for g in (voting, plain))
    torch.testing.assert_close(a["opacity"], b["opacity"])
    assert torch.equal(a["logits"][:, 1:], b["logits"][:, 1:])
    torch.testing.assert_close(a["logits"][:, :1] - b["logits"][:, :1], BACKGROUND_LOGIT * (1 - b["opacity"]))
    engine = Engine(plain, "test:plain", torch.device("cpu"), precision="fp32")
    face = engine.generate(seed=2)
    out = engine.render(face, cam, 32, ("labels", "logits"), jitter=False)  # 32: the neural size, no resizing
    np.testing.assert_array_equal(out["labels"], out["logits"].argmax(0))
    if EMBEDDED_MODEL.is_file():  # the default model was trained with the vote and keeps it
        assert Engine.load("default").cfg.rendering.background_vote
