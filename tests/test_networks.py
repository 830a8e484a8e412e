"""Fast paths of the StyleGAN2 layers against their references."""

import pytest
import torch

from nfe_engine.networks.fir import setup_filter, upfirdn2d, upfirdn2d_reference, upsample2d
from nfe_engine.networks.layers import MODULATIONS, modulated_conv2d, modulated_conv2d_reference, set_modulation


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


@pytest.mark.parametrize("modulate", MODULATIONS)
@pytest.mark.parametrize("n", [1, 3])
@pytest.mark.parametrize("up,demodulate,k", [(1, True, 3), (2, True, 3), (1, False, 1)])
def test_modulated_conv_fast_equals_fused_reference(up, demodulate, k, n, modulate):
    """Both fast forms (weights, activations) against StyleGAN2's grouped form, one sample and a batch,
    with the gain and bias the synthesis layers fold in, channels-last input as the blocks give it."""
    x = torch.randn(n, 8, 10, 10).to(memory_format=torch.channels_last)
    w = torch.randn(6, 8, k, k)
    s = torch.randn(n, 8)
    b = torch.randn(6)
    f = setup_filter([1, 3, 3, 1])
    fast = modulated_conv2d(x, w, s, up, demodulate, f, bias=b, gain=1.5, modulate=modulate)
    ref = modulated_conv2d_reference(x, w, s, up=up, demodulate=demodulate, resample_filter=f)
    assert fast.shape == (n, 6, 10 * up, 10 * up)
    torch.testing.assert_close(fast, ref * 1.5 + b.reshape(1, -1, 1, 1), rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("up", [1, 2])
def test_activation_modulation_has_the_weight_forms_gradients(up):
    """The activation form's backward (no weight gradient when the weight is fixed) gives the same gradients
    for the input, the styles and, when trained, the weight, as the weight form."""
    f = setup_filter([1, 3, 3, 1])
    x0, w0, s0, g = (
        torch.randn(2, 8, 9, 9),
        torch.randn(6, 8, 3, 3),
        torch.randn(2, 8),
        torch.randn(2, 6, 9 * up, 9 * up),
    )
    grads = {}
    for modulate in MODULATIONS:
        x, w, s = (t.clone().requires_grad_() for t in (x0, w0, s0))
        (modulated_conv2d(x, w, s, up, True, f, gain=1.4, modulate=modulate) * g).sum().backward()
        grads[modulate] = (x.grad, w.grad, s.grad)
    for a, b in zip(grads["activations"], grads["weights"], strict=True):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-4)
    with pytest.raises(ValueError, match="modulate"):
        modulated_conv2d(x0, w0, s0, modulate="grouped")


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


@pytest.mark.parametrize("modulate", (*MODULATIONS, "auto"))
def test_synthesis_and_superresolution_fast_equal_reference(tiny_generator, modulate):
    g = tiny_generator
    set_modulation(g, modulate)
    try:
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
    finally:
        set_modulation(g, "auto")


def test_latent_gradient_of_the_synthesis_is_the_same_in_every_form(tiny_generator):
    """d(planes)/d(ws) as an inversion's or an edit's latent optimisation takes it (weights fixed): the
    activation form, the weight form and StyleGAN2's fused reference agree, for one face and a batch."""
    g = tiny_generator
    for n in (1, 2):
        ws0 = torch.randn(n, g.cfg.num_ws, g.cfg.mapping.w_dim)
        probe = torch.randn(n, 3, 32, 64, 64)
        grads = {}
        for form in ("reference", *MODULATIONS):
            set_modulation(g, "weights" if form == "reference" else form)
            ws = ws0.clone().requires_grad_()
            (grads[form],) = torch.autograd.grad((g.synthesis(ws, reference=form == "reference") * probe).sum(), ws)
        set_modulation(g, "auto")
        # atol 1e-3 of the largest entry: a pre-activation within float rounding of the leaky ReLU's kink takes
        # the other slope in one form (seen: 3e-4 of the largest, either fast form against the reference)
        scale = grads["reference"].abs().max().item()
        for form in MODULATIONS:
            torch.testing.assert_close(grads[form], grads["reference"], rtol=1e-3, atol=1e-3 * scale)


def test_auto_modulation_takes_the_activation_form_where_a_gradient_is_recorded():
    from nfe_engine.networks.layers import _modulation

    x, s = torch.randn(1, 2, 3, 3), torch.randn(1, 2)
    assert _modulation("auto", x, s) == "weights"  # a render: nothing asks for a gradient
    assert _modulation("auto", x, s.clone().requires_grad_()) == "activations"  # a latent optimisation
    assert _modulation("auto", x.clone().requires_grad_(), s) == "activations"  # generator tuning
    with torch.no_grad():
        assert _modulation("auto", x, s.clone().requires_grad_()) == "weights"
    assert _modulation("weights", x, s.clone().requires_grad_()) == "weights"
