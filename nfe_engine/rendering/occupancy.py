"""Empty space skipped: a face's own occupancy grid, and a field asked only where the grid is occupied.

EG3D marches 48 + 48 samples on every ray through the whole box, and on a head most of them are in
empty space (on the default model about 70 % of the coarse and 40 % of the fine samples). A grid of
the box's cells, built once from the face's own density (cell centres, then dilated by a cell so that
a surface between centres is kept), says where density can be; `SparseField` decodes only the samples
in occupied cells and gives the rest no density and no features. A render through it differs from the
full render only by the opacity the skipped samples would have added, each below `EMPTY_OPACITY` over
a coarse sample (`tests/test_occupancy.py` holds the two within a stated tolerance on the default model).
For renders only: an edit or an inversion changes the density as it goes, and a skipped sample has no
gradient.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

EMPTY_OPACITY = 1e-4  # a cell whose centres' density gives less over one coarse ray sample is empty
GRID_RESOLUTION = 64  # cells a side: 262,144 density queries to build, a sixth of a 128² render's


def cell_centres(resolution: int, box: float, device=None) -> torch.Tensor:
    """The centres of a resolution³ lattice of cells over [-box/2, box/2]^3 -> (1, resolution³, 3), (x, y, z) order."""
    c = (torch.arange(resolution, device=device, dtype=torch.float32) + 0.5) / resolution * box - box / 2
    return torch.stack(torch.meshgrid(c, c, c, indexing="ij"), dim=-1).reshape(1, -1, 3)


class OccupancyGrid:
    """occupied (N, R, R, R) bool over the cube [-box/2, box/2]^3, indexed (x, y, z)."""

    def __init__(self, occupied: torch.Tensor, box: float):
        self.occupied = occupied
        self.box = box

    @classmethod
    @torch.no_grad()
    def of_field(
        cls, field, box: float, sample_length: float, resolution: int = GRID_RESOLUTION, chunk: int = 1 << 17
    ) -> OccupancyGrid:
        """The grid of `field` (N faces): a cell is occupied when its centre's or a neighbour's density
        would give a ray sample of `sample_length` an opacity of EMPTY_OPACITY or more."""
        n = field.planes.shape[0]
        pts = cell_centres(resolution, box, field.planes.device)
        sigma = torch.cat(
            [field.density(pts[:, i : i + chunk].expand(n, -1, -1)) for i in range(0, pts.shape[1], chunk)], 1
        )
        opacity = -torch.expm1(-F.softplus(sigma.float() - 1) * sample_length)  # as the ray marcher's
        full = (opacity >= EMPTY_OPACITY).reshape(n, 1, resolution, resolution, resolution).float()
        return cls(F.max_pool3d(full, 3, stride=1, padding=1)[:, 0] > 0, box)

    def lookup(self, points: torch.Tensor) -> torch.Tensor:
        """points (N, M, 3) -> (N, M) bool: in an occupied cell, or outside the grid (a point out of the box
        still projects onto a plane it is within, so it may have density: it is not skipped)."""
        r = self.occupied.shape[-1]
        cell = torch.floor((points / self.box + 0.5) * r).long()
        outside = ((cell < 0) | (cell >= r)).any(-1)
        cell = cell.clamp(0, r - 1)
        flat = (cell[..., 0] * r + cell[..., 1]) * r + cell[..., 2]
        return outside | torch.gather(self.occupied.reshape(self.occupied.shape[0], -1), 1, flat)

    def share(self) -> float:
        """The share of the box's cells that are occupied."""
        return float(self.occupied.float().mean())


class SparseField:
    """`field` decoded only at points in `grid`'s occupied cells; elsewhere raw density EMPTY_SIGMA (no
    density after the marcher's softplus) and zero features. Any other attribute is the field's."""

    EMPTY_SIGMA = -60.0  # softplus(-61) ~ 3e-27

    def __init__(self, field, grid: OccupancyGrid):
        self.field = field
        self.grid = grid

    def __getattr__(self, name):
        return getattr(self.field, name)

    def __call__(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """points: (N, M, 3) -> raw density (N, M, 1), features (N, M, C), as the field's."""
        n, m, _ = points.shape
        keep = self.grid.lookup(points)
        counts = keep.sum(1)
        k = int(counts.max())
        sigma = points.new_full((n, m, 1), self.EMPTY_SIGMA)
        feats = points.new_zeros((n, m, self.field.feature_channels))
        if k == 0:
            return sigma, feats
        # each face's kept points first (a stable sort of the mask), padded to the most any face keeps
        order = torch.sort((~keep).to(torch.uint8), dim=1, stable=True).indices[:, :k]
        s, f = self.field(torch.gather(points, 1, order[..., None].expand(-1, -1, 3)))
        real = torch.arange(k, device=points.device)[None] < counts[:, None]  # (N, k): not padding
        rows = torch.arange(n, device=points.device)[:, None].expand(-1, k)
        sigma[rows[real], order[real]] = s[real].to(sigma.dtype)
        feats[rows[real], order[real]] = f[real].to(feats.dtype)
        return sigma, feats
