import pickle

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from nfe_engine.errors import CheckpointError, NFEError
from nfe_engine.formats import pretrained as weights
from nfe_engine.losses.lpips import LPIPS


@pytest.fixture(scope="module")
def lpips():
    if not weights.weights_path("lpips_vgg16").is_file():
        pytest.fail("LPIPS weights missing: the test command runs `nfe weights fetch` (scripts/setup_env.sh)")
    return LPIPS.pretrained()


@pytest.fixture(scope="module")
def image():
    g = torch.Generator().manual_seed(0)
    x = torch.linspace(-1, 1, 96)
    base = torch.stack(
        [torch.sin(4 * x)[None, :] * torch.cos(3 * x)[:, None], x[None, :].expand(96, 96), x[:, None].expand(96, 96)]
    )
    return (0.8 * base + 0.1 * torch.randn(3, 96, 96, generator=g)).clamp(-1, 1)[None]


def test_identity_zero_and_symmetric(lpips, image):
    other = image.flip(-1)
    assert lpips(image, image).item() == 0.0
    assert lpips(image, other).item() == pytest.approx(lpips(other, image).item(), rel=1e-5)
    assert lpips(image, other).item() > 0.05


def test_grows_with_noise_and_blur(lpips, image):
    g = torch.Generator().manual_seed(1)
    noise = torch.randn(image.shape, generator=g)
    d_noise = [lpips(image, image + s * noise).item() for s in (0.02, 0.1, 0.3)]
    assert d_noise[0] < d_noise[1] < d_noise[2]
    blurs = [F.avg_pool2d(F.pad(image, (k // 2,) * 4, mode="replicate"), k, stride=1) for k in (3, 5, 9)]
    d_blur = [lpips(image, b).item() for b in blurs]
    assert d_blur[0] < d_blur[1] < d_blur[2]


def test_gradient_reaches_inputs(lpips, image):
    x = (image + 0.1).clone().requires_grad_()
    lpips(x, image).sum().backward()
    assert x.grad.abs().sum() > 0
    assert all(p.grad is None for p in lpips.parameters())


def test_flax_conversion_transposes_kernels(tmp_path, monkeypatch):
    monkeypatch.setenv("NFE_DATA_DIR", str(tmp_path))
    rng = np.random.default_rng(0)
    tree = {
        "VGG16_0": {
            f"Conv_{i}": {
                "kernel": rng.normal(size=(3, 3, ci, co)).astype(np.float32),
                "bias": rng.normal(size=co).astype(np.float32),
            }
            for i, (ci, co) in enumerate(
                [(3, 64), (64, 64), (64, 128), (128, 128), (128, 256), (256, 256), (256, 256), (256, 512)]
                + [(512, 512)] * 5
            )
        },
        **{
            f"NetLinLayer_{i}": {"Conv_0": {"kernel": rng.normal(size=(1, 1, c, 1)).astype(np.float32)}}
            for i, c in enumerate((64, 128, 256, 512, 512))
        },
    }
    path = tmp_path / "vgg16.ckpt"
    path.write_bytes(pickle.dumps(tree, protocol=3))
    weights.convert_pickle(path, "lpips_vgg16")
    model = LPIPS.pretrained()
    k = tree["VGG16_0"]["Conv_2"]["kernel"]
    assert torch.equal(model.net.convs[2].weight, torch.from_numpy(k.transpose(3, 2, 0, 1).copy()))
    assert torch.equal(
        model.lins[4].weight.flatten(), torch.from_numpy(tree["NetLinLayer_4"]["Conv_0"]["kernel"].flatten())
    )


def test_missing_weights_name_the_command(tmp_path, monkeypatch):
    monkeypatch.setenv("NFE_DATA_DIR", str(tmp_path))
    with pytest.raises(NFEError, match="nfe weights fetch"):
        LPIPS.pretrained()


def test_weight_pickle_cannot_run_code(tmp_path):
    class Evil:
        def __reduce__(self):
            return (print, ("owned",))

    path = tmp_path / "evil.ckpt"
    path.write_bytes(pickle.dumps({"a": Evil()}))
    with pytest.raises(CheckpointError, match="builtins.print"):
        weights.convert_pickle(path, "lpips_vgg16")
    path.write_bytes(pickle.dumps({"a": np.array([object()], dtype=object)}))
    with pytest.raises(CheckpointError):
        weights.convert_pickle(path, "lpips_vgg16")


def test_distance_to_precomputed_features_equals_the_pair_distance(lpips):
    torch.manual_seed(3)
    a, b = torch.rand(2, 3, 64, 64) * 2 - 1, torch.rand(2, 3, 64, 64) * 2 - 1
    with torch.no_grad():
        reference = lpips.features(b)
    torch.testing.assert_close(lpips.distance(a, reference), lpips(a, b))
