"""Fast paths of the mask edit (issue 24) held against the reference path on the tiny preset."""

import numpy as np
import torch

from nfe_engine.camera import Camera
from nfe_engine.editing.mask_edit import lpips_shrink
from nfe_engine.engine import Engine
from nfe_engine.labels import label_index

CAM = Camera.orbit(20, 5)


def _edit(engine, face, size, steps, **options):
    labels = engine.render(face, CAM, size, ("labels",), jitter=False)["labels"]
    target = labels.copy()
    s = size // 64
    target[8 * s : 24 * s, 16 * s : 48 * s] = label_index("hair")
    target[40 * s : 52 * s, 24 * s : 40 * s] = label_index("lip")
    return engine.edit(face, CAM, target, steps=steps, size=size, **options)


def testlpips_shrink_is_the_identity_where_no_shrink_is_needed(tiny_engine):
    x = torch.rand(1, 3, 64, 64)
    assert lpips_shrink(64, None)(x) is x and lpips_shrink(64, 64)(x) is x and lpips_shrink(64, 256)(x) is x
    assert lpips_shrink(128, 64)(torch.rand(1, 3, 128, 128)).shape == (1, 3, 64, 64)
    face = tiny_engine.generate(seed=3)
    reference = _edit(tiny_engine, face, 64, 3, lpips_size=None)
    for lpips_size in (64, 256):  # the default (256) leaves an edit at or under 256 px bit-identical
        assert _edit(tiny_engine, face, 64, 3, lpips_size=lpips_size).ws.equal(reference.ws)


def test_lpips_at_half_size_edits_as_the_reference(tiny_engine):
    """LPIPS on the image shrunk 2x (as 512 -> 256 on a large model) moves the latent as the reference path
    does: the two offsets agree at cosine > 0.9 and the edited masks on > 97 % of pixels (measured on the
    tiny preset's random weights: cosine 0.9996, every pixel)."""
    face = tiny_engine.generate(seed=3)
    ref = _edit(tiny_engine, face, 128, 8, lpips_size=None)
    fast = _edit(tiny_engine, face, 128, 8, lpips_size=64)
    d_ref, d_fast = (e.ws - face.ws for e in (ref, fast))
    cosine = float(torch.nn.functional.cosine_similarity(d_ref.flatten(), d_fast.flatten(), dim=0))
    masks = [tiny_engine.render(e, CAM, 128, ("labels",), jitter=False)["labels"] for e in (ref, fast)]
    agree = float(np.mean(masks[0] == masks[1]))
    print(f"cosine {cosine:.4f}, mask agreement {agree:.4f}")
    assert not fast.ws.equal(ref.ws)  # the shortcut is taken
    assert cosine > 0.9 and agree > 0.97


def test_an_edit_without_the_coarse_gradients_takes_the_reference_loss_and_direction(tiny_engine):
    """Leaving out the coarse pass's gradients keeps each step's loss value (the first step's, before the
    paths part, exactly) and moves the offset as the reference does: cosine > 0.95 after 8 steps (measured
    on the tiny preset's random weights: 0.989)."""
    face = tiny_engine.generate(seed=3)
    runs = []
    for options in ({}, {"coarse_grad": False}):
        losses = []
        edited = _edit(tiny_engine, face, 64, 8, progress=lambda s, n, t, out=losses: out.append(t), **options)
        runs.append((edited.ws - face.ws, losses))
    (ref_delta, ref_losses), (delta, losses) = runs
    assert losses[0] == ref_losses[0] and not delta.equal(ref_delta)
    cosine = float(torch.nn.functional.cosine_similarity(ref_delta.flatten(), delta.flatten(), dim=0))
    assert cosine > 0.95


def test_bench_edit_paths_times_each_path():
    from nfe_engine.evaluation.bench import EDIT_PATHS, bench_edit_paths

    out = bench_edit_paths("init:tiny", steps=2)
    assert set(out["paths"]) == set(EDIT_PATHS) and all(p["per_step_s"] > 0 for p in out["paths"].values())
    turns = bench_edit_paths("init:tiny", steps=2, rounds=2, paths=("default",))  # the reference always beside
    assert set(turns["paths"]) == {"reference", "default"}
    assert all(len(p["rounds_s"]) == 2 for p in turns["paths"].values())


def test_an_edit_with_modulated_activations_is_the_weight_forms_edit():
    """The synthesis layers' activation form of the modulated convolution (the default) edits as the weight
    form (the reference for it): each step's losses agree to float rounding and the offsets point the same
    way (Adam's first steps are nearly sign steps, so a latent gradient entry within rounding of 0 may
    differ: the offsets are compared by direction, not entry by entry). In fp32: on a CPU with native bf16
    the default precision rounds each form's convolutions to bf16, further apart than float rounding."""
    from nfe_engine.networks.layers import set_modulation

    tiny_engine = Engine.load("init:tiny", precision="fp32")
    face = tiny_engine.generate(seed=3)
    runs = {}
    try:
        for modulate in ("weights", "activations"):
            set_modulation(tiny_engine.generator, modulate)
            losses = []
            edited = _edit(tiny_engine, face, 64, 4, progress=lambda s, n, t, out=losses: out.append(t))
            runs[modulate] = (edited.ws - face.ws, losses)
    finally:
        set_modulation(tiny_engine.generator, "auto")
    (d_w, l_w), (d_a, l_a) = runs["weights"], runs["activations"]
    for a, b in zip(l_a, l_w, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-3, atol=1e-5)
    assert float(torch.nn.functional.cosine_similarity(d_a.flatten(), d_w.flatten(), dim=0)) > 0.99


