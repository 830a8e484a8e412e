"""FID, KID and the sharpness ratio against plain references (StyleGAN2-ADA's formulas, hand sums)."""

import numpy as np
import pytest
import scipy.linalg
import torch
import torch.nn.functional as F

from nfe_engine.evaluation.realism import fid, kid, laplacian_energy, sharpness_ratio


def _ada_fid(a, b):
    """StyleGAN2-ADA's compute_fid: scipy's matrix square root of the product of the covariances."""
    mu_a, mu_b = a.mean(0), b.mean(0)
    s_a, s_b = np.cov(a, rowvar=False), np.cov(b, rowvar=False)
    root, _ = scipy.linalg.sqrtm(np.dot(s_a, s_b), disp=False)
    return float(np.real(np.square(mu_a - mu_b).sum() + np.trace(s_a + s_b - root * 2)))


def _ada_kid(a, b, subsets, subset_size, seed=0):
    """StyleGAN2-ADA's compute_kid, line for line."""
    n = a.shape[1]
    m = min(min(a.shape[0], b.shape[0]), subset_size)
    rng = np.random.RandomState(seed)
    t = 0
    for _ in range(subsets):
        x = a[rng.choice(a.shape[0], m, replace=False)]
        y = b[rng.choice(b.shape[0], m, replace=False)]
        within = (x @ x.T / n + 1) ** 3 + (y @ y.T / n + 1) ** 3
        between = (x @ y.T / n + 1) ** 3
        t += (within.sum() - np.diag(within).sum()) / (m - 1) - between.sum() * 2 / m
    return t / subsets / m


def _mmd2_unbiased(a, b):
    """The unbiased squared MMD with k(x, y) = (x.y / d + 1)^3, as explicit sums over pairs."""
    d, m = a.shape[1], len(a)

    def k(x, y):
        return (float(np.dot(x, y)) / d + 1) ** 3

    xx = sum(k(a[i], a[j]) for i in range(m) for j in range(m) if i != j)
    yy = sum(k(b[i], b[j]) for i in range(m) for j in range(m) if i != j)
    xy = sum(k(a[i], b[j]) for i in range(m) for j in range(m))
    return (xx + yy) / (m * (m - 1)) - 2 * xy / m**2


@pytest.mark.parametrize("n,d", [(40, 8), (6, 16)])  # the second: fewer images than dimensions (singular covariances)
def test_fid_equals_the_matrix_square_root_formula(n, d):
    rng = np.random.default_rng(0)
    a = rng.normal(size=(n, d))
    b = 0.7 * rng.normal(size=(n + 3, d)) @ rng.normal(size=(d, d)) + 0.5
    assert fid(a, b) == pytest.approx(_ada_fid(a, b), rel=1e-6, abs=1e-8)
    assert fid(a, a) == pytest.approx(0.0, abs=1e-9)
    assert fid(a, a + 2.0) == pytest.approx(4.0 * d, rel=1e-9)  # a shift of the mean only: |mu_a - mu_b|^2


def test_kid_is_the_unbiased_mmd_and_follows_adas_subsets():
    rng = np.random.default_rng(1)
    a, b = rng.normal(size=(7, 5)), rng.normal(loc=0.3, size=(7, 5))
    assert kid(a, b) == pytest.approx(_mmd2_unbiased(a, b), rel=1e-9)  # N <= 1000: the whole sets, once
    a, b = rng.normal(size=(10, 5)), rng.normal(size=(12, 5))
    assert kid(a, b, subsets=7, subset_size=5) == pytest.approx(_ada_kid(a, b, 7, 5), rel=1e-9)
    near = kid(a, rng.normal(size=(12, 5)))
    far = kid(a, rng.normal(loc=1.0, size=(12, 5)))
    assert abs(near) < far


def test_laplacian_of_a_checkerboard_and_of_a_flat_image():
    board = (np.indices((8, 8)).sum(0) % 2).astype(np.float64)[None, :, :, None]
    assert laplacian_energy(board)[0] == pytest.approx(4.0)  # every interior pixel: 4 neighbours of the other value
    assert laplacian_energy(np.full((1, 8, 8, 3), 0.3))[0] == 0.0


def test_a_blurred_copy_is_less_sharp():
    rng = np.random.default_rng(2)
    images = (rng.random((3, 32, 32, 3)) * 255).astype(np.uint8)
    x = torch.from_numpy(images).permute(0, 3, 1, 2).double()
    blurred = F.avg_pool2d(F.pad(x, (1, 1, 1, 1), mode="replicate"), 3, stride=1)
    blurred = blurred.round().permute(0, 2, 3, 1).numpy().astype(np.uint8)
    assert sharpness_ratio(images, images) == 1.0
    assert sharpness_ratio(blurred, images) < 0.5 < 2.0 < sharpness_ratio(images, blurred)
