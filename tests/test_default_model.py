"""The embedded default model: it loads with no download, renders labels, and keeps the quality it
shipped with (floors below the figures in docs/model-card.md, on a few held-out heads)."""

import numpy as np
import pytest
import torch

from nfe_engine.camera import Camera
from nfe_engine.engine import EMBEDDED_MODEL, Engine
from nfe_engine.errors import NFEError
from nfe_engine.evaluation.model_eval import EMBEDDED_BASE
from nfe_engine.formats.model_file import load_model
from nfe_engine.labels import label_index
from nfe_engine.synthetic.world import SyntheticWorld

pytestmark = pytest.mark.skipif(not EMBEDDED_MODEL.is_file(), reason="no embedded default model in this build")


@pytest.fixture(scope="module")
def engine():
    return Engine.load("default")


def test_default_model_is_small_and_disentangled(engine):
    assert engine.generator.disentangled
    total = sum(p.stat().st_size for p in EMBEDDED_MODEL.parent.glob("*.safetensors"))
    assert total < 25 * 2**20


def test_a_mask_painted_at_another_size_changes_only_what_was_painted(engine):
    face, cam = engine.generate(seed=900_001), Camera.orbit(20, 0)
    own = engine.render(face, cam, 256, ("labels",), jitter=False)[
        "labels"
    ]  # the add-on's preview size, not the model's 128
    with pytest.raises(NFEError, match="nothing to edit"):  # shrunk to 128, its edges would not be the 128 render's
        engine.edit(face, cam, own, steps=1)
    painted = own.copy()
    painted[40:72, 96:160] = label_index("hair")
    edited = engine.edit(face, cam, painted, steps=1)
    # the stroke (16 x 32 at 128 px) grown by 3 px, and no edge the resampling moved
    assert 0 < edited.history[-1]["roi_pixels"] <= (16 + 6) * (32 + 6)
    thin = own.copy()
    thin[41, 96:160] = label_index(
        "glasses"
    )  # one pixel thick on an odd row: nearest-neighbour shrinking would drop it
    edited = engine.edit(face, cam, thin, steps=1)
    assert "glasses" in edited.history[-1]["iou"] and edited.history[-1]["roi_pixels"] <= (1 + 6) * (32 + 6)


def test_masks_and_reconstruction_keep_their_quality(engine):
    world = SyntheticWorld()
    base, _ = load_model(EMBEDDED_BASE)
    ious, psnrs = {k: [] for k in ("background", "skin", "hair", "nose")}, []
    for seed, (yaw, pitch) in zip((900_003, 900_011, 900_020, 900_032), ((0, 0), (25, 5), (-30, -5), (10, 10))):
        cam = Camera.orbit(yaw, pitch)
        face = engine.generate(seed=seed, truncation=1.0)
        out = engine.render(face, cam, 128, ("rgb", "labels"), jitter=False)
        truth = world.render([world.params(seed=seed)], [cam], 128)["labels"][0]
        for name in ious:
            i = label_index(name)
            a, b = out["labels"] == i, truth == i
            ious[name].append((a & b).sum() / max((a | b).sum(), 1))
        with torch.no_grad():
            ref = base(face.ws, torch.from_numpy(cam.label())[None].float(), jitter=False)["image"].clamp(-1, 1)
        ref = ref[0].permute(1, 2, 0).numpy() * 0.5 + 0.5
        psnrs.append(-10 * np.log10(np.mean((out["rgb"] - ref) ** 2)))
    # measured on these four: background 0.80, skin 0.66, hair 0.49, nose 0.69; 26.3 dB (26.1 over the held-out set)
    assert np.mean(ious["background"]) > 0.7 and np.mean(ious["skin"]) > 0.5 and np.mean(ious["hair"]) > 0.35
    assert np.mean(ious["nose"]) > 0.45  # a part taught by the teacher (docs/parsing.md), not only the large ones
    assert np.mean(psnrs) > 24  # G~ reproduces the frozen G


def test_style_transfer_keeps_the_default_models_geometry(engine):
    a, b = engine.generate(seed=900_003), engine.generate(seed=900_011)
    cam = Camera.orbit(20, 0)
    own = engine.render(a, cam, 64, ("labels", "depth"), jitter=False)
    styled = engine.render(engine.style(a, b), cam, 64, ("labels", "depth", "rgb"), jitter=False)
    np.testing.assert_array_equal(own["labels"], styled["labels"])
    np.testing.assert_array_equal(own["depth"], styled["depth"])


