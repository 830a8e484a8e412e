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
    "background": 1 / 15, "skin": 3 / 15, "brow": 1 / 75, "glasses": 1 / 75, "ear": 1 / 75, "nose": 1 / 15,
    "mouth": 1 / 75, "lip": 1 / 15, "neck": 1 / 15, "cloth": 1 / 15, "hair": 5 / 15, "hat": 1 / 15,
}


def rgb_uv_histogram(image: torch.Tensor, mask: torch.Tensor | None = None, bins: int = BINS) -> torch.Tensor:
    """image (N, 3, H, W) in [0, 1]; mask (N, H, W) weights or None -> histograms (N, 3, bins, bins), each summing to 1
    (all zeros where the mask is empty). Differentiable in the image."""
    n = image.shape[0]
    x = image.clamp(min=0).reshape(n, 3, -1)
    weight = torch.sqrt((x**2).sum(dim=1) + 1e-12)  # (N, P)
    if mask is not None:
        weight = weight * mask.reshape(n, -1).to(weight)
    logs = torch.log(x + EPS)
    centres = torch.linspace(-RANGE, RANGE, bins, device=image.device, dtype=image.dtype)
    hists = []
    for c, (c1, c2) in enumerate(((1, 2), (0, 2), (0, 1))):
        u = logs[:, c] - logs[:, c1]
        v = logs[:, c] - logs[:, c2]
        ku = 1.0 / (1.0 + ((u[:, :, None] - centres) / SIGMA) ** 2)  # (N, P, bins)
        kv = 1.0 / (1.0 + ((v[:, :, None] - centres) / SIGMA) ** 2)
        hists.append(torch.einsum("np,npi,npj->nij", weight, ku, kv))
    h = torch.stack(hists, dim=1)
    total = h.sum(dim=(1, 2, 3), keepdim=True)
    return torch.where(total > 0, h / total.clamp(min=1e-12), torch.zeros_like(h))


def hellinger(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hellinger distance between normalised histograms (N, ...) -> (N,) in [0, 1]."""
    d = (torch.sqrt(a.clamp(min=0) + 1e-12) - torch.sqrt(b.clamp(min=0) + 1e-12)).flatten(1)
    return torch.sqrt((d**2).sum(dim=1) + 1e-12) / (2**0.5)


def part_histogram_loss(images: torch.Tensor, labels: torch.Tensor, reference: int = 0, weights: dict | None = None) -> torch.Tensor:
    """L_Sim's inner sum: sum_i w_i sum_j H(hist(I_j masked by label i), hist(I_k masked by label i)).

    images (B, 3, H, W) in [0, 1] rendered with the appearance of sample `reference` (k); labels (B, H, W)
    or soft masks (B, 15, H, W). Parts absent from either image of a pair contribute nothing.
    """
    weights = PART_WEIGHTS if weights is None else weights
    total = images.new_zeros(())
    for name, w in weights.items():
        i = LABEL_NAMES.index(name)
        mask = (labels == i).float() if labels.dim() == 3 else labels[:, i]
        hist = rgb_uv_histogram(images, mask)
        present = mask.flatten(1).sum(dim=1) > 0
        ref = hist[reference : reference + 1].expand_as(hist)
        pair = present & present[reference]
        pair[reference] = False
        if pair.any():
            total = total + w * hellinger(hist[pair], ref[pair]).sum()
    return total
