"""From a density grid to a clean triangle mesh: marching cubes, components, decimation, normals."""

from __future__ import annotations

import numpy as np
import trimesh

from ..errors import NFEError


def marching_cubes(grid: np.ndarray, level: float, box: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """grid (R, R, R) indexed [x, y, z] -> vertices (V, 3) in world units, faces (F, 3), outward winding."""
    import mcubes

    verts, faces = mcubes.marching_cubes(grid, level)
    if len(faces) == 0:
        raise NFEError(f"the density never reaches the level {level:g} inside the box: there is no surface to mesh")
    verts = verts * (box / (grid.shape[0] - 1)) - box / 2
    return verts.astype(np.float32), faces.astype(np.int64)


def clean(
    verts: np.ndarray,
    faces: np.ndarray,
    keep_fraction: float = 0.01,
    max_gap: float = 0.05,
    border: tuple[float, float] | None = None,
) -> trimesh.Trimesh:
    """Merge duplicate vertices, drop degenerate faces and the floaters: the largest component stays,
    and beside it the separate parts near it (glasses, earrings), which are components of at least
    `keep_fraction` of its area, within `max_gap` (world units) of it, and not mostly the trim's cut:
    with `border` = (half extent b of the trimmed box, tolerance), a piece with more than a fifth of
    its area on the planes |x|, |y| or |z| = b is density the trim cut through (fog over the head),
    not a part. keep_fraction=1 keeps the largest component only."""
    mesh = trimesh.Trimesh(verts, faces, process=True)
    mesh.update_faces(mesh.nondegenerate_faces())
    parts = sorted(mesh.split(only_watertight=False), key=lambda p: -p.area)
    if len(parts) > 1:
        main = parts[0]
        mesh = trimesh.util.concatenate(
            [main]
            + [
                p
                for p in parts[1:]
                if p.area >= keep_fraction * main.area and not _mostly_cut(p, border) and _gap(p, main) <= max_gap
            ]
        )
    mesh.remove_unreferenced_vertices()
    _orient_outward(mesh)
    return mesh


def _mostly_cut(part: trimesh.Trimesh, border: tuple[float, float] | None) -> bool:
    if border is None:
        return False
    half, tol = border
    tri = np.abs(part.triangles)  # (F, 3 corners, 3 axes)
    on_plane = (tri >= half - tol).all(axis=1).any(axis=1)
    return float(part.area_faces[on_plane].sum()) > 0.2 * part.area


def _gap(part: trimesh.Trimesh, main: trimesh.Trimesh) -> float:
    """Smallest vertex-to-vertex distance between two meshes (world units)."""
    from scipy.spatial import cKDTree  # scipy comes with PyMCubes

    return float(cKDTree(np.asarray(main.vertices)).query(np.asarray(part.vertices))[0].min())


def _orient_outward(mesh: trimesh.Trimesh) -> None:
    """Marching cubes' winding depends on the sign convention; make normals point out of the volume."""
    if mesh.is_volume and mesh.volume < 0:
        mesh.invert()
    elif not mesh.is_volume:
        centre = mesh.vertices.mean(axis=0)
        outward = np.einsum("ij,ij->i", mesh.face_normals, mesh.triangles_center - centre)
        if np.sum(outward * mesh.area_faces) < 0:
            mesh.invert()


def decimate(mesh: trimesh.Trimesh, max_faces: int) -> trimesh.Trimesh:
    """Quadric decimation (fast-simplification) down to at most `max_faces` faces."""
    if len(mesh.faces) <= max_faces:
        return mesh
    import fast_simplification

    reduction = 1.0 - max_faces / len(mesh.faces)
    v, f = fast_simplification.simplify(
        np.asarray(mesh.vertices, np.float32), np.asarray(mesh.faces, np.int32), reduction
    )
    out = trimesh.Trimesh(v, f, process=True)
    out.update_faces(out.nondegenerate_faces())
    out.remove_unreferenced_vertices()
    return out
