"""Run inside Blender's Python (the bpy module): Import Mesh with a model without a geometry decoder (EG3D
weights) whose face renders see-through: refused with Auto Level, imported with the panel's Level.
Prints one JSON line with what it saw. argv: ZIP MODEL WORKDIR LEVEL"""

import json
import sys
from importlib import import_module

import bpy
from session_common import Layout, install

zip_path, model, work, level = sys.argv[1], sys.argv[2], sys.argv[3], float(sys.argv[4])
report = {}

pkg = install(zip_path, model)
scene = bpy.context.scene


bpy.ops.nfe.generate(seed=1)
panel = type("Panel", (), {"layout": Layout()})()
import_module(pkg + ".panels").NFE_PT_face.draw(panel, bpy.context)
report["panel"] = panel.layout.drawn
report["auto_level_default"] = scene.nfe.mesh_auto_level
try:
    bpy.ops.nfe.import_mesh(face_index=0, resolution=48, texture_size=64)
    report["auto"] = "imported"
except RuntimeError as exc:
    report["auto"] = str(exc)
scene.nfe.mesh_auto_level = False
scene.nfe.mesh_level = level
bpy.ops.nfe.import_mesh(face_index=0, resolution=48, texture_size=64)
obj = scene.nfe_faces[0].mesh_object
report["mesh"] = {
    "vertices": len(obj.data.vertices),
    "groups": [g.name for g in obj.vertex_groups],
    "material": obj.active_material.name if obj.active_material else None,
}
print("REPORT " + json.dumps(report))
eng = import_module(pkg + ".engine")
eng.shutdown()
