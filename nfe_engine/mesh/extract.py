"""`Engine.mesh`: a face's head as a textured, labelled triangle mesh.

Steps: the raw density of the geometry decoder on a grid over the box (coarse to fine, `grid.py`),
EG3D's border trim, marching cubes at `level` (EG3D's 10), cleanup (small components dropped), a copy
decimated to `uv_faces` for xatlas (in a child process, `uv.py`), the texture baked at the surface
points the texels map to (colour from the appearance decoder with the face's F_app, seams dilated,
`bake.py`), per-vertex colours and labels from the same decoders. Vertices are in world units (y up,
the face toward +z, as glTF), `scale` multiplies them.

A model without a geometry decoder (EG3D weights) has no labels: its mesh is density only, as EG3D's
own shape extraction (its one decoder's density, marching cubes at level 10 unless `level` is given),
with colour but no label texture or vertex labels.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import torch
import trimesh

from ..errors import NFEError
from . import bake, grid, surface, uv

MIN_FACES = 500  # the smallest decimation budget accepted: fewer faces no longer make a head


SCALE_RANGE = (1e-6, 1e6)  # vertices in engine units (about 1) times this stay finite in float32


@dataclass
class MeshConfig:
    resolution: int = 256
    # raw density of the surface; None: calibrated per face (`calibrate_level`), or EG3D's 10 for a model without
    # a geometry decoder
    level: float | None = None
    coarse: int = 64
    trim: float = grid.EG3D_TRIM
    keep_fraction: float = 0.01  # components smaller than this fraction of the largest (by area) are dropped
    max_gap: float = 0.05  # ... and those farther than this from it (world units; glasses sit ~0.03 in front)
    max_faces: int | None = None  # decimate the final mesh to this budget (default: keep all)
    uv_faces: int = 20000  # the unwrapped (and textured) mesh is decimated to this
    texture_size: int = 2048
    bake: str = (
        "views"  # "views": project super-resolved renders (see bake.project_views); "decoder": the field's colour
    )
    bake_render_size: int | None = None  # size of the renders projected (default: bake.render_size)
    scale: float = 1.0
    chunk: int = 1 << 18


@dataclass
class HeadMesh:
    vertices: np.ndarray  # (V, 3) float32, world units * scale
    faces: np.ndarray  # (F, 3) int64
    normals: np.ndarray  # (V, 3) smooth vertex normals
    uvs: np.ndarray | None  # (V, 2) in [0, 1], v up
    texture: np.ndarray | None  # (T, T, 3) float in [0, 1], sRGB, row 0 = v 1
    label_texture: np.ndarray | None  # (T, T) uint8; None without labels (density only)
    vertex_colours: np.ndarray  # (V, 3) float in [0, 1]
    vertex_labels: np.ndarray | None  # (V,) uint8; None without labels (density only)
    stats: dict = field(default_factory=dict)


def _query(field_, points: np.ndarray, chunk: int) -> tuple[np.ndarray, np.ndarray | None]:
    """Colour (M, 3) in [0, 1] and label (M,) of the field at world points (M, 3); labels None for a field
    without a geometry decoder."""
    colours, labels = [], []
    with torch.no_grad():
        for i in range(0, len(points), chunk):
            p = torch.from_numpy(np.ascontiguousarray(points[i : i + chunk], np.float32))[None]
            _, feats = field_(p)
            colours.append(feats[0, :, :3].clamp(0, 1).numpy())
            if field_.disentangled:
                labels.append(feats[0, :, 32:].argmax(-1).to(torch.uint8).numpy())
    return np.concatenate(colours), np.concatenate(labels) if labels else None


LEVEL_HINT = "set the surface level yourself: `nfe mesh --level L`, or in Blender untick Auto Level under Mesh"


def density_range(field_, box: float, device, resolution: int = 32) -> tuple[float, float]:
    """The lowest and highest raw density on a `resolution`^3 lattice inside EG3D's trimmed box: any level
    between gives a surface (for the messages that ask the user for one)."""
    inner = box / 2 * (1 - 2 * grid.EG3D_TRIM)
    axis = torch.linspace(-inner, inner, resolution)
    pts = torch.stack(torch.meshgrid(axis, axis, axis, indexing="ij"), -1).reshape(1, -1, 3)
    with torch.no_grad():
        sigma = field_.density(pts.to(device))[0, :, 0].float()
    return float(sigma.min()), float(sigma.max())


SURFACE_OPACITY = 0.3  # the accumulated opacity along a ray at which the mesh's surface sits


def calibrate_level(engine, face, field_, resolution: int = 32, samples: int = 192) -> float:
    """The surface level: along rays well inside the rendered silhouette (opacity > 0.95, three views)
    the raw density where the accumulated opacity first reaches SURFACE_OPACITY; the median over those rays.

    EG3D's FFHQ model meshes well at level 10; a smaller model's density has another scale, so the
    level is read off the face's own rays (32^2 per view: the median is within 0.07 of 64^2's, 6x
    faster). A small model's density rises slowly (opacity 0.1 -> 0.9 over ~0.13 of the box), so
    where along that ramp the surface goes matters: measured against the
    oracle's surface on held-out heads (docs/mesh.md), this level puts the mesh 2.0-2.5 % of the head's
    height from the true surface; the silhouette-edge level used before (the densest sample on rays of
    opacity 0.35-0.65) inflated the mesh by ~0.03 units all round (2.4-4.5 %)."""
    from ..camera import Camera
    from ..rendering.ray_marcher import interval_weights
    from ..rendering.rays import pixel_rays

    rcfg = engine.cfg.rendering
    t = torch.linspace(rcfg.ray_start, rcfg.ray_end, samples)
    levels = []
    for yaw in (-30.0, 0.0, 30.0):
        cam = Camera.orbit(yaw, 0.0)
        out = engine.render(face, cam, resolution, ("opacity",), jitter=False, neural_resolution=resolution)
        inside = torch.from_numpy((out["opacity"] > 0.95).reshape(-1))
        if not inside.any():
            continue
        origins, dirs = pixel_rays(
            torch.from_numpy(cam.cam2world)[None], torch.from_numpy(cam.intrinsics)[None], resolution
        )
        o, d = origins[0][inside], dirs[0][inside]
        pts = (o[:, None] + d[:, None] * t[None, :, None]).reshape(-1, 3)
        with torch.no_grad():
            sigma = field_.density(pts[None].to(engine.device))[0, :, 0].float().cpu().reshape(-1, samples)
        weights, _ = interval_weights(sigma[None, :, :, None], t.expand_as(sigma)[None, :, :, None])
        reached = weights[0, :, :, 0].cumsum(1) >= SURFACE_OPACITY  # (R, S-1)
        first = reached.float().argmax(1)
        levels.append(sigma[torch.arange(len(first)), first][reached.any(1)].numpy())
    levels = np.concatenate(levels) if levels else np.zeros(0)
    if not levels.size:
        low, high = density_range(field_, rcfg.box_warp, engine.device)
        raise NFEError(
            "the face renders no opaque pixel from the front or the sides, so no surface level can be read off "
            f"its renders; {LEVEL_HINT} (this face's raw density runs from {low:.3g} to {high:.3g} inside the "
            "box: a level between gives a surface)"
        )
    return float(np.median(levels))


def _colours(
    engine, face, field_, points: np.ndarray, normals: np.ndarray, cfg: MeshConfig, mesh
) -> tuple[np.ndarray, np.ndarray]:
    """Colour (K, 3) and label (K,) at surface points: the decoders', with colour from the renders
    where views see the point (blended by the view weight), when cfg.bake == "views"."""
    colours, labels = _query(field_, points, cfg.chunk)
    if cfg.bake == "views":
        viewed, weight = bake.project_views(
            engine,
            face,
            points,
            normals,
            cfg.bake_render_size,
            np.asarray(mesh.vertices, np.float32),
            np.asarray(mesh.faces, np.int64),
        )
        t = np.clip(weight / 0.25, 0, 1)[:, None]
        colours = t * viewed + (1 - t) * colours
    return colours.astype(np.float32), labels


def _closest_on(mesh: trimesh.Trimesh, points: np.ndarray, normals: np.ndarray, moves: np.ndarray, max_distance):
    """points (K, 3) with normals (K, 3): those `moves` (K,) within max_distance of `mesh` replaced by their
    closest point on it, with its face's normal (libigl's AABB tree)."""
    import igl

    faces = np.asarray(mesh.faces, np.int64)
    squared, tri, closest = igl.point_mesh_squared_distance(
        np.ascontiguousarray(points[moves], np.float64), np.asarray(mesh.vertices, np.float64), faces
    )
    near = squared <= max_distance**2
    idx = np.flatnonzero(moves)[near]
    points, normals = points.copy(), normals.copy()
    points[idx] = closest[near]
    normals[idx] = np.asarray(mesh.face_normals)[tri[near]]
    return points, normals


def face_field(engine, face):
    """The face's radiance field (its planes, de-normalised with its own appearance) for point queries."""
    g = engine.generator_for(face)
    normalised, _ = engine._synthesise(face.ws, g)
    return g.field(normalised, face.appearance.to(engine.device))


