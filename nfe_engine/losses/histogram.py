"""HistoGAN's RGB-uv colour histogram (Afifi et al. 2021) and the part-based histogram loss L_Sim.

For each channel c in (R, G, B) the other two (in RGB order) give log-chroma coordinates
u = log(I_c + eps) - log(I_c1 + eps), v = log(I_c + eps) - log(I_c2 + eps); every pixel votes into a
64 x 64 grid over [-3, 3]^2 with an inverse-quadratic kernel k(d) = 1 / (1 + d^2 / sigma^2),
sigma = 0.02, weighted by its intensity sqrt(R^2 + G^2 + B^2) (and by a mask for part histograms).
The 3 x 64 x 64 histogram is normalised to sum 1; distances are Hellinger:
H(a, b) = sqrt(sum (sqrt(a) - sqrt(b))^2) / sqrt(2).
"""

from __future__ import annotations

import torch

from ..labels import LABEL_NAMES

BINS = 64
RANGE = 3.0
SIGMA = 0.02
EPS = 1e-6

# The official per-label weights w_i of L_Sim (eye, earring and necklace are left out).
PART_WEIGHTS = {
    "background": 1 / 15,
    "skin": 3 / 15,
    "brow": 1 / 75,
    "glasses": 1 / 75,
    "ear": 1 / 75,
    "nose": 1 / 15,
    "mouth": 1 / 75,
    "lip": 1 / 15,
    "neck": 1 / 15,
    "cloth": 1 / 15,
    "hair": 5 / 15,
    "hat": 1 / 15,
}


def rgb_uv_histogram(image: torch.Tensor, mask: torch.Tensor | None = None, bins: int = BINS) -> torch.Tensor:
    """image (N, 3, H, W) in [0, 1]; mask None, (N, H, W) weights, or (N, K, H, W) for K masks at once ->
    histograms (N, 3, bins, bins), or (N, K, 3, bins, bins), each summing to 1 (all zeros where its mask is
    empty). Differentiable in the image. The kernels are computed once for all K masks."""
    n = image.shape[0]
    x = image.clamp(min=0).reshape(n, 3, -1)
    weight = torch.sqrt((x**2).sum(dim=1) + 1e-12)  # (N, P)
    several = mask is not None and mask.dim() == 4
    if mask is None:
        weights = weight[:, None]
    else:
        weights = weight[:, None] * mask.reshape(n, mask.shape[1] if several else 1, -1).to(weight)  # (N, K, P)
    logs = torch.log(x + EPS)
    centres = torch.linspace(-RANGE, RANGE, bins, device=image.device, dtype=image.dtype)
    hists = []
    for c, (c1, c2) in enumerate(((1, 2), (0, 2), (0, 1))):
        u = logs[:, c] - logs[:, c1]
        v = logs[:, c] - logs[:, c2]
        ku = 1.0 / (1.0 + ((u[:, :, None] - centres) / SIGMA) ** 2)  # (N, P, bins)
        kv = 1.0 / (1.0 + ((v[:, :, None] - centres) / SIGMA) ** 2)
        weighted_u = weights[:, :, :, None] * ku[:, None]  # (N, K, P, bins)
        hists.append(torch.matmul(weighted_u.transpose(-1, -2), kv[:, None]))  # (N, K, bins, bins)
    h = torch.stack(hists, dim=2)  # (N, K, 3, bins, bins)
    total = h.sum(dim=(2, 3, 4), keepdim=True)
    h = torch.where(total > 0, h / total.clamp(min=1e-12), torch.zeros_like(h))
    return h if several else h[:, 0]


def hellinger(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hellinger distance between normalised histograms (N, ...) -> (N,) in [0, 1]."""
    d = (torch.sqrt(a.clamp(min=0) + 1e-12) - torch.sqrt(b.clamp(min=0) + 1e-12)).flatten(1)
    return torch.sqrt((d**2).sum(dim=1) + 1e-12) / (2**0.5)


def part_histogram_loss(
    images: torch.Tensor, labels: torch.Tensor, reference: int = 0, weights: dict | None = None
) -> torch.Tensor:
    """L_Sim's inner sum: sum_i w_i sum_j H(hist(I_j masked by label i), hist(I_k masked by label i)).

    images (B, 3, H, W) in [0, 1] rendered with the appearance of sample `reference` (k); labels (B, H, W)
    or soft masks (B, 15, H, W). Parts absent from either image of a pair contribute nothing.
    """
    weights = PART_WEIGHTS if weights is None else weights
    index = [LABEL_NAMES.index(name) for name in weights]
    if labels.dim() == 3:
        masks = (labels[:, None] == torch.tensor(index, device=labels.device)[None, :, None, None]).to(images)
    else:
        masks = labels[:, index].to(images)
    hist = rgb_uv_histogram(images, masks)  # (B, K, 3, bins, bins)
    present = masks.flatten(2).sum(dim=2) > 0  # (B, K)
    pair = present & present[reference : reference + 1]
    pair[reference] = False
    if not pair.any():
        return images.new_zeros(())
    dist = hellinger(hist[pair], hist[reference].expand_as(hist)[pair])
    w = torch.tensor(list(weights.values()), device=images.device, dtype=images.dtype).expand_as(pair)[pair]
    return (w * dist).sum()