def test_bench_invert_paths_times_each_path():
    from nfe_engine.evaluation.bench import INVERT_PATHS, bench_invert_paths

    out = bench_invert_paths("init:tiny", steps=2)
    assert set(out["paths"]) == set(INVERT_PATHS)
    assert all(p["w_step_s"] > 0 and p["tuning_step_s"] > 0 for p in out["paths"].values())


def test_a_window_of_the_super_resolution_is_the_whole_images_in_its_valid_part(tiny_engine):
    """`sr_window`'s valid part of a window's super-resolved image equals the whole image's there (every layer
    is local), and the window's own loss is 0 where nothing changed (its margin, which differs, is not compared)."""
    from nfe_engine.editing.mask_edit import WindowKeep, sr_window

    g = tiny_engine.generator
    R = g.superresolution.cfg.input_resolution
    roi = torch.zeros(4 * R, 4 * R, dtype=torch.bool)
    roi[40:60, 50:90] = True
    window = sr_window(roi, 4 * R, R, R)
    top, bottom, left, right = window.input
    assert top < 40 // 4 and bottom > 60 // 4 and left < 50 // 4 and right > 90 // 4 and (bottom - top) < R
    features, ws = torch.randn(1, 32, R, R), tiny_engine.generate(seed=1).ws
    with torch.no_grad():
        whole = g.superresolve(features, ws)
        part = g.superresolve(features, ws, window=window.input)
    vt, vb, vl, vr = (4 * v for v in window.valid)
    inner = part[..., vt - 4 * top : vb - 4 * top, vl - 4 * left : vr - 4 * left]
    assert torch.allclose(inner, whole[..., vt:vb, vl:vr], atol=1e-5)
    held = WindowKeep(window, features, whole, (~roi).float()[None, None])
    assert float(held.image_mse(part)) < 1e-10 and float(held.feature_mse(features)) == 0
    assert sr_window(torch.ones(4 * R, 4 * R, dtype=torch.bool), 4 * R, R, R) is None  # the whole image: no window
    assert sr_window(roi[::2, ::2], 2 * R, R, R) is None  # a loss size the super-resolution does not make


def test_what_the_free_features_of_a_window_reach_lies_in_its_valid_part(tiny_engine):
    """Neural features changed only inside `Window.free` change the whole super-resolved image only inside
    `Window.valid`, also where the neural image is resized on its way in (16² features, a 32² input)."""
    from nfe_engine.editing.mask_edit import sr_window

    g = tiny_engine.generator
    R = g.superresolution.cfg.input_resolution
    r = R // 2
    roi = torch.zeros(4 * R, 4 * R, dtype=torch.bool)
    roi[30:44, 70:80] = True
    window = sr_window(roi, 4 * R, R, r)
    t, b, le, ri = window.free  # the neural pixels wholly inside it, which the features' loss leaves free
    ft, fb, fl, fr = -(-t * r // R), b * r // R, -(-le * r // R), ri * r // R
    features, ws = torch.randn(1, 32, r, r), tiny_engine.generate(seed=1).ws
    changed = features.clone()
    changed[..., ft:fb, fl:fr] += torch.randn_like(changed[..., ft:fb, fl:fr])
    with torch.no_grad():
        moved = (g.superresolve(changed, ws) - g.superresolve(features, ws)).abs().amax(1)[0] > 1e-5
    outside = torch.ones_like(moved)
    vt, vb, vl, vr = (4 * v for v in window.valid)
    outside[vt:vb, vl:vr] = False
    assert moved.any() and not (moved & outside).any()


def test_an_edit_through_a_window_moves_the_latent_as_the_whole_images_edit(tiny_engine):
    """The window path (the default) edits as the reference's whole-image loss: the same first step (a
    whole-image step), then offsets that agree at cosine > 0.9 after 8 steps and edited masks on > 97 % of
    pixels (measured on the tiny preset's random weights: cosine 0.995, every pixel)."""
    face = tiny_engine.generate(seed=3)
    target = tiny_engine.render(face, CAM, 128, ("labels",), jitter=False)["labels"].copy()
    target[16:40, 40:72] = label_index("hair")  # a window of 18 x 24 of the 32 x 32 input pixels
    runs = []
    for preserve in ("image", "window"):
        losses = []
        progress = lambda s, n, t, o=losses: o.append(t)  # noqa: E731
        edited = tiny_engine.edit(face, CAM, target, steps=8, size=128, preserve=preserve, progress=progress)
        runs.append((edited, losses))
    (ref, ref_losses), (fast, losses) = runs
    assert losses[0] == ref_losses[0] and not fast.ws.equal(ref.ws)
    d_ref, d_fast = (e.ws - face.ws for e in (ref, fast))
    cosine = float(torch.nn.functional.cosine_similarity(d_ref.flatten(), d_fast.flatten(), dim=0))
    masks = [tiny_engine.render(e, CAM, 128, ("labels",), jitter=False)["labels"] for e in (ref, fast)]
    agree = float(np.mean(masks[0] == masks[1]))
    print(f"cosine {cosine:.4f}, mask agreement {agree:.4f}")
    assert cosine > 0.9 and agree > 0.97
