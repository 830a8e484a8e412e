"""Run inside Blender's Python (the bpy module): install the built extension, press Install engine with
this project as the engine source (a virtual environment in the extension's user folder, torch, the
engine, its no-deps packages, the LPIPS weights), then generate a face with the engine it installed.
Prints one JSON line. argv: ZIP SOURCE"""

import json
import os
import subprocess
import sys
import time

import bpy

zip_path, source = sys.argv[1:3]
report = {}
bpy.ops.wm.read_factory_settings(use_empty=True)
bpy.ops.extensions.package_install_files(filepath=zip_path, repo="user_default", enable_on_install=True)
prefs = bpy.context.preferences.addons["bl_ext.user_default.nerf_face_editing"].preferences
prefs.python = ""
prefs.engine_source = source
t0 = time.time()
report["install"] = sorted(bpy.ops.nfe.install_engine())
report["install_seconds"] = round(time.time() - t0, 1)
report["python"] = prefs.python
report["python_in_user_folder"] = prefs.python.startswith(
    bpy.utils.extension_path_user("bl_ext.user_default.nerf_face_editing", path="")
)
probe = subprocess.run(
    [prefs.python, "-c", "import anny, mediapipe, nfe_engine; print(nfe_engine.__file__)"],
    capture_output=True,
    text=True,
    cwd=os.path.dirname(prefs.python),
)
report["imports"] = probe.returncode == 0
report["engine_outside_source"] = not probe.stdout.strip().startswith(os.path.realpath(source))
bpy.ops.nfe.generate(seed=3, truncation=0.7)
report["faces"] = [f.name for f in bpy.context.scene.nfe_faces]
print("REPORT " + json.dumps(report))
