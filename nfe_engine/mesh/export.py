"""Writing a HeadMesh: GLB with the texture embedded, OBJ + MTL + PNG, PLY with vertex colours.

Every file is written atomically, and a mesh's files together: all or none (`formats.atomic`); every name
is checked before the work (`check_mesh_output`). Texture files are PNGs written by OpenImageIO
(`image_io`); the GLB embeds the same pixels as a PNG. Per-vertex labels travel as a custom vertex
attribute `_LABEL` (GLB), a `label` property (PLY), a `<name>_labels.png` label texture and `<name>_vertex_labels.npz`
(vertex positions and labels, for importers that reorder vertices) beside OBJ/GLB files. A density-only
mesh (`vertex_labels` None: a model without a geometry decoder) is written without any of these.
"""

from __future__ import annotations

import hashlib
import io
import os
import re
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import trimesh

from ..errors import NFEError, shortened
from ..formats.atomic import atomic_group, check_output, write_file
from ..formats.image_io import as_uint8, colourise_labels, write_png

if TYPE_CHECKING:  # writing a mesh needs no torch
    from .extract import HeadMesh

FORMATS = (".glb", ".obj", ".ply")


def _textured(mesh: HeadMesh, name: str) -> trimesh.Trimesh:
    """The mesh with its texture as material `name` (an OBJ's texture file is named after it)."""
    tm = trimesh.Trimesh(mesh.vertices, mesh.faces, vertex_normals=mesh.normals, process=False)
    if mesh.uvs is not None and mesh.texture is not None:
        from PIL import Image

        image = Image.fromarray(as_uint8(mesh.texture))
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


def companions(path: Path) -> dict[str, Path]:
    """The files written beside mesh file `path` where its format and the mesh have them: {"vertex_labels"
    (positions + labels, .npz), "label_texture" (both for a labelled mesh only), "material" (.mtl), "texture"}."""
    if path.suffix.lower() == ".ply":
        return {}
    files = {
        "vertex_labels": path.with_name(path.stem + "_vertex_labels.npz"),  # importers may reorder vertices
        "label_texture": path.with_name(path.stem + "_labels.png"),
    }
    if path.suffix.lower() == ".obj":  # named after the mesh: meshes written side by side keep their own
        files |= {"material": path.with_name(_companion_stem(path.stem) + ".mtl")}
        files |= {"texture": path.with_name(_companion_stem(path.stem) + ".png")}
    return files


def check_mesh_output(path: str | os.PathLike, companions_of=companions) -> Path:
    """`path` once it and every companion it may have (`companions_of(path)`) can be written (before the work:
    `check_output`)."""
    path = check_output(path, FORMATS, "mesh")
    for companion in companions_of(path).values():
        check_output(companion, None, "mesh's companion file")
    return path


def export(mesh: HeadMesh, path: str | os.PathLike) -> dict[str, str]:
    """Write `path` (.glb, .obj or .ply) and its companions, all or none; returns every path written:
    {"mesh", and those of `companions` that the mesh has}."""
    path = check_mesh_output(path)
    for name in ("vertices", "normals", "uvs", "texture", "vertex_colours"):
        values = getattr(mesh, name, None)
        if values is not None and not np.isfinite(values).all():
            raise NFEError(f"{shortened(path)} was not written: the mesh's {name} hold NaN or infinite values")
    with atomic_group() as claim:
        return _export(mesh, path, path.suffix.lower(), claim)


def _export(mesh: HeadMesh, path: Path, suffix: str, claim) -> dict[str, str]:
    if suffix == ".ply":
        tm = trimesh.Trimesh(mesh.vertices, mesh.faces, vertex_normals=mesh.normals, process=False)
        tm.visual.vertex_colors = np.concatenate(
            [np.round(mesh.vertex_colours * 255), np.full((len(mesh.vertices), 1), 255)], 1
        ).astype(np.uint8)
        if mesh.vertex_labels is not None:
            tm.vertex_attributes["label"] = mesh.vertex_labels.astype(np.uint8)
        write_file(claim(path), tm.export(file_type="ply", include_attributes=True))
        return {"mesh": str(path)}
    written = {"mesh": path}
    files = companions(path)
    if mesh.vertex_labels is not None:
        table = io.BytesIO()  # made in memory, then written with its counts checked
        np.savez(table, vertices=mesh.vertices.astype(np.float32), labels=mesh.vertex_labels.astype(np.uint8))
        write_file(claim(files["vertex_labels"]), table.getvalue())
        written["vertex_labels"] = files["vertex_labels"]
    if mesh.label_texture is not None:
        write_png(claim(files["label_texture"]), colourise_labels(mesh.label_texture))
        written["label_texture"] = files["label_texture"]
    tm = _textured(mesh, _companion_stem(path.stem))
    if suffix == ".glb":
        if mesh.vertex_labels is not None:
            tm.vertex_attributes["_LABEL"] = mesh.vertex_labels.astype(np.float32)
        write_file(claim(path), tm.export(file_type="glb", include_normals=True))
        return {k: str(v) for k, v in written.items()}
    # OBJ + MTL + PNG: trimesh names the companions as `companions` does
    exported = trimesh.exchange.obj.export_obj(
        tm, include_normals=True, include_texture=True, return_texture=True, mtl_name=files["material"].name
    )
    text, extras = exported if isinstance(exported, tuple) else (exported, {})
    for name, data in extras.items():
        kind = "texture" if name.lower().endswith(".png") else "material"
        if kind == "texture" and mesh.texture is not None:
            write_png(claim(path.with_name(name)), mesh.texture)  # the texture as OpenImageIO writes it
        else:
            write_file(claim(path.with_name(name)), data)
        written[kind] = path.with_name(name)
    write_file(claim(path), text)
    return {k: str(v) for k, v in written.items()}
