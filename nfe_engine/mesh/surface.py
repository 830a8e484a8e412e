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


def clean(verts: np.ndarray, faces: np.ndarray, keep_fraction: float = 0.01) -> trimesh.Trimesh:
    """Merge duplicate vertices, drop degenerate faces and every component smaller (in area) than
    `keep_fraction` of the largest: the head stays with separate parts such as glasses; floaters go.
    keep_fraction=1 keeps the largest component only."""
    mesh = trimesh.Trimesh(verts, faces, process=True)
    mesh.update_faces(mesh.nondegenerate_faces())
    parts = mesh.split(only_watertight=False)
    if len(parts) > 1:
        areas = np.array([p.area for p in parts])
        parts = [p for p, a in zip(parts, areas) if a >= keep_fraction * areas.max()]
        mesh = trimesh.util.concatenate(parts)
    mesh.remove_unreferenced_vertices()
    _orient_outward(mesh)
    return mesh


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
    v, f = fast_simplification.simplify(np.asarray(mesh.vertices, np.float32), np.asarray(mesh.faces, np.int32), reduction)
    out = trimesh.Trimesh(v, f, process=True)
    out.update_faces(out.nondegenerate_faces())
    out.remove_unreferenced_vertices()
    return out
