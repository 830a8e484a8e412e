"""How far a set of images is from another in what a viewer sees: FID, KID and a sharpness ratio.

FID and KID compare StyleGAN's Inception-v3 pool features (`networks/inception.py`, 2048-d) of two
sets, as StyleGAN2-ADA's `metrics/frechet_inception_distance.py` and `kernel_inception_distance.py` do:
- FID = |mu_a - mu_b|^2 + tr(S_a + S_b - 2 (S_a S_b)^(1/2)), the Frechet distance of the two Gaussians
  fitted to the features (sample covariances). Biased upward at small N: read it beside the floor;
- KID = the unbiased estimate of the squared MMD with the kernel k(x, y) = (x.y / 2048 + 1)^3, averaged
  over `subsets` random subsets of `min(N, subset_size)` features of each set (ADA: 100 subsets of
  at most 1000). At N <= 1000 every subset is the whole set, so it is the unbiased MMD^2 over all
  features, computed once. Reported x1000, as papers do; it can be slightly negative when two sets
  come from one distribution.
- sharpness = mean |Laplacian| (4-neighbour, per RGB channel, interior pixels) of one set over the
  other's: below 1, the first set is blurrier than the second.
"""

from __future__ import annotations

import numpy as np

KID_SUBSETS = 100
KID_SUBSET_SIZE = 1000


def fid(a: np.ndarray, b: np.ndarray) -> float:
    """a (N, D), b (M, D) features -> the Frechet distance of their Gaussians.

    tr (S_a S_b)^(1/2) is the nuclear norm of A B^T, with A, B the centred features over sqrt(N - 1),
    sqrt(M - 1) (the eigenvalues of S_a S_b = A^T A B^T B are the squared singular values of A B^T):
    exact, and an (N, M) decomposition instead of a (D, D) matrix square root."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    ca = (a - a.mean(0)) / np.sqrt(len(a) - 1)
    cb = (b - b.mean(0)) / np.sqrt(len(b) - 1)
    cross = np.linalg.svd(ca @ cb.T, compute_uv=False).sum()
    mean_term = np.square(a.mean(0) - b.mean(0)).sum()
    return float(mean_term + np.square(ca).sum() + np.square(cb).sum() - 2 * cross)


def kid(
    a: np.ndarray, b: np.ndarray, subsets: int = KID_SUBSETS, subset_size: int = KID_SUBSET_SIZE, seed: int = 0
) -> float:
    """a (N, D), b (M, D) features -> KID (not x1000), StyleGAN2-ADA's estimator and subset scheme."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    d = a.shape[1]
    m = min(len(a), len(b), subset_size)
    if m < 2:
        raise ValueError("KID needs at least two images in each set")
    if m == len(a) == len(b):
        subsets = 1  # every subset is the whole of both sets: one value
    rng = np.random.RandomState(seed)
    total = 0.0
    for _ in range(subsets):
        x = a[rng.choice(len(a), m, replace=False)] if m < len(a) else a
        y = b[rng.choice(len(b), m, replace=False)] if m < len(b) else b
        within = (x @ x.T / d + 1) ** 3 + (y @ y.T / d + 1) ** 3
        between = (x @ y.T / d + 1) ** 3
        total += (within.sum() - np.diag(within).sum()) / (m - 1) - between.sum() * 2 / m
    return float(total / subsets / m)


def laplacian_energy(images: np.ndarray) -> np.ndarray:
    """images (N, H, W, C) uint8 or float -> (N,) mean |4-neighbour Laplacian| over interior pixels and
    channels, in the images' own units (0..255 for uint8)."""
    x = np.asarray(images, np.float64)
    lap = x[:, :-2, 1:-1] + x[:, 2:, 1:-1] + x[:, 1:-1, :-2] + x[:, 1:-1, 2:] - 4 * x[:, 1:-1, 1:-1]
    return np.abs(lap).mean(axis=(1, 2, 3))


def sharpness_ratio(images: np.ndarray, reference: np.ndarray) -> float:
    """Mean |Laplacian| of `images` over that of `reference` (both (N, H, W, C) in the same units)."""
    return float(laplacian_energy(images).mean() / laplacian_energy(reference).mean())


def realism_figures(features: np.ndarray, images: np.ndarray, ref_features: np.ndarray, ref_images: np.ndarray):
    """One set against a reference set: {"kid_x1000", "fid", "sharpness"}. features (N, 2048), images
    (N, H, W, 3) uint8; the reference likewise."""
    return {
        "kid_x1000": 1000 * kid(features, ref_features),
        "fid": fid(features, ref_features),
        "sharpness": sharpness_ratio(images, ref_images),
    }
