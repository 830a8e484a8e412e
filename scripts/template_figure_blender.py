"""The Blender half of scripts/make_template_figure.py (run in Blender's Python, the bpy module): install the
built extension, and for each seed generate the face, import it as a sculpt and as a template (the add-on's
Import Mesh), and render with Cycles at the given orbit view: the sculpt in clay, the template's wireframe
(head and eyes), the textured template, and the template with jawOpen and with mouthSmileLeft at 1.
argv: ZIP OUT_DIR SIZE YAW PITCH SEED [SEED ...]; writes OUT_DIR/<seed>_<column>.png and prints JSON."""

import json
import os
import sys

import bpy

zip_path, out, size, yaw, pitch = (
    sys.argv[1],
    os.path.abspath(sys.argv[2]),
    int(sys.argv[3]),
    *map(float, sys.argv[4:6]),
)
seeds = [int(s) for s in sys.argv[6:]]
bpy.ops.wm.read_factory_settings(use_empty=True)
bpy.ops.extensions.package_install_files(filepath=zip_path, repo="user_default", enable_on_install=True)
addon = "bl_ext.user_default.nerf_face_editing"
prefs = bpy.context.preferences.addons[addon].preferences
prefs.python = os.environ.get("NFE_PYTHON", sys.executable)

scene = bpy.context.scene
bpy.ops.wm.save_as_mainfile(filepath=os.path.join(out, "template_figure.blend"))
scene.render.engine = "CYCLES"
scene.cycles.samples = 24
scene.render.resolution_x = scene.render.resolution_y = size
light = bpy.data.objects.new("Sun", bpy.data.lights.new("Sun", "SUN"))
light.rotation_euler = (0.9, 0.0, 0.5)
light.data.energy = 3.5
scene.collection.objects.link(light)
world = bpy.data.worlds.new("World")
world.color = (0.6, 0.6, 0.6)
scene.world = world


def material(name, colour, roughness=0.6):
    m = bpy.data.materials.new(name)
    m.use_nodes = True
    bsdf = m.node_tree.nodes["Principled BSDF"]
    bsdf.inputs["Base Color"].default_value = colour
    bsdf.inputs["Roughness"].default_value = roughness
    return m


clay = material("clay", (0.36, 0.36, 0.36, 1))
paper, ink = material("paper", (0.8, 0.8, 0.8, 1)), material("ink", (0.02, 0.02, 0.05, 1), 1.0)


def wireframe(objects):
    """The objects' own edges (quads as quads, as Blender's viewport shows them) drawn as thin dark strips on a
    light surface: a Wireframe modifier over the mesh, its strips in a second material. Returns an undo."""
    saved = []
    for o in objects:
        saved.append((o, list(o.data.materials)))
        o.data.materials.clear()
        o.data.materials.append(paper)
        o.data.materials.append(ink)
        mod = o.modifiers.new("figure_wire", "WIREFRAME")
        mod.thickness = 0.0025 * max(objects[0].dimensions)
        mod.use_replace = False
        mod.use_even_offset = False
        mod.material_offset = 1

    def undo():
        for o, materials in saved:
            o.modifiers.remove(o.modifiers["figure_wire"])
            o.data.materials.clear()
            for m in materials:
                o.data.materials.append(m)

    return undo


def render(name, override=None):
    scene.view_layers[0].material_override = override
    scene.render.filepath = os.path.join(out, name + ".png")
    bpy.ops.render.render(write_still=True)
    return scene.render.filepath


def family(head):
    return [head, *head.children_recursive]


written = {}
s = scene.nfe
for seed in seeds:
    bpy.ops.nfe.generate(seed=seed, truncation=1.0)
    index = len(scene.nfe_faces) - 1
    item = scene.nfe_faces[index]
    s.mesh_topology = "SCULPT"
    bpy.ops.nfe.import_mesh(face_index=index, resolution=192, texture_size=1024)
    sculpt = item.mesh_object
    bpy.ops.nfe.orbit_camera(yaw=yaw, pitch=pitch, face_index=index)  # the camera follows the head where it stands
    written[f"{seed}_sculpt"] = render(f"{seed}_sculpt", clay)
    sculpt.hide_render = True
    s.mesh_topology = "TEMPLATE"
    bpy.ops.nfe.import_mesh(face_index=index, texture_size=2048)
    head = item.mesh_object
    bpy.ops.nfe.orbit_camera(yaw=yaw, pitch=pitch, face_index=index)
    covering = [o for o in head.children_recursive if "eye" not in o.name]
    for o in covering:
        o.hide_render = True
    undo = wireframe([head] + [o for o in head.children_recursive if "eye" in o.name])
    written[f"{seed}_wireframe"] = render(f"{seed}_wireframe")
    undo()
    for o in covering:
        o.hide_render = False
    written[f"{seed}_textured"] = render(f"{seed}_textured")
    keys = head.data.shape_keys.key_blocks
    for name in ("jawOpen", "mouthSmileLeft"):
        keys[name].value = 1.0
        written[f"{seed}_{name}"] = render(f"{seed}_{name}")
        keys[name].value = 0.0
    for o in family(head):
        o.hide_render = True
bpy.ops.wm.save_mainfile()
print(json.dumps(written))
