"""A batched triangle rasteriser in plain torch (no OpenGL, no GPU): the synthetic world and mesh previews.

Cameras are the engine's: OpenCV cam2world (4, 4) and intrinsics normalised by the image size.
Each pixel is supersampled on an s x s grid; per sub-sample the nearest triangle wins (z-buffer by
`scatter_reduce`), perspective-correct barycentrics interpolate vertex attributes, and sub-samples are
averaged into anti-aliased colour and coverage (opacity). Depth is the distance along the ray (EG3D's
depth), averaged over covered sub-samples; labels are the most frequent label among sub-samples.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass
class Fragments:
    """Per sub-sample results at (H*s, W*s): winning triangle (-1 = none), ray depth, barycentrics (3)."""

    triangle: torch.Tensor  # (Hs, Ws) long
    depth: torch.Tensor  # (Hs, Ws) float, 0 where no triangle
    bary: torch.Tensor  # (Hs, Ws, 3) perspective-correct barycentrics
    z_cam: torch.Tensor  # (Hs, Ws) camera-space z, 0 where no triangle


def project(
    vertices: torch.Tensor, cam2world: torch.Tensor, intrinsics: torch.Tensor, size: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """vertices (V, 3) world -> pixel coordinates (V, 2) at `size` (origin top-left, pixel centres at +0.5) and
    camera z (V,)."""
    rot, t = cam2world[:3, :3], cam2world[:3, 3]
    cam = (vertices - t) @ rot  # world -> camera: R^T (p - t), as row vectors
    z = cam[:, 2]
    zs = torch.where(z.abs() < 1e-9, torch.full_like(z, 1e-9), z)
    x = (intrinsics[0, 0] * cam[:, 0] / zs + intrinsics[0, 1] * cam[:, 1] / zs + intrinsics[0, 2]) * size
    y = (intrinsics[1, 1] * cam[:, 1] / zs + intrinsics[1, 2]) * size
    return torch.stack([x, y], dim=-1), z


def rasterize(
    vertices: torch.Tensor,
    faces: torch.Tensor,
    cam2world: torch.Tensor,
    intrinsics: torch.Tensor,
    size: int,
    near: float = 0.1,
) -> Fragments:
    """vertices (V, 3), faces (F, 3) long -> Fragments at size x size (one camera, one mesh)."""
    dev = vertices.device
    xy, z = project(vertices, cam2world, intrinsics, size)
    tri_xy = xy[faces]  # (F, 3, 2)
    tri_z = z[faces]  # (F, 3)
    lo = torch.ceil(tri_xy.min(dim=1).values - 0.5).clamp(min=0)
    hi = torch.floor(tri_xy.max(dim=1).values - 0.5).clamp(max=size - 1)
    ok = (tri_z > near).all(dim=1) & (hi >= lo).all(dim=1)
    x0, y0, x1, y1 = lo[:, 0], lo[:, 1], hi[:, 0], hi[:, 1]
    # 2-D affine map pixel -> barycentrics, per triangle
    a, b, c = tri_xy[:, 0], tri_xy[:, 1], tri_xy[:, 2]
    area = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    ok &= area.abs() > 1e-12
    idx = torch.nonzero(ok).squeeze(1)
    empty = Fragments(
        torch.full((size, size), -1, dtype=torch.long, device=dev),
        torch.zeros(size, size, device=dev),
        torch.zeros(size, size, 3, device=dev),
        torch.zeros(size, size, device=dev),
    )
    if idx.numel() == 0:
        return empty
    bw = (x1[idx] - x0[idx] + 1).long()
    bh = (y1[idx] - y0[idx] + 1).long()
    counts = bw * bh
    tri = torch.repeat_interleave(idx, counts)
    first = torch.cumsum(counts, 0) - counts
    local = torch.arange(int(counts.sum()), device=dev) - torch.repeat_interleave(first, counts)
    bw_r = torch.repeat_interleave(bw, counts)
    px = x0[tri].long() + local % bw_r
    py = y0[tri].long() + local // bw_r
    fx = px.to(vertices.dtype) + 0.5
    fy = py.to(vertices.dtype) + 0.5
    ta, tb, tc = a[tri], b[tri], c[tri]
    inv = 1.0 / area[tri]
    l1 = ((tc[:, 0] - tb[:, 0]) * (fy - tb[:, 1]) - (tc[:, 1] - tb[:, 1]) * (fx - tb[:, 0])) * inv
    l2 = ((ta[:, 0] - tc[:, 0]) * (fy - tc[:, 1]) - (ta[:, 1] - tc[:, 1]) * (fx - tc[:, 0])) * inv
    l3 = 1.0 - l1 - l2
    inside = (l1 >= -1e-6) & (l2 >= -1e-6) & (l3 >= -1e-6)
    tri, px, py, l1, l2, l3 = tri[inside], px[inside], py[inside], l1[inside], l2[inside], l3[inside]
    if tri.numel() == 0:
        return empty
    zt = tri_z[tri]
    w = torch.stack([l1 / zt[:, 0], l2 / zt[:, 1], l3 / zt[:, 2]], dim=-1)  # perspective-correct weights
    inv_z = w.sum(-1)
    zc = 1.0 / inv_z
    pix = py * size + px
    zbuf = torch.full((size * size,), float("inf"), device=dev, dtype=zc.dtype)
    zbuf.scatter_reduce_(0, pix, zc, reduce="amin")
    win = zc <= zbuf[pix]
    tri_buf = torch.full((size * size,), -1, dtype=torch.long, device=dev)
    tri_buf[pix[win]] = tri[win]
    bary = torch.zeros(size * size, 3, device=dev, dtype=zc.dtype)
    bary[pix[win]] = w[win] / inv_z[win, None]
    covered = tri_buf >= 0
    z_img = torch.where(covered, zbuf, torch.zeros_like(zbuf))
    # ray length = z * |(x', y', 1)| in normalised camera coordinates
    ys, xs = torch.meshgrid(torch.arange(size, device=dev), torch.arange(size, device=dev), indexing="ij")
    u = ((xs.reshape(-1) + 0.5) / size - intrinsics[0, 2]) / intrinsics[0, 0]
    v = ((ys.reshape(-1) + 0.5) / size - intrinsics[1, 2]) / intrinsics[1, 1]
    depth = z_img * torch.sqrt(1 + u * u + v * v)
    return Fragments(
        tri_buf.reshape(size, size), depth.reshape(size, size), bary.reshape(size, size, 3), z_img.reshape(size, size)
    )


def interpolate(fragments: Fragments, faces: torch.Tensor, attributes: torch.Tensor) -> torch.Tensor:
    """Vertex attributes (V, C) -> (Hs, Ws, C) at each sub-sample (0 where no triangle)."""
    tri = fragments.triangle.clamp(min=0)
    corner = attributes[faces[tri]]  # (Hs, Ws, 3, C)
    out = (corner * fragments.bary[..., None]).sum(dim=-2)
    return out * (fragments.triangle >= 0)[..., None]


def downsample_mean(x: torch.Tensor, s: int) -> torch.Tensor:
    """(H*s, W*s, C) -> (H, W, C): box filter over each pixel's s x s sub-samples."""
    hs, ws, c = x.shape
    return x.reshape(hs // s, s, ws // s, s, c).mean(dim=(1, 3))


def downsample_mode(labels: torch.Tensor, s: int, num_labels: int) -> torch.Tensor:
    """(H*s, W*s) integer labels -> (H, W): the most frequent label among each pixel's sub-samples
    (ties go to the lowest label)."""
    one_hot = torch.nn.functional.one_hot(labels.long(), num_labels).float()
    return downsample_mean(one_hot, s).argmax(dim=-1)
