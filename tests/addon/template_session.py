"""Run inside Blender's Python (the bpy module): Import Mesh with Topology Template (Anny's head fitted to a face of
the default model), drive jawOpen, add a shape key of the user's own, Apply Edit (which re-fits the template and
updates its objects in place). Prints one JSON line with what it saw. argv: ZIP MODEL WORKDIR"""

import json
import os
import sys
from importlib import import_module

import bpy
import numpy as np
from session_common import Layout, front_camera, install

zip_path, model, work = sys.argv[1:4]
report = {}

pkg = install(zip_path, model)
storage = import_module(pkg + ".storage")
scene = bpy.context.scene
front_camera(scene)
s = scene.nfe
report["defaults"] = [s.mesh_topology, s.mesh_parts]

bpy.ops.nfe.generate(seed=3)
face = scene.nfe_faces[0]
panel = type("Panel", (), {"layout": Layout()})()
import_module(pkg + ".panels").NFE_PT_face.draw(panel, bpy.context)
report["panel"] = panel.layout.drawn

s.mesh_topology = "TEMPLATE"
s.mesh_resolution, s.texture_size = 48, 256  # the smallest settings (Apply Edit's re-import reads the panel's)
bpy.ops.nfe.import_mesh(face_index=0)


def bundle_of(item):
    stem = os.path.splitext(os.path.basename(item.path))[0]
    return np.load(os.path.join(storage.job_dir("mesh_" + stem), "head_template.npz"))


def coords(mesh):
    out = np.empty(len(mesh.vertices) * 3, np.float32)
    mesh.vertices.foreach_get("co", out)
    return out.reshape(-1, 3)


def coords_of(block):
    out = np.empty(len(block.data) * 3, np.float32)
    block.data.foreach_get("co", out)
    return out.reshape(-1, 3)


def evaluated(obj):
    """The positions of `obj`'s evaluated mesh (shape keys mixed, modifiers applied), the view layer updated."""
    bpy.context.view_layer.update()
    ev = obj.evaluated_get(bpy.context.evaluated_depsgraph_get())
    try:
        return coords(ev.to_mesh())
    finally:
        ev.to_mesh_clear()


def describe(head):
    """The head and its children as the test reads them."""
    mesh = head.data
    keys = mesh.shape_keys
    loops = np.empty(len(mesh.polygons), np.int64)
    mesh.polygons.foreach_get("loop_total", loops)
    mat = head.active_material
    nodes = [n.bl_idname for n in mat.node_tree.nodes] if mat and mat.node_tree else []
    tex = next((n for n in mat.node_tree.nodes if n.bl_idname == "ShaderNodeTexImage"), None) if nodes else None
    return {
        "name": head.name,
        "topology": face.mesh_topology,
        "loops": {str(k): int((loops == k).sum()) for k in np.unique(loops)},
        "uv_layers": len(mesh.uv_layers),
        "reference_key": keys.reference_key.name if keys else None,
        "keys": [b.name for b in keys.key_blocks][1:] if keys else [],
        "groups": sorted(g.name for g in head.vertex_groups),
        "smooth": all(p.use_smooth for p in mesh.polygons),
        "material": [mat.name if mat else None, "ShaderNodeBsdfPrincipled" in nodes],
        "texture": [tex.image.name, list(tex.image.size), tex.image.packed_file is not None] if tex else None,
        "children": {
            c.name: {
                "part": c.get("nfe_part"),
                "loops": sorted({len(p.vertices) for p in c.data.polygons}),
                "vertices": len(c.data.vertices),
                "keys": [b.name for b in c.data.shape_keys.key_blocks][1:] if c.data.shape_keys else [],
                "groups": sorted(g.name for g in c.vertex_groups),
                "material": c.active_material.name if c.active_material else None,
                "world_is_head": np.allclose(np.array(c.matrix_world), np.array(head.matrix_world), atol=1e-6),
            }
            for c in head.children
        },
    }


head = face.mesh_object
bundle = bundle_of(face)
report["bundle"] = {
    "parts": [str(n) for n in bundle["part_names"]],
    "head_faces": list(bundle["part0_faces"].shape),
    "key_names": [str(n) for n in bundle["part0_shape_key_names"]],
}
report["first"] = describe(head)
# positions: the head's vertices are the bundle's, in metres in Blender's axes
v = bundle["part0_vertices"].astype(np.float64)
expected = np.stack([v[:, 0], -v[:, 2], v[:, 1]], 1) * 0.45
report["positions_error_m"] = float(np.abs(coords(head.data) - expected).max())
report["height_m"] = float(head.dimensions.z)

report["key_values"] = sorted({b.value for b in head.data.shape_keys.key_blocks[1:]})  # neutral: all at 0

