"""Theta: the BiSeNet architecture with the public key names, safe loading, label merging."""

import os
import pickle

import pytest
import torch

from nfe_engine.errors import CheckpointError
from nfe_engine.labels import CELEBAMASK_TO_LABEL
from nfe_engine.networks.face_parser import BiSeNet, celebamask_to_labels, load_bisenet_pth

# a sample of the public face-parsing checkpoint's keys and shapes (zllrunning/face-parsing.PyTorch)
PUBLIC_KEYS = {
    "cp.resnet.conv1.weight": (64, 3, 7, 7),
    "cp.resnet.layer2.0.downsample.0.weight": (128, 64, 1, 1),
    "cp.resnet.layer4.1.bn2.running_var": (512,),
    "cp.arm16.conv.conv.weight": (128, 256, 3, 3),
    "cp.arm32.conv_atten.weight": (128, 128, 1, 1),
    "cp.arm32.bn_atten.weight": (128,),
    "cp.conv_head32.conv.weight": (128, 128, 3, 3),
    "cp.conv_avg.conv.weight": (128, 512, 1, 1),
    "ffm.convblk.conv.weight": (256, 256, 1, 1),
    "ffm.conv1.weight": (64, 256, 1, 1),
    "ffm.conv2.weight": (256, 64, 1, 1),
    "conv_out.conv.conv.weight": (256, 256, 3, 3),
    "conv_out.conv_out.weight": (19, 256, 1, 1),
    "conv_out16.conv.conv.weight": (64, 128, 3, 3),
    "conv_out32.conv_out.weight": (19, 64, 1, 1),
}


def test_architecture_has_the_public_keys_and_shapes():
    state = BiSeNet(19).state_dict()
    for key, shape in PUBLIC_KEYS.items():
        assert tuple(state[key].shape) == shape, key
    assert (
        sum(
            v.numel()
            for k, v in state.items()
            if not k.endswith(("running_mean", "running_var", "num_batches_tracked"))
        )
        == 13_300_416
    )


def test_public_checkpoint_loads_with_weights_only(tmp_path):
    torch.manual_seed(0)
    fresh = BiSeNet(19).state_dict()  # a freshly initialised net, perturbed, stands in for trained weights
    state = {k: v + 0.01 * torch.rand_like(v) for k, v in fresh.items() if not k.endswith("num_batches_tracked")}
    path = tmp_path / "79999_iter.pth"
    torch.save(state, path)
    parser = load_bisenet_pth(path)
    loaded = parser.net.state_dict()
    assert all(torch.equal(loaded[k], v) for k, v in state.items())
    logits = parser.logits(torch.rand(1, 3, 64, 64))
    assert logits.shape == (1, 15, 64, 64)
    torch.testing.assert_close(logits.exp().sum(1), torch.ones(1, 64, 64))


def test_malicious_checkpoint_is_refused(tmp_path):
    sentinel = tmp_path / "sentinel"

    class Evil:
        def __reduce__(self):
            return (os.system, (f"touch {sentinel}",))

    path = tmp_path / "evil.pth"
    with open(path, "wb") as f:
        pickle.dump({"cp.resnet.conv1.weight": Evil()}, f)
    with pytest.raises(CheckpointError, match="not a readable PyTorch state dict"):
        load_bisenet_pth(path)
    assert not sentinel.exists()
    torch.save({"foo": torch.zeros(1)}, tmp_path / "other.pth")
    with pytest.raises(CheckpointError, match="does not match the public BiSeNet"):
        load_bisenet_pth(tmp_path / "other.pth")


def test_celebamask_classes_merge_into_ours():
    logits = torch.full((1, 19, 1, 1), -20.0)
    logits[0, 2] = logits[0, 3] = 5.0  # left and right brow
    merged = celebamask_to_labels(logits)
    assert merged.argmax(1).item() == 2  # brow
    assert merged[0, 2].exp().item() == pytest.approx(1.0, abs=1e-6)
    assert len(CELEBAMASK_TO_LABEL) == 19


def test_detail_decoder_predicts_at_full_size_and_keeps_the_public_keys():
    torch.manual_seed(0)
    plain, detailed = BiSeNet(15, 0.25), BiSeNet(15, 0.25, detail=True)
    extra = set(detailed.state_dict()) - set(plain.state_dict())
    assert extra and all(k.startswith("detail.") for k in extra)
    assert set(plain.state_dict()) <= set(detailed.state_dict())
    x = torch.randn(2, 3, 64, 64)
    main, aux = detailed.train()(x, aux=True)
    assert main.shape == (2, 15, 64, 64) and len(aux) == 3 and all(a.shape == main.shape for a in aux)
    _, aux_plain = plain.train()(x, aux=True)
    assert len(aux_plain) == 2
    detailed.eval()
    assert detailed(x).shape == (2, 15, 64, 64)


def test_full_resolution_stage_starts_where_the_half_resolution_decoder_left_off():
    """Level 2 adds a residual stage at the input's size (the image as its skip) whose last conv is
    zero: loaded with a level-1 parser's weights it predicts the same logits until it is trained."""
    torch.manual_seed(0)
    half, full = BiSeNet(15, 0.25, detail=1).eval(), BiSeNet(15, 0.25, detail=2).eval()
    missing, unexpected = full.load_state_dict(half.state_dict(), strict=False)
    assert not unexpected and missing and all(k.startswith("detail.up1.") for k in missing)
    x = torch.randn(2, 3, 64, 64)
    with torch.no_grad():
        torch.testing.assert_close(full(x), half(x), atol=1e-5, rtol=1e-5)
    main, aux = full.train()(x, aux=True)
    main.square().mean().backward()
    assert full.detail.up1[1].weight.grad.abs().sum() > 0  # the new stage learns


def test_an_unknown_detail_level_is_refused(tmp_path):
    from safetensors.torch import save_file

    from nfe_engine.errors import CheckpointError
    from nfe_engine.training.parser import PARSER_FORMAT, load_parser

    with pytest.raises(ValueError, match="detail must be one of"):
        BiSeNet(15, 0.25, detail=3)
    net = BiSeNet(15, 0.25, detail=1)
    meta = {"format": PARSER_FORMAT, "n_classes": "15", "width": "0.25", "input_size": "64", "detail": "7"}
    save_file({k: v.contiguous() for k, v in net.state_dict().items()}, str(tmp_path / "p.safetensors"), metadata=meta)
    with pytest.raises(CheckpointError, match="detail level '7'"):
        load_parser(tmp_path / "p.safetensors")
