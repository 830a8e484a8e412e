"""NeRFFaceEditing's disentanglement of tri-planes (Sec. 3.2): AdaIN statistics as appearance.

Each of the 96 plane channels is normalised by its own mean and standard deviation over (H, W), as the
authors' code does (unbiased std, eps added to the std). The statistics are the face's appearance
F_app; the normalised planes carry its geometry. De-normalising with another face's statistics is the
Controllable Appearance Module (CAM): colours change, the geometry decoder's input cannot.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

EPS = 1e-8


@dataclass
class AppearanceStats:
    """F_app: per-channel mean and std of a face's planes, each (N, 3, 32)."""

    mean: torch.Tensor
    std: torch.Tensor

    def lerp(self, other: AppearanceStats, t: float) -> AppearanceStats:
        """Linear interpolation from self (t=0) to other (t=1)."""
        return AppearanceStats(torch.lerp(self.mean, other.mean, t), torch.lerp(self.std, other.std, t))

    def to(self, device) -> AppearanceStats:
        return AppearanceStats(self.mean.to(device), self.std.to(device))


def normalise(planes: torch.Tensor) -> tuple[torch.Tensor, AppearanceStats]:
    """planes: (N, 3, C, H, W) -> normalised planes (same shape), F_app."""
    mean = planes.mean(dim=(-1, -2), keepdim=True)
    std = planes.std(dim=(-1, -2), keepdim=True)
    return (planes - mean) / (std + EPS), AppearanceStats(mean[..., 0, 0], std[..., 0, 0])


def denormalise(normalised: torch.Tensor, stats: AppearanceStats) -> torch.Tensor:
    """The CAM: normalised planes (N, 3, C, H, W) with F_app (N, 3, C) -> planes."""
    return normalised * stats.std[..., None, None] + stats.mean[..., None, None]