def test_mesh_level_sits_where_the_rays_become_opaque(engine):
    from nfe_engine.mesh.extract import SURFACE_OPACITY, calibrate_level
    from nfe_engine.rendering.ray_marcher import interval_weights
    from nfe_engine.rendering.rays import pixel_rays

    face = engine.generate(seed=900_003, truncation=1.0)
    normalised, _ = engine._synthesise(face.ws)
    field = engine.generator.field(normalised, face.appearance)
    level = calibrate_level(engine, face, field)
    # along the frontal rays through the face's centre, the accumulated opacity where the density first
    # reaches the level is close to SURFACE_OPACITY (the level is a median over rays of three views)
    cam = Camera.orbit(0, 0)
    origins, dirs = pixel_rays(torch.from_numpy(cam.cam2world)[None], torch.from_numpy(cam.intrinsics)[None], 64)
    centre = [r * 64 + c for r in range(28, 36) for c in range(28, 36)]
    t = torch.linspace(engine.cfg.rendering.ray_start, engine.cfg.rendering.ray_end, 192)
    pts = origins[0][centre][:, None] + dirs[0][centre][:, None] * t[None, :, None]
    with torch.no_grad():
        sigma = field(pts.reshape(1, -1, 3))[0][0, :, 0].reshape(len(centre), -1)
    weights, _ = interval_weights(sigma[None, :, :, None], t.expand_as(sigma)[None, :, :, None])
    acc = weights[0, :, :, 0].cumsum(1)
    first = (sigma[:, :-1] >= level).float().argmax(1)
    at_level = acc[torch.arange(len(first)), first]
    assert 0.5 * SURFACE_OPACITY < float(at_level.median()) < 2 * SURFACE_OPACITY


def test_nfe_eval_protocol_on_two_heads(tmp_path, monkeypatch):
    from nfe_engine.evaluation.model_eval import evaluate
    from nfe_engine.networks.inception import InceptionV3
    from nfe_engine.training.view_sets import ViewSet

    # the realism figures' plumbing, with untrained Inception weights (the fetched ones: tests/test_inception.py)
    monkeypatch.setattr(InceptionV3, "pretrained", classmethod(lambda cls: cls()))
    result = evaluate(
        "default",
        cache=tmp_path,
        view_set=ViewSet(first_seed=900_000, heads=2, views=2, size=64, yaw_range=35.0),
        parser_cache=tmp_path,
        parser_views=4,
    )
    assert result["set"]["views"] == 4 and result["set"]["size"] == 64
    dis = result["disentanglement"]
    assert dis["label_agreement"] == 1.0 and dis["depth_change"] == 0.0  # Psi_geo never sees F_app
    masks = result["masks"]
    assert 0.0 < masks["miou"] < 1.0 and 0.0 < masks["miou_vs_teacher"] < 1.0
    assert masks["iou"]["background"] > 0.7 and masks["iou_vs_teacher"]["background"] > 0.7
    assert masks["native"]["iou"]["background"] > 0.7 and set(masks["native"]["iou"]) == set(masks["iou"])
    assert 0.0 < result["depth_error"] < 0.1  # of the depth range, where both the model and the world are opaque
    from nfe_engine.engine import EMBEDDED_MODEL
    from nfe_engine.formats.model_file import read_metadata
    from nfe_engine.training.parser import teacher_of

    assert masks["teacher"] == teacher_of(read_metadata(EMBEDDED_MODEL)).name  # the shipped Theta that taught it
    assert result["reconstruction"]["psnr"] > 22 and 0.0 < result["base"]["parser_miou"] < 1.0
    assert result["parser"]["views"] == 4 and result["parser"]["miou"] > 0.8  # Theta on held-out renders
    realism = result["realism"]
    assert (
        realism["images"] == 4 and realism["kid_subset_size"] == 4 and realism["world_floor"]["first_seed"] == 900_002
    )
    for figures in (realism, realism["world_floor"]):
        assert np.isfinite(figures["kid_x1000"]) and figures["fid"] > 0.0 and figures["sharpness"] > 0.0
    assert 0.5 < realism["world_floor"]["sharpness"] < 2.0  # other world heads: about as sharp