# jawOpen at 1: the evaluated mesh moves, in the mouth region only
labels = bundle["part0_labels"].astype(np.int64)
rest = evaluated(head)
head.data.shape_keys.key_blocks["jawOpen"].value = 1.0
opened = evaluated(head)
head.data.shape_keys.key_blocks["jawOpen"].value = 0.0
moved = np.linalg.norm(opened - rest, axis=1)
names = import_module(pkg + ".labels").LABEL_NAMES
eyes = [c for c in head.children if str(c.get("nfe_part", "")).startswith("eye")]
eye_rest = [evaluated(c) for c in eyes]
head.data.shape_keys.key_blocks["jawOpen"].value = 1.0
eye_moved = [float(np.abs(evaluated(c) - r).max()) for c, r in zip(eyes, eye_rest)]
head.data.shape_keys.key_blocks["jawOpen"].value = 0.0
nose = rest[labels == names.index("nose")]
report["jaw"] = {
    "max_m": float(moved.max()),
    "by_label_m": {names[k]: float(moved[labels == k].max()) for k in np.unique(labels)},
    "moved_top_z": float(rest[moved > 0.001, 2].max()),  # the highest vertex moving more than 1 mm
    "nose_top_z": float(nose[:, 2].max()),
    "head_top_z": float(rest[:, 2].max()),
    "lower_lip_down_m": float(-(opened - rest)[labels == names.index("lip"), 2].min()),
    "eyes_m": eye_moved,
}

# the 52 keys deform the face only: nothing behind the ears (engine z < 0: Blender y > 0) moves
back = expected[:, 1] > 0.0
report["keys_back_of_head_m"] = max(
    float(np.abs(coords_of(b)[back] - expected[back]).max()) for b in head.data.shape_keys.key_blocks
)
report["back_vertices"] = int(back.sum())

# the user's own: a shape key, key values, a modifier, the head moved
user = head.shape_key_add(name="MyKey", from_mix=False)
co = np.empty(len(user.data) * 3, np.float32)
user.data.foreach_get("co", co)
co = co.reshape(-1, 3)
co[:20, 2] += 0.01  # 1 cm up on 20 vertices
user.data.foreach_set("co", co.reshape(-1))
user.value = 0.3
head.data.shape_keys.key_blocks["mouthSmileLeft"].value = 0.7
head.modifiers.new("Subdivision", "SUBSURF")
head.location = (0.2, 0.1, 0.0)
bpy.context.view_layer.update()
before = {
    "objects": sorted(o.name for o in bpy.data.objects if o.type == "MESH"),
    "pointers": {o.get("nfe_part"): o.as_pointer() for o in [head, *head.children]},
    "head_matrix": [list(r) for r in head.matrix_world],
    "materials": {o.get("nfe_part"): o.active_material.name for o in [head, *head.children]},
    "basis": coords(head.data).tolist()[:3],
}

# Apply Edit: a hair band painted on the mask; the face's mesh is re-fitted and updated in place
bpy.ops.nfe.paint_mask(size=64)
mask = face.mask_image
px = list(mask.pixels)
w, h = mask.size
hair = (51 / 255, 204 / 255, 51 / 255)
for y in range(h - 20, h - 8):
    for x in range(16, 48):
        i = (y * w + x) * 4
        px[i : i + 3] = hair
mask.pixels[:] = px
old_path = face.path
bpy.ops.nfe.apply_edit(steps=2)
report["edited"] = face.path != old_path
head2 = face.mesh_object
bundle2 = bundle_of(face)
v2 = bundle2["part0_vertices"].astype(np.float64)
expected2 = np.stack([v2[:, 0], -v2[:, 2], v2[:, 1]], 1) * 0.45
keys2 = head2.data.shape_keys.key_blocks
user2 = np.empty(len(keys2["MyKey"].data) * 3, np.float32)
keys2["MyKey"].data.foreach_get("co", user2)
user2 = user2.reshape(-1, 3)
basis2 = np.empty_like(user2)
keys2[0].data.foreach_get("co", basis2.reshape(-1))
report["after"] = describe(head2)
report["after_apply"] = {
    "same_head": head2 == head,
    "objects": sorted(o.name for o in bpy.data.objects if o.type == "MESH"),
    "objects_before": before["objects"],
    "materials_before": before["materials"],
    "pointers_kept": {  # the parts the head had before (an edit may add or remove a covering part)
        o.get("nfe_part"): before["pointers"][o.get("nfe_part")] == o.as_pointer()
        for o in [head2, *head2.children]
        if o.get("nfe_part") in before["pointers"]
    },
    "head_matrix_kept": np.allclose(np.array(head2.matrix_world), np.array(before["head_matrix"])),
    "materials": {o.get("nfe_part"): o.active_material.name for o in [head2, *head2.children]},
    "modifiers": [m.type for m in head2.modifiers],
    "values": {"MyKey": keys2["MyKey"].value, "mouthSmileLeft": keys2["mouthSmileLeft"].value},
    "basis_error_m": float(np.abs(basis2 - expected2).max()),
    "vertices_error_m": float(np.abs(coords(head2.data) - expected2).max()),
    "refit_moved_m": float(np.abs(expected2 - expected).max()),
    "user_delta_error_m": float(np.abs((user2 - basis2) - (co - expected)).max()),
    "jaw_key_error_m": float(
        np.abs(
            np.array([p.co for p in keys2["jawOpen"].data])
            - (lambda k: np.stack([k[:, 0], -k[:, 2], k[:, 1]], 1) * 0.45)(
                bundle2["part0_shape_keys"][[str(n) for n in bundle2["part0_shape_key_names"]].index("jawOpen")]
            )
        ).max()
    ),
    "images": sorted(i.name for i in bpy.data.images if i.name.startswith("NFE Face 3 ")),
}
print("REPORT " + json.dumps(report))
import_module(pkg + ".engine").shutdown()
