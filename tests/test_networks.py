"""Fast paths of the StyleGAN2 layers against their references."""

import pytest
import torch

from nfe_engine.networks.fir import setup_filter, upfirdn2d, upfirdn2d_reference, upsample2d
from nfe_engine.networks.layers import modulated_conv2d, modulated_conv2d_reference


@pytest.mark.parametrize("up,padding,down", [(1, (1, 1, 1, 1), 1), (2, (2, 1, 2, 1), 1), (1, (1, 2, 0, 1), 2)])
def test_upfirdn2d_fast_equals_reference(up, padding, down):
    x = torch.randn(2, 5, 9, 7)
    f = setup_filter([1, 3, 3, 1])
    torch.testing.assert_close(
        upfirdn2d(x, f, up, down, padding, gain=3.0), upfirdn2d_reference(x, f, up, down, padding, gain=3.0)
    )


def test_upfirdn2d_falls_back_for_non_separable_filter():
    x = torch.randn(1, 2, 6, 6)
    f = torch.rand(3, 3)
    torch.testing.assert_close(upfirdn2d(x, f, padding=(1, 1, 1, 1)), upfirdn2d_reference(x, f, padding=(1, 1, 1, 1)))


def test_upsample2d_of_constant_is_constant_inside():
    x = torch.ones(1, 1, 8, 8)
    y = upsample2d(x, setup_filter([1, 3, 3, 1]))
    assert y.shape == (1, 1, 16, 16)
    torch.testing.assert_close(y[..., 2:-2, 2:-2], torch.ones(1, 1, 12, 12))


@pytest.mark.parametrize("up,demodulate,k", [(1, True, 3), (2, True, 3), (1, False, 1)])
def test_modulated_conv_fast_equals_fused_reference(up, demodulate, k):
    x = torch.randn(3, 8, 10, 10)
    w = torch.randn(6, 8, k, k)
    s = torch.randn(3, 8)
    f = setup_filter([1, 3, 3, 1])
    fast = modulated_conv2d(x, w, s, up=up, demodulate=demodulate, resample_filter=f)
    ref = modulated_conv2d_reference(x, w, s, up=up, demodulate=demodulate, resample_filter=f)
    assert fast.shape == (3, 6, 10 * up, 10 * up)
    torch.testing.assert_close(fast, ref, rtol=1e-4, atol=1e-4)


def test_demodulation_normalises_output_scale():
    x = torch.randn(1, 64, 16, 16)
    w = torch.randn(32, 64, 3, 3)
    y = modulated_conv2d(x, w, torch.rand(1, 64) * 10 + 5)
    # demodulated weights have unit L2 norm per output channel, so outputs stay O(1) whatever the styles
    assert 0.3 < y.std().item() < 3.0


@pytest.mark.parametrize("up,clamp,noise", [(1, None, "const"), (2, 0.5, "const"), (2, None, "none")])
def test_synthesis_layer_fast_equals_reference(up, clamp, noise):
    from nfe_engine.networks.layers import SynthesisLayer

    layer = SynthesisLayer(8, 6, 16, resolution=12, up=up, conv_clamp=clamp)
    with torch.no_grad():
        layer.noise_strength.fill_(0.3)
        layer.bias.normal_()
    x = torch.randn(2, 8, 12 // up, 12 // up)
    w = torch.randn(2, 16)
    with torch.no_grad():
        torch.testing.assert_close(
            layer(x, w, noise, reference=False), layer(x, w, noise, reference=True), rtol=1e-4, atol=1e-5
        )
    # with gradients recorded the fast path stays out of place and differentiable
    x.requires_grad_(True)
    layer(x, w, noise).sum().backward()
    assert x.grad is not None and torch.isfinite(x.grad).all()


def test_synthesis_and_superresolution_fast_equal_reference(tiny_generator):
    g = tiny_generator
    ws = torch.randn(2, g.cfg.num_ws, g.cfg.mapping.w_dim)
    with torch.no_grad():
        fast = g.synthesis(ws)
        ref = g.synthesis(ws, reference=True)
        assert fast.shape == (2, 3, 32, 64, 64)
        torch.testing.assert_close(fast, ref, rtol=1e-3, atol=1e-3 * ref.abs().max().item())
        feats = torch.randn(2, 32, 32, 32)
        torch.testing.assert_close(
            g.superresolve(feats, ws), g.superresolve(feats, ws, reference=True), rtol=1e-3, atol=1e-3
        )