def bake_surface(engine, face, field_, v, f, uvs, normals, cfg: MeshConfig, occluder: trimesh.Trimesh, onto=None):
    """The texture of a mesh with UVs: vertices v (V, 3), triangles f (F, 3), uvs (V, 2), normals (V, 3), baked at
    cfg.texture_size from the field (and the renders that see each point past `occluder`, cfg.bake == "views");
    seams dilated. `onto` = (max_distance, moves (F,) bool): the texels of the faces `moves` take the colour of
    the closest point of `occluder` within max_distance (a low-poly bake from the high-poly surface: a mesh that
    lies under the field's surface would see the field's inside). -> texture (T, T, 3), label texture (T, T) or
    None, vertex colours (V, 3), vertex labels (V,) or None (a field without labels), the share of texels covered."""
    rows, cols, fids, bary = bake.rasterize_uv(uvs, f, cfg.texture_size)
    points = np.einsum("kj,kjd->kd", bary, v[f[fids]])
    texel_normals = np.einsum("kj,kjd->kd", bary, normals[f[fids]])
    texel_normals /= np.linalg.norm(texel_normals, axis=1, keepdims=True).clip(1e-9)
    if onto is not None:
        max_distance, moves = onto
        vertex_moves = np.zeros(len(v), bool)
        vertex_moves[f[moves]] = True
        points, texel_normals = _closest_on(occluder, points, texel_normals, moves[fids], max_distance)
        v, normals = _closest_on(occluder, v, normals, vertex_moves, max_distance)
    # texels and vertices in one pass: the bake views are rendered and rasterised once
    colours, labels = _colours(
        engine, face, field_, np.concatenate([points, v]), np.concatenate([texel_normals, normals]), cfg, occluder
    )
    vertex_colours, colours = colours[len(points) :], colours[: len(points)]
    size = cfg.texture_size
    texture = np.zeros((size, size, 3), np.float32)
    covered = np.zeros((size, size), bool)
    texture[rows, cols] = colours
    covered[rows, cols] = True
    label_texture = vertex_labels = None
    if labels is None:  # density only
        (texture,) = bake.dilate(covered, max(4, size // 128), texture)
    else:
        vertex_labels, labels = labels[len(points) :], labels[: len(points)]
        label_texture = np.zeros((size, size), np.uint8)
        label_texture[rows, cols] = labels
        texture, label_texture = bake.dilate(covered, max(4, size // 128), texture, label_texture)
    return texture, label_texture, vertex_colours, vertex_labels, float(covered.mean())


def build_mesh(engine, face, cfg: MeshConfig | None = None, progress=None) -> HeadMesh:
    cfg = cfg or MeshConfig()
    g = engine.generator_for(face)
    if cfg.bake not in ("views", "decoder"):
        raise NFEError(
            f"bake must be 'views' (project the renders) or 'decoder' (the field's colour), got {cfg.bake!r}"
        )
    if not 32 <= cfg.resolution <= 1024:
        raise NFEError(f"mesh resolution must be between 32 and 1024, got {cfg.resolution}")
    if cfg.texture_size and not 64 <= cfg.texture_size <= 8192:
        raise NFEError(f"texture size must be between 64 and 8192, got {cfg.texture_size}")
    for name, budget in (("max_faces", cfg.max_faces), ("uv_faces", cfg.uv_faces)):
        if budget is not None and budget < MIN_FACES:
            raise NFEError(f"{name} must be at least {MIN_FACES} (a head needs that many faces), got {budget}")
    if not (isinstance(cfg.scale, (int, float)) and SCALE_RANGE[0] <= cfg.scale <= SCALE_RANGE[1]):
        raise NFEError(
            f"scale must be a number from {SCALE_RANGE[0]:g} to {SCALE_RANGE[1]:g}, got {cfg.scale}; "
            "beyond, vertices overflow 32-bit floats"
        )
    report = progress or (lambda stage: None)
    t0 = time.perf_counter()
    field_ = face_field(engine, face)
    box = g.cfg.rendering.box_warp

    def density(points: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            return field_.density(points[None].to(engine.device))[0, :, 0].float().cpu()

    if cfg.level is not None:
        level = float(cfg.level)
    else:  # EG3D's weights mesh at its shape extraction's level; NeRFFaceEditing's get theirs read off the renders
        level = calibrate_level(engine, face, field_) if g.disentangled else grid.EG3D_LEVEL
    report("density grid")
    values, counts = grid.coarse_to_fine_grid(density, cfg.resolution, box, level, cfg.coarse, chunk=cfg.chunk)
    grid.trim_box(values, cfg.trim)
    if not values.max() > level:
        low, high = density_range(field_, box, engine.device)
        raise NFEError(
            f"the face's raw density never reaches the surface level {level:g} inside the box, so there is no "
            f"surface to mesh; {LEVEL_HINT} (here it runs from {low:.3g} to {high:.3g}: a level between gives one)"
        )
    t_grid = time.perf_counter()
    report("surface")
    verts, faces = surface.marching_cubes(values, level, box)
    voxel = box / (cfg.resolution - 1)
    border = (box / 2 - round(cfg.trim * cfg.resolution) * voxel, 1.5 * voxel)  # where the trim cuts
    mesh = surface.clean(verts, faces, cfg.keep_fraction, cfg.max_gap, border if cfg.trim else None)
    if cfg.max_faces:
        mesh = surface.decimate(mesh, cfg.max_faces)
    t_surface = time.perf_counter()
    watertight = bool(mesh.is_watertight)
    normals = np.asarray(mesh.vertex_normals, np.float32)
    uvs = texture = label_texture = None
    if cfg.texture_size:
        report("uv unwrap")
        low = surface.decimate(mesh, cfg.uv_faces)
        v, f, uvs, vmapping = uv.unwrap(low, cfg.texture_size)
        normals = np.asarray(low.vertex_normals, np.float32)[vmapping]  # smooth across UV seams
        mesh = trimesh.Trimesh(v, f, process=False)
        t_uv = time.perf_counter()
        report("bake")
        texture, label_texture, vertex_colours, vertex_labels, coverage = bake_surface(
            engine, face, field_, v, f, uvs, normals, cfg, mesh
        )
    else:
        t_uv = t_surface
        coverage = 0.0
        vertex_colours, vertex_labels = _colours(engine, face, field_, np.asarray(mesh.vertices), normals, cfg, mesh)
    t_end = time.perf_counter()
    stats = {
        **counts,
        "level": level,
        "labels": vertex_labels is not None,  # False: density only (a model without a geometry decoder)
        "faces": int(len(mesh.faces)),
        "vertices": int(len(mesh.vertices)),
        "watertight": watertight,
        "uv_coverage": coverage,
        "seconds": {
            "grid": round(t_grid - t0, 2),
            "surface": round(t_surface - t_grid, 2),
            "uv": round(t_uv - t_surface, 2),
            "bake": round(t_end - t_uv, 2),
        },
    }
    return HeadMesh(
        np.asarray(mesh.vertices, np.float32) * cfg.scale,
        np.asarray(mesh.faces, np.int64),
        normals,
        uvs,
        texture,
        label_texture,
        vertex_colours,
        vertex_labels,
        stats,
    )
