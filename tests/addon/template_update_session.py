"""Run inside Blender's Python (the bpy module): the add-on's template import and its in-place update on small
bundles written here (no engine): parts gained and lost, a covering part's new topology, the user's shape key,
key values, children and transforms, and a head that replaces another object. Prints one JSON line with what it
saw. argv: ZIP MODEL WORKDIR"""

import json
import os
import sys
from importlib import import_module

import bpy
import numpy as np
from session_common import install

zip_path, model, work = sys.argv[1:4]
report = {}
pkg = install(zip_path, model)
sb = import_module(pkg + ".scene_build")
scene = bpy.context.scene


def png(path, rgb):
    image = bpy.data.images.new("tmp", 8, 8)
    image.pixels.foreach_set([*rgb, 1.0] * 64)
    image.filepath_raw, image.file_format = path, "PNG"
    image.save()
    bpy.data.images.remove(image)


def grid(n, offset=(0.0, 0.0, 0.0)):
    """An n x n quad grid in the engine's xy plane (facing +z): vertices, quads, corner UVs."""
    ij = np.stack(np.meshgrid(np.arange(n + 1), np.arange(n + 1), indexing="ij"), -1).reshape(-1, 2)
    verts = np.concatenate([ij * 0.1, np.zeros((len(ij), 1))], 1) + offset
    quads = [
        [i * (n + 1) + j, (i + 1) * (n + 1) + j, (i + 1) * (n + 1) + j + 1, i * (n + 1) + j + 1]
        for i in range(n)
        for j in range(n)
    ]
    quads = np.array(quads)
    return verts.astype(np.float32), quads.astype(np.int32), (verts[quads][..., :2] / (n * 0.1)).astype(np.float32)


def bundle(path, scale=1.0, covering=("hair", "hat"), hair_faces=4):
    stem = os.path.splitext(os.path.basename(path))[0]
    png(os.path.join(work, stem + "_t.png"), (scale / 2, 0.2, 0.2))
    png(os.path.join(work, stem + "_s.png"), (0.2, scale / 2, 0.2))
    parts = []
    v, f, uv = grid(3)
    jaw = v.copy()
    jaw[:4, 1] -= 0.05  # the bottom row down
    parts.append(("head", v * scale, f, uv, "template", np.array([9] * 4 + [1] * 12), {"jawOpen": jaw * scale}))
    v, f, uv = grid(1, (0.1, 0.2, 0.05))
    look = v + [0.01, 0, 0]
    parts.append(("eye.L", v * scale, f, uv, "template", np.full(len(v), 3), {"eyeLookInLeft": look * scale}))
    for name in covering:
        n = hair_faces if name == "hair" else 2
        v = np.array([[0, 0.4, 0], [0.1, 0.4, 0], [0.1, 0.5, 0]] + [[0.1 * i, 0.5, 0] for i in range(n)], np.float32)
        f = np.array([[0, 1, 2]] + [[0, 2, 3 + i] for i in range(n - 1)], np.int32)
        parts.append((name, v * scale, f, np.full((len(f), 3, 2), 0.5, np.float32), "sculpt", None, {}))
    arrays = {
        "version": np.int64(1),
        "part_names": np.array([p[0] for p in parts]),
        "texture_names": np.array(["template", "sculpt"]),
        "texture_files": np.array([stem + "_t.png", stem + "_s.png"]),
    }
    for i, (_name, v, f, uv, tex, labels, keys) in enumerate(parts):
        arrays.update(
            {f"part{i}_vertices": v, f"part{i}_faces": f, f"part{i}_uvs": uv, f"part{i}_texture": np.array(tex)}
        )
        arrays[f"part{i}_labels"] = np.asarray(labels if labels is not None else [13] * len(v), np.uint8)
        arrays[f"part{i}_shape_key_names"] = np.array(list(keys), dtype=str)
        if keys:
            arrays[f"part{i}_shape_keys"] = np.stack(list(keys.values())).astype(np.float32)
    np.savez(path, **arrays)
    return path


def coords(block_or_mesh):
    data = block_or_mesh.data if isinstance(block_or_mesh, bpy.types.ShapeKey) else block_or_mesh.vertices
    out = np.empty(len(data) * 3, np.float32)
    data.foreach_get("co", out)
    return out.reshape(-1, 3)


def parts_of(head):
    return {o.get("nfe_part"): o for o in [head, *head.children] if o.get("nfe_part")}


