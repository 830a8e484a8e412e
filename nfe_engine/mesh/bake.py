"""Textures in UV space: every texel centre inside a UV triangle gets the surface point it maps to
(barycentric interpolation), where the field is queried (colour from the appearance decoder, labels
from the geometry decoder); empty texels near charts are filled by dilation so seams show no black."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
import trimesh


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


VISIBILITY_RASTER = 512  # the visibility test's raster is at most this size (1.2e-3 world units a pixel at the head)
POINT_CHUNK = 1 << 22  # points projected at a time: ~160 B each of working tensors, at most ~0.65 GB


@dataclass
class BakeView:
    """One bake view, rendered once: camera (4, 4) and intrinsics (3, 3), the image (3, S, S) projected onto
    the points, and the mesh's own nearest depth (R, R) that decides what the view sees."""

    cam2world: torch.Tensor
    intrinsics: torch.Tensor
    image: torch.Tensor
    zbuf: torch.Tensor


def render_size(engine, area: float, points: int) -> int:
    """The size of the bake's renders: that at which a pixel at the camera's distance is as wide as the
    spacing of the points to colour (texels and vertices spread over a surface of `area`), capped at the
    model's output (the super-resolved image, resized with antialiasing where less is needed). The neural
    image alone is not enough at any size: baked from it, the default model's texture is 31 dB from the one
    baked from the super-resolved image (docs/benchmarks.md)."""
    r = engine.cfg.rendering
    spacing = math.sqrt(max(area, 1e-12) / max(points, 1))
    needed = r.camera_radius / (r.focal * spacing)  # pixel side at distance d and size S: d / (focal * S)
    return int(min(engine.cfg.image_resolution, max(16, math.ceil(needed))))


def render_views(
    engine,
    face,
    size: int,
    superresolved: bool,
    mesh_vertices: np.ndarray,
    mesh_faces: np.ndarray,
    views=BAKE_VIEWS,
    raster_size: int | None = None,
) -> list[BakeView]:
    """Every bake view rendered once at `size` (the super-resolved output resized to it, or the neural image,
    which is at the neural rendering size) and the mesh rasterised at `raster_size` (default: 4x the render
    size, at most VISIBILITY_RASTER), its depth min-pooled over 3x3 pixels: the nearest surface around each."""
    from ..camera import Camera
    from ..rendering.raster import rasterize

    raster_size = raster_size or min(4 * size, VISIBILITY_RASTER)
    verts = torch.from_numpy(np.ascontiguousarray(mesh_vertices, np.float32))
    faces = torch.from_numpy(np.ascontiguousarray(mesh_faces, np.int64))
    out = []
    for yaw, pitch in views:
        cam = Camera.orbit(yaw, pitch)
        name = "rgb" if superresolved else "rgb_raw"
        image = engine.render(face, cam, size if superresolved else None, (name,), jitter=False)[name]
        c2w, K = torch.from_numpy(cam.cam2world).float(), torch.from_numpy(cam.intrinsics).float()
        frag = rasterize(verts, faces, c2w, K, raster_size)
        zbuf = torch.where(frag.triangle >= 0, frag.depth, torch.full_like(frag.depth, 1e9))
        del frag
        zbuf = -F.max_pool2d(-zbuf[None, None], 3, stride=1, padding=1)[0, 0]
        out.append(BakeView(c2w, K, torch.from_numpy(image).permute(2, 0, 1).float().contiguous(), zbuf))
    return out


def project_views(
    engine,
    face,
    points: np.ndarray,
    normals: np.ndarray,
    size: int | None,
    mesh_vertices: np.ndarray,
    mesh_faces: np.ndarray,
    views=BAKE_VIEWS,
    tolerance: float = 0.01,
    sharpness: float = 4.0,
    superresolved: bool = True,
    raster_size: int | None = None,
    chunk: int = POINT_CHUNK,
    rendered: list[BakeView] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Colour of surface points (K, 3) with normals (K, 3) from the renders of `views`: each view's pixel
    where the point projects, if the point is visible there (its distance to the camera within `tolerance`
    of the mesh's own depth in that view), weighted by cos(angle between normal and view ray)^sharpness.
    -> colours (K, 3), weight sums (K,).

    The views are rendered once (`render_views`; `size` None: `render_size`; `superresolved=False`: the
    neural image, at its own size) and the points
    projected `chunk` at a time, each view's lookups only for the points facing it inside its frame, so
    memory stays bounded whatever the texture size. Equal to `project_views_reference` at the same render
    and raster sizes (tests/mesh). `rendered`: views already rendered, whose images may have any number of
    channels C (e.g. one-hot labels, to vote): -> (K, C)."""
    from ..rendering.raster import project

    if rendered is None:
        if size is None:
            area = float(trimesh.Trimesh(mesh_vertices, mesh_faces, process=False).area)
            size = render_size(engine, area, len(points))
        rendered = render_views(engine, face, size, superresolved, mesh_vertices, mesh_faces, views, raster_size)
    channels = rendered[0].image.shape[0]
    colours = np.empty((len(points), channels), np.float32)
    weights = np.empty(len(points), np.float32)
    for start in range(0, len(points), chunk):
        p = torch.from_numpy(np.ascontiguousarray(points[start : start + chunk], np.float32))
        n = torch.from_numpy(np.ascontiguousarray(normals[start : start + chunk], np.float32))
        acc = torch.zeros(len(p), channels)
        wsum = torch.zeros(len(p))
        for view in rendered:
            s = view.image.shape[-1]
            xy, z = project(p, view.cam2world, view.intrinsics, s)
            to_cam = view.cam2world[:3, 3] - p
            dist = to_cam.norm(dim=-1)
            cos = (n * to_cam).sum(-1) / dist.clamp(min=1e-9)
            facing = torch.nonzero((cos > 0) & (xy >= 0).all(-1) & (xy < s).all(-1) & (z > 0)).squeeze(1)
            grid = (xy[facing] / s * 2 - 1)[None, None]  # pixel centres at +0.5: align_corners=False
            depth = F.grid_sample(view.zbuf[None, None], grid, mode="nearest", align_corners=False)[0, 0, 0]
            seen = (dist[facing] - depth).abs() < tolerance
            idx, grid = facing[seen], grid[:, :, seen]
            rgb = F.grid_sample(view.image[None], grid, align_corners=False)[0, :, 0].T
            w = cos[idx] ** sharpness
            acc[idx] += w[:, None] * rgb
            wsum[idx] += w
        colours[start : start + len(p)] = (acc / wsum.clamp(min=1e-9)[:, None]).numpy()
        weights[start : start + len(p)] = wsum.numpy()
    return colours, weights


def project_views_reference(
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
    raster_size: int | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The reference of `project_views`, as it was first written: all points at once, every view's
    super-resolved render at `size` and the mesh rasterised at `raster_size` (default 4x the render size).
    -> colours (K, 3), weight sums (K,)."""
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
            raster_size or 4 * size,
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
