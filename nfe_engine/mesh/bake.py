"""Textures in UV space: every texel centre inside a UV triangle gets the surface point it maps to
(barycentric interpolation), where the field is queried (colour from the appearance decoder, labels
from the geometry decoder); empty texels near charts are filled by dilation so seams show no black."""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F


def rasterize_uv(
    uvs: np.ndarray, faces: np.ndarray, size: int, budget: int = 1 << 22
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """-> texel rows, cols (K,) of covered texels, their face index (K,) and barycentrics (K, 3).
    Texture row 0 is the top (v = 1); a texel on an edge two faces share goes to the lower face index.

    Each face tests the texels of its bounding box. Barycentrics are affine in the texel position, so
    their coefficients are set up once per face (float64) and evaluated in float32 relative to the
    box's corner; faces are taken in order of box size, so a chunk (at most `budget` box texels)
    pads little (a 2,048^2 texture of a 20k-face head: 1.5 s on one core beside training, 9.4 s in
    face order and float64 throughout). Edge texels within 1e-6 may take either face: same point."""
    n = len(faces)
    tri = torch.from_numpy(uvs).double()[torch.from_numpy(faces)] * size - 0.5  # (F, 3, 2) texel-centre coordinates
    lo = tri.amin(1).floor().clamp(0, size - 1).long()
    extent = tri.amax(1).ceil().clamp(0, size - 1).long() - lo + 1
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    det = (b[:, 1] - c[:, 1]) * (a[:, 0] - c[:, 0]) + (c[:, 0] - b[:, 0]) * (a[:, 1] - c[:, 1])
    det = torch.where(det.abs() < 1e-12, torch.full_like(det, 1e-12), det)
    ax, ay = (b[:, 1] - c[:, 1]) / det, (c[:, 0] - b[:, 0]) / det  # l0 = ax * x + ay * y + a0
    bx, by = (c[:, 1] - a[:, 1]) / det, (a[:, 0] - c[:, 0]) / det  # l1 likewise
    ox, oy = lo[:, 0].double() - c[:, 0], lo[:, 1].double() - c[:, 1]
    coef = torch.stack([ax, ay, ax * ox + ay * oy, bx, by, bx * ox + by * oy], 1).float()
    order = torch.argsort(extent[:, 0] * (size + 1) + extent[:, 1])
    rows, cols, fids, bary = [], [], [], []
    start = 0
    while start < n:
        ex = extent[order[start:]]
        padded = (ex[:, 0] * ex[:, 1]).cummax(0).values * torch.arange(
            1, len(ex) + 1
        )  # box texels of a chunk ending there
        stop = start + max(1, int((padded <= budget).sum()))
        sel = order[start:stop]
        k = coef[sel]
        x = torch.arange(int(extent[sel, 0].max()), dtype=torch.float32)[None, None, :]
        y = torch.arange(int(extent[sel, 1].max()), dtype=torch.float32)[None, :, None]
        l0 = k[:, 0, None, None] * x + k[:, 1, None, None] * y + k[:, 2, None, None]
        l1 = k[:, 3, None, None] * x + k[:, 4, None, None] * y + k[:, 5, None, None]
        l2 = 1 - l0 - l1
        inside = (l0 >= -1e-6) & (l1 >= -1e-6) & (l2 >= -1e-6)
        inside &= (x < extent[sel, 0, None, None]) & (y < extent[sel, 1, None, None])
        f, yy, xx = torch.nonzero(inside, as_tuple=True)
        fid = sel[f]
        rows.append(size - 1 - (lo[fid, 1] + yy))
        cols.append(lo[fid, 0] + xx)
        fids.append(fid)
        bary.append(torch.stack([l0[f, yy, xx], l1[f, yy, xx], l2[f, yy, xx]], -1))
        start = stop
    rows, cols, fids, bary = (torch.cat(t) for t in (rows, cols, fids, bary))
    # a texel on a shared edge belongs to one face only: the lowest index
    key = (rows * size + cols) * n + fids
    order = torch.argsort(key)
    texel = key[order] // n
    keep = torch.ones_like(texel, dtype=torch.bool)
    keep[1:] = texel[1:] != texel[:-1]
    sel = order[keep]
    return rows[sel].numpy(), cols[sel].numpy(), fids[sel].numpy(), bary[sel].numpy()


def dilate(covered: np.ndarray, pixels: int, *textures: np.ndarray) -> list[np.ndarray]:
    """Grow each chart `pixels` texels into the empty texels around it, so bilinear lookups at seams never
    reach black: every empty texel within that chessboard distance of a covered one takes its nearest
    covered texel's value (colours are not blended, so labels grow the same way). covered (H, W) bool;
    textures (H, W[, C]) of any dtype, all grown from one distance transform (0.2 s at 2048^2)."""
    from scipy import ndimage

    distance, (rows, cols) = ndimage.distance_transform_cdt(~covered, metric="chessboard", return_indices=True)
    fill = (~covered) & (distance <= pixels)
    rows, cols = rows[fill], cols[fill]
    grown = []
    for texture in textures:
        out = texture.copy()
        out[fill] = texture[rows, cols]
        grown.append(out)
    return grown


# views of the multi-view bake: a ring at eye level, rings above and below, one from the top
BAKE_VIEWS = (
    tuple((float(y), 0.0) for y in range(-90, 91, 30))
    + tuple((float(y), p) for p in (-30.0, 30.0) for y in (-60, 0, 60))
    + ((0.0, 60.0),)
)


def project_views(
    engine,
    face,
    points: np.ndarray,
    normals: np.ndarray,
    size: int,
    mesh_vertices: np.ndarray,
    mesh_faces: np.ndarray,
    views=BAKE_VIEWS,
    tolerance: float = 0.01,
    sharpness: float = 4.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Colour of surface points from super-resolved renders: each view's pixel where the point projects,
    if the point is visible there (its distance to the camera within `tolerance` of the mesh's own depth
    in that view, rasterised at 4x the render size), weighted by cos(angle between normal and view
    ray)^sharpness. -> colours (K, 3), weight sums (K,)."""
    from ..camera import Camera
    from ..rendering.raster import project, rasterize

    p = torch.from_numpy(np.ascontiguousarray(points, np.float32))
    n = torch.from_numpy(np.ascontiguousarray(normals, np.float32))
    acc = torch.zeros(len(p), 3)
    wsum = torch.zeros(len(p))
    for yaw, pitch in views:
        cam = Camera.orbit(yaw, pitch)
        out = engine.render(face, cam, size, ("rgb",), jitter=False)
        c2w = torch.from_numpy(cam.cam2world).float()
        xy, z = project(p, c2w, torch.from_numpy(cam.intrinsics).float(), size)
        grid = (xy / size * 2 - 1)[None, None]  # pixel centres at +0.5: align_corners=False
        rgb = F.grid_sample(torch.from_numpy(out["rgb"]).permute(2, 0, 1)[None].float(), grid, align_corners=False)[
            0, :, 0
        ].T
        frag = rasterize(
            torch.from_numpy(mesh_vertices).float(),
            torch.from_numpy(mesh_faces).long(),
            c2w,
            torch.from_numpy(cam.intrinsics).float(),
            4 * size,
        )
        zbuf = torch.where(frag.triangle >= 0, frag.depth, torch.full_like(frag.depth, 1e9))
        zbuf = -F.max_pool2d(-zbuf[None, None], 3, stride=1, padding=1)[0, 0]  # nearest surface around the pixel
        depth = F.grid_sample(zbuf[None, None], grid, mode="nearest", align_corners=False)[0, 0, 0]
        to_cam = c2w[:3, 3] - p
        dist = to_cam.norm(dim=-1)
        inside = (xy >= 0).all(-1) & (xy < size).all(-1) & (z > 0)
        visible = inside & ((dist - depth).abs() < tolerance)
        cos = ((n * to_cam).sum(-1) / dist.clamp(min=1e-9)).clamp(min=0)
        w = visible.float() * cos**sharpness
        acc += w[:, None] * rgb
        wsum += w
    return (acc / wsum.clamp(min=1e-9)[:, None]).numpy(), wsum.numpy()
