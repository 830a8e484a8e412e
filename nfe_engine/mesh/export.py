"""Writing a HeadMesh: GLB with the texture embedded, OBJ + MTL + PNG, PLY with vertex colours.

Every file is written atomically, and a mesh's files together: all or none. Textures are PNGs written by
OpenImageIO (`image_io`); the GLB embeds the same PNG bytes. Per-vertex labels travel as a custom vertex
attribute `_LABEL` (GLB), a `label` property (PLY), a `<name>_labels.png` label texture and `<name>_vertex_labels.npz`
(vertex positions and labels, for importers that reorder vertices) beside OBJ/GLB files.
"""

from __future__ import annotations

import hashlib
import os
import re
import tempfile
from pathlib import Path

import numpy as np
import trimesh

from ..formats.image_io import atomic_group, check_output, colourise_labels, write_png
from .extract import HeadMesh

FORMATS = (".glb", ".obj", ".ply")


def _png_bytes(image: np.ndarray) -> bytes:
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "t.png"
        write_png(path, image)
        return path.read_bytes()


def _textured(mesh: HeadMesh, image_bytes: bytes | None, name: str) -> trimesh.Trimesh:
    """The mesh with its texture as material `name` (an OBJ's texture file is named after it)."""
    tm = trimesh.Trimesh(mesh.vertices, mesh.faces, vertex_normals=mesh.normals, process=False)
    if mesh.uvs is not None and image_bytes is not None:
        import io

        from PIL import Image

        image = Image.open(io.BytesIO(image_bytes))
        material = trimesh.visual.material.PBRMaterial(
            name=name, baseColorTexture=image, metallicFactor=0.0, roughnessFactor=0.6
        )
        tm.visual = trimesh.visual.TextureVisuals(uv=mesh.uvs, material=material)
    else:
        tm.visual.vertex_colors = np.concatenate(
            [np.round(mesh.vertex_colours * 255), np.full((len(mesh.vertices), 1), 255)], 1
        ).astype(np.uint8)
    return tm


def _companion_stem(stem: str) -> str:
    """The name of the files an OBJ names inside itself (`mtllib`, `map_Kd`): readers split those lines at
    spaces, so a name with other characters than [A-Za-z0-9_.-] is spelled with '_' and a digest of the
    real name ("my head" -> "my_head_1b9d3c"), so it is not the companion of a mesh really named my_head."""
    safe = re.sub(r"[^A-Za-z0-9_.-]", "_", stem)
    return stem if safe == stem else f"{safe}_{hashlib.sha1(stem.encode()).hexdigest()[:6]}"


def export(mesh: HeadMesh, path: str | os.PathLike) -> dict[str, str]:
    """Write `path` (.glb, .obj or .ply) and its companions, all or none; returns every path written:
    {"mesh", "vertex_labels" (positions + labels, .npz), "label_texture", "material" (.mtl), "texture"}
    where the format has them."""
    path = check_output(path, FORMATS, "mesh")
    with atomic_group() as claim:
        return _export(mesh, path, path.suffix.lower(), claim)


def _export(mesh: HeadMesh, path: Path, suffix: str, claim) -> dict[str, str]:
    if suffix == ".ply":
        tm = trimesh.Trimesh(mesh.vertices, mesh.faces, vertex_normals=mesh.normals, process=False)
        tm.visual.vertex_colors = np.concatenate(
            [np.round(mesh.vertex_colours * 255), np.full((len(mesh.vertices), 1), 255)], 1
        ).astype(np.uint8)
        tm.vertex_attributes["label"] = mesh.vertex_labels.astype(np.uint8)
        claim(path).write_bytes(tm.export(file_type="ply", include_attributes=True))
        return {"mesh": str(path)}
    written = {"mesh": str(path)}
    texture_bytes = _png_bytes(mesh.texture) if mesh.texture is not None else None
    sidecar = path.with_name(path.stem + "_vertex_labels.npz")  # positions + labels: importers may reorder vertices
    with open(claim(sidecar), "wb") as f:
        np.savez(f, vertices=mesh.vertices.astype(np.float32), labels=mesh.vertex_labels.astype(np.uint8))
    written["vertex_labels"] = str(sidecar)
    if mesh.label_texture is not None:
        label_path = path.with_name(path.stem + "_labels.png")
        write_png(claim(label_path), colourise_labels(mesh.label_texture))
        written["label_texture"] = str(label_path)
    # the texture (and an OBJ's material file) is named after the mesh: meshes written side by side keep their own
    companion = _companion_stem(path.stem)
    tm = _textured(mesh, texture_bytes, companion)
    if suffix == ".glb":
        tm.vertex_attributes["_LABEL"] = mesh.vertex_labels.astype(np.float32)
        claim(path).write_bytes(tm.export(file_type="glb", include_normals=True))
        return written
    # OBJ + MTL + PNG: trimesh names the companions
    files = trimesh.exchange.obj.export_obj(
        tm, include_normals=True, include_texture=True, return_texture=True, mtl_name=companion + ".mtl"
    )
    text, extras = files if isinstance(files, tuple) else (files, {})
    for name, data in extras.items():
        target = path.with_name(name)
        if target.suffix.lower() == ".png" and texture_bytes is not None:
            data = texture_bytes  # the texture as OpenImageIO wrote it
        claim(target).write_bytes(data)
        written["texture" if target.suffix.lower() == ".png" else "material"] = str(target)
    claim(path).write_text(text)
    return written
