"""Writing a TemplateMesh: GLB (every part a node under the head, the 52 expressions as named morph targets,
textures embedded), OBJ + MTL (quads kept, one object per part, no morph targets) or PLY (the parts in one
mesh, quads kept, vertex colours from the textures, no morph targets).

Beside every file: the textures as PNGs (`<name>_template.png`, and `<name>_sculpt.png` where the covering
parts are included) and `<name>_template.npz`, everything the mesh holds in plain arrays, the shape keys included
(the Blender add-on builds its objects from it: quads, per-corner UVs, shape keys and vertex groups as they are).
All files are written together or none (`formats.atomic`).
"""

from __future__ import annotations

import io
import os
import struct
from pathlib import Path

import numpy as np

from ..errors import NFEError, shortened
from ..formats.atomic import atomic_group, write_file
from ..formats.image_io import as_uint8, write_png
from .export import _companion_stem, check_mesh_output
from .gltf import GltfNode, write_glb
from .template import MeshPart, TemplateMesh, split_corners

BUNDLE_VERSION = 1


def template_companions(path: Path, mesh: TemplateMesh | None = None) -> dict[str, Path]:
    """The files written beside template mesh `path`: the bundle, each texture, and an OBJ's material file."""
    stem = _companion_stem(path.stem)
    files = {"bundle": path.with_name(stem + "_template.npz")}
    for name in mesh.textures if mesh is not None else ("template", "sculpt"):
        files[f"texture_{name}"] = path.with_name(f"{stem}_{name}.png")
    if path.suffix.lower() == ".obj":
        files["material"] = path.with_name(stem + ".mtl")
    return files


def check_template_output(path: str | os.PathLike) -> Path:
    """`path` once it and every companion it may have can be written (before the work)."""
    return check_mesh_output(path, template_companions)


def export_template(mesh: TemplateMesh, path: str | os.PathLike) -> dict[str, str]:
    """Write `path` (.glb, .obj or .ply) and its companions, all or none -> every path written."""
    path = check_template_output(path)
    for part in mesh.parts:
        arrays = [part.vertices, part.uvs, *part.shape_keys.values()]
        if not all(np.isfinite(a).all() for a in arrays):
            raise NFEError(f"{shortened(path)} was not written: part {part.name} holds NaN or infinite values")
    from PIL import Image

    files = template_companions(path, mesh)
    pngs = {}
    for name, texture in mesh.textures.items():
        buffer = io.BytesIO()
        Image.fromarray(as_uint8(texture)).save(buffer, format="PNG")
        pngs[name] = buffer.getvalue()
    suffix = path.suffix.lower()
    with atomic_group() as claim:
        written = {"mesh": path}
        if suffix == ".glb":
            write_file(claim(path), _glb(mesh, list(pngs.values())))
        elif suffix == ".obj":
            obj, mtl = _obj(mesh, files)
            write_file(claim(path), obj)
            write_file(claim(files["material"]), mtl)
            written["material"] = files["material"]
        else:
            write_file(claim(path), _ply(mesh))
        write_file(claim(files["bundle"]), _bundle(mesh, {n: files[f"texture_{n}"].name for n in mesh.textures}))
        written["bundle"] = files["bundle"]
        for name, texture in mesh.textures.items():
            write_png(claim(files[f"texture_{name}"]), texture)
            written[f"texture_{name}"] = files[f"texture_{name}"]
    return {k: str(v) for k, v in written.items()}