# a plain object with a child of the user's: the template head takes its place
old = bpy.data.objects.new("Face 1", bpy.data.meshes.new("Face 1"))
scene.collection.objects.link(old)
old.location = (1.0, 2.0, 0.0)
lamp = bpy.data.objects.new("Lamp", None)
scene.collection.objects.link(lamp)
lamp.parent = old
lamp.location = (0.0, 0.0, 0.5)
bpy.context.view_layer.update()
lamp_world = [list(r) for r in lamp.matrix_world]
head = sb.import_template(bundle(os.path.join(work, "a.npz")), "Face 1", replace=old)
bpy.context.view_layer.update()
report["replaced"] = {
    "name": head.name,
    "location": list(head.location),
    "lamp_parent": lamp.parent.name if lamp.parent else None,
    "lamp_world_kept": np.allclose(np.array(lamp.matrix_world), np.array(lamp_world)),
    "parts": sorted(k for k in parts_of(head) if k),
    "children_world": [
        np.allclose(np.array(c.matrix_world), np.array(head.matrix_world)) for c in head.children if c.get("nfe_part")
    ],
    "key_values": sorted({b.value for b in head.data.shape_keys.key_blocks[1:]}),
    "loops": sorted({len(p.vertices) for p in head.data.polygons}),
}

# the user's: a shape key and a key value, a child on the hat, a modifier and a renamed material on the hair
parts = parts_of(head)
user = head.shape_key_add(name="Smirk", from_mix=False)
offset = np.zeros((len(user.data), 3), np.float32)
offset[5] = (0.0, 0.0, 0.02)
user.data.foreach_set("co", (coords(user) + offset).reshape(-1))
user.value = 0.4
head.data.shape_keys.key_blocks["jawOpen"].value = 0.8
feather = bpy.data.objects.new("Feather", None)
scene.collection.objects.link(feather)
feather.parent = parts["hat"]
feather.location = (0.0, 0.0, 0.3)
parts["hair"].modifiers.new("Solid", "SOLIDIFY")
hair_material = parts["hair"].active_material
hair_material.name = "My hair"
bpy.context.view_layer.update()
feather_world = [list(r) for r in feather.matrix_world]
before = {k: o.as_pointer() for k, o in parts.items()}
old_images = sorted(i.name for i in bpy.data.images if i.name.startswith("NFE Face 1"))

# a re-fit: everything 1.5x, the hair of another topology, the hat gone, glasses new
b = bundle(os.path.join(work, "b.npz"), scale=1.5, covering=("hair", "glasses"), hair_faces=7)
same = sb.import_template(b, "ignored", replace=head)
bpy.context.view_layer.update()
parts = parts_of(same)
keys = same.data.shape_keys.key_blocks
v, _, _ = grid(3)
blender = lambda p: np.stack([p[:, 0], -p[:, 2], p[:, 1]], 1) * 0.45  # noqa: E731
template_image = parts["head"].active_material.node_tree.nodes["NFE Texture"].image
report["updated"] = {
    "same_head": same == head,
    "kept": {k: before.get(k) == o.as_pointer() for k, o in parts.items() if k in before},
    "parts": sorted(k for k in parts if k),
    "keys": [kb.name for kb in keys],
    "values": [
        keys["Smirk"].value,
        keys["jawOpen"].value,
        keys["eyeBlinkLeft"].value if "eyeBlinkLeft" in keys else None,
    ],
    "basis_error": float(np.abs(coords(keys["Basis"]) - blender(v * 1.5)).max()),
    "mesh_error": float(np.abs(coords(same.data) - blender(v * 1.5)).max()),
    "smirk_offset_error": float(np.abs(coords(keys["Smirk"]) - coords(keys["Basis"]) - offset).max()),
    "hair_faces": len(parts["hair"].data.polygons),
    "hair_modifiers": [m.type for m in parts["hair"].modifiers],
    "hair_material": parts["hair"].active_material.name,
    "hair_mesh_name": parts["hair"].data.name,
    "hat_gone": "Face 1 hat" not in bpy.data.objects,
    "feather_parent": feather.parent.name if feather.parent else None,
    "feather_world_kept": np.allclose(np.array(feather.matrix_world), np.array(feather_world)),
    "glasses_world_is_head": np.allclose(np.array(parts["glasses"].matrix_world), np.array(same.matrix_world)),
    "glasses_material": parts["glasses"].active_material.name,
    "template_pixel": round(template_image.pixels[0], 2),
    "images": sorted(i.name for i in bpy.data.images if i.name.startswith("NFE Face 1")),
    "old_images": old_images,
    "groups": sorted(g.name for g in same.vertex_groups),
}

# without the covering parts: they go, the head and eyes stay
c = bundle(os.path.join(work, "c.npz"), covering=())
sb.import_template(c, "ignored", replace=same)
report["no_parts"] = sorted(k for k in parts_of(same) if k)
print("REPORT " + json.dumps(report))
