"""bf16 autocast for training: the march stays float32, a training step's loss and gradient stay near fp32's."""

import contextlib

import pytest
import torch

from nfe_engine.camera import Camera
from nfe_engine.engine import EMBEDDED_MODEL
from nfe_engine.errors import NFEError
from nfe_engine.evaluation.bench import _training_steps, gradient
from nfe_engine.formats.model_file import load_model
from nfe_engine.model.precision import resolve_precision, training_autocast

native_bf16 = pytest.mark.skipif(
    resolve_precision("auto", "cpu") != "bf16" or not EMBEDDED_MODEL.is_file(),
    reason="this CPU has no native bf16, or this build has no embedded model",
)


def test_precision_names():
    with pytest.raises(NFEError, match="accepted: auto, fp32, bf16"):
        resolve_precision("fp16", "cpu")
    assert isinstance(training_autocast("cpu", "fp32"), contextlib.nullcontext)
    with training_autocast("cpu", "bf16"):
        assert torch.is_autocast_enabled("cpu")


@native_bf16
def test_render_under_autocast_marches_in_float32():
    G, _ = load_model(EMBEDDED_MODEL)
    G = G.eval()
    ws = G.mapping(torch.randn(1, G.cfg.mapping.z_dim), torch.from_numpy(Camera.frontal().label()).float()[None])
    cam = torch.from_numpy(Camera.orbit(20.0, 5.0).label()).float()[None]
    with torch.no_grad():
        ref = G(ws, cam, jitter=False)
        with training_autocast("cpu", "bf16"):
            low = G(ws, cam, jitter=False)
    for key in ("rgb_raw", "depth", "opacity", "logits", "image"):
        assert low[key].dtype == torch.float32, key
    # measured: opacity within 0.004, depth within 0.0002 on average, image 58 dB, every label the same;
    # with the rays in bf16 too it was 0.32, 0.013 and 42 dB
    assert (low["opacity"] - ref["opacity"]).abs().max() < 0.02
    assert (low["depth"] - ref["depth"]).abs().mean() < 0.002  # engine units; the depth range is 1.05
    mse = ((low["image"] - ref["image"]) ** 2).mean()
    assert 10 * torch.log10(4.0 / mse) > 48.0
    assert (low["logits"].argmax(1) == ref["logits"].argmax(1)).float().mean() > 0.995


@pytest.fixture(scope="module")
def training_steps():
    return _training_steps()


@native_bf16
@pytest.mark.parametrize("stage", ["base", "world"])
def test_training_step_under_bf16_stays_near_fp32(training_steps, stage):
    loss_fn, params = training_steps[stage]
    loss32, terms32 = loss_fn("fp32")
    loss16, terms16 = loss_fn("bf16")
    assert float(loss16.detach()) == pytest.approx(float(loss32.detach()), rel=0.02)
    assert set(terms16) == set(terms32)
    g32, g16 = gradient(loss32, params), gradient(loss16, params)
    # the world step's L_Sim splits pixels by an argmax of the rendered labels, which bf16 flips at near-ties
    # (its own gradient's cosine with fp32's: about 0.7; every other term's above 0.998)
    assert torch.nn.functional.cosine_similarity(g32, g16, 0) > (0.95 if stage == "base" else 0.85)
    assert 0.8 < float(g16.norm() / g32.norm()) < 1.25