def _normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Smooth vertex normals (V, 3) of a quad or triangle mesh (area-weighted, through its triangles)."""
    import trimesh

    tris = faces if faces.shape[1] == 3 else np.concatenate([faces[:, [0, 1, 2]], faces[:, [2, 3, 0]]])
    return np.asarray(trimesh.Trimesh(vertices, tris, process=False).vertex_normals, np.float32)


def _glb(mesh: TemplateMesh, images: list[bytes]) -> bytes:
    order = list(mesh.textures)
    nodes = []
    for i, part in enumerate(mesh.parts):
        tris, tri_uvs = part.triangles()
        faces, uvs, origin = split_corners(tris, tri_uvs)
        normals = _normals(part.vertices, part.faces)[origin]
        targets = {name: (key - part.vertices)[origin] for name, key in part.shape_keys.items()}
        labels = part.vertex_labels[origin] if part.vertex_labels is not None else None
        nodes.append(
            GltfNode(
                part.name,
                part.vertices[origin],
                normals,
                uvs,
                faces,
                order.index(part.texture),
                None if i == 0 else 0,
                labels,
                targets,
            )
        )
    return write_glb(nodes, images)


def _obj(mesh: TemplateMesh, files: dict[str, Path]) -> tuple[str, str]:
    lines = [f"mtllib {files['material'].name}"]
    base_v = base_vt = 1
    for part in mesh.parts:
        lines.append(f"o {part.name}")
        lines += [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in part.vertices]
        corners = part.uvs.reshape(-1, 2)
        lines += [f"vt {u:.6f} {v:.6f}" for u, v in corners]
        lines.append(f"usemtl {part.texture}")
        k = part.faces.shape[1]
        vt = np.arange(len(corners)).reshape(-1, k) + base_vt
        for f, t in zip(part.faces + base_v, vt):
            lines.append("f " + " ".join(f"{a}/{b}" for a, b in zip(f, t)))
        base_v += len(part.vertices)
        base_vt += len(corners)
    mtl = []
    for name in mesh.textures:
        mtl += [f"newmtl {name}", "Kd 1 1 1", "Ka 0 0 0", "Ks 0 0 0", f"map_Kd {files[f'texture_{name}'].name}", ""]
    return "\n".join(lines) + "\n", "\n".join(mtl)


def _vertex_colours(part: MeshPart, texture: np.ndarray) -> np.ndarray:
    """Each vertex's colour (V, 3) uint8: the texture at the UV of a corner that uses it (nearest texel)."""
    size = texture.shape[0]
    uv = np.zeros((len(part.vertices), 2), np.float32)
    uv[part.faces.reshape(-1)] = part.uvs.reshape(-1, 2)
    cols = np.clip((uv[:, 0] * size).astype(int), 0, size - 1)
    rows = np.clip(((1 - uv[:, 1]) * size).astype(int), 0, size - 1)
    return as_uint8(texture[rows, cols])


def _ply(mesh: TemplateMesh) -> bytes:
    """Binary little-endian PLY: the parts merged, quads and triangles as they are, vertex colours."""
    verts, colours, faces = [], [], []
    base = 0
    for part in mesh.parts:
        verts.append(part.vertices.astype(np.float32))
        colours.append(_vertex_colours(part, mesh.textures[part.texture]))
        faces += (part.faces + base).tolist()
        base += len(part.vertices)
    v, c = np.concatenate(verts), np.concatenate(colours)
    header = (
        "ply\nformat binary_little_endian 1.0\ncomment nfe_engine template head\n"
        f"element vertex {len(v)}\nproperty float x\nproperty float y\nproperty float z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\n"
        f"element face {len(faces)}\nproperty list uchar int vertex_indices\nend_header\n"
    ).encode()
    record = np.zeros(len(v), dtype=[("p", "<f4", 3), ("c", "u1", 3)])
    record["p"], record["c"] = v, c
    body = b"".join(struct.pack(f"<B{len(f)}i", len(f), *f) for f in faces)
    return header + record.tobytes() + body


def _bundle(mesh: TemplateMesh, texture_files: dict[str, str]) -> bytes:
    """Every part in plain arrays (`part{i}_...`), for importers that keep quads and shape keys."""
    arrays: dict[str, np.ndarray] = {
        "version": np.int64(BUNDLE_VERSION),
        "part_names": np.array([p.name for p in mesh.parts]),
        "texture_names": np.array(list(texture_files)),
        "texture_files": np.array(list(texture_files.values())),
    }
    for i, part in enumerate(mesh.parts):
        arrays[f"part{i}_vertices"] = part.vertices.astype(np.float32)
        arrays[f"part{i}_faces"] = part.faces.astype(np.int32)
        arrays[f"part{i}_uvs"] = part.uvs.astype(np.float32)
        arrays[f"part{i}_texture"] = np.array(part.texture)
        if part.vertex_labels is not None:
            arrays[f"part{i}_labels"] = part.vertex_labels.astype(np.uint8)
        arrays[f"part{i}_shape_key_names"] = np.array(list(part.shape_keys), dtype=str)
        if part.shape_keys:
            arrays[f"part{i}_shape_keys"] = np.stack(list(part.shape_keys.values())).astype(np.float32)
    table = io.BytesIO()
    np.savez(table, **arrays)
    return table.getvalue()
