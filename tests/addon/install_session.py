"""Run inside Blender's Python (the bpy module) as a designer with only the extension's zip would: install it
into a clean user folder, read the panel's first-run box, press Install Engine (the engine wheel the
extension carries; the test runs this file from a copy outside the project, with no NFE_* variable and
nothing on sys.path that finds the project's engine), generate a face and import its mesh with the engine it
installed. On the way: a first press that fails at the engine's step (a constraint no package index meets)
shows pip's own words, and the second press resumes after the steps done; later, another build of the
extension's wheel updates the engine at the next operation, with a message. Prints one JSON line.
argv: ZIP REPO (the project's folder: only to check that nothing here comes from it)"""

import importlib
import importlib.util
import json
import os
import subprocess
import sys
import time
import zipfile

import bpy
from session_common import Layout  # copied beside this script

zip_path, repo = sys.argv[1:3]
report = {"sys_path_clean": importlib.util.find_spec("nfe_engine") is None and repo not in sys.path}
bpy.ops.wm.read_factory_settings(use_empty=True)
bpy.ops.extensions.package_install_files(filepath=zip_path, repo="user_default", enable_on_install=True)
pkg = "bl_ext.user_default.nerf_face_editing"
prefs = bpy.context.preferences.addons[pkg].preferences
installer = importlib.import_module(pkg + ".installer")
panels = importlib.import_module(pkg + ".panels")


def panel_drawn():
    panel = type("Panel", (), {"layout": Layout(labels="")})()
    panels.NFE_PT_face.draw(panel, bpy.context)
    return panel.layout.drawn


def install(**env):
    """Press Install Engine (background mode: it blocks) with these variables set for its steps."""
    saved = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    try:
        return sorted(bpy.ops.nfe.install_engine())
    except RuntimeError as exc:  # the operator's error report
        return str(exc)
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


report["first_run_panel"] = panel_drawn()

# first press: the engine's dependencies cannot be met (torch can): the step's own pip output comes back
constraints = os.path.join(os.getcwd(), "impossible.txt")
with open(constraints, "w") as f:
    f.write("torch==2.13.0\nsafetensors==0.0.1\n")
t0 = time.time()
report["failed_press"] = install(PIP_CONSTRAINT=constraints)
report["failed_panel"] = panel_drawn()
venv = os.path.join(bpy.utils.extension_path_user(pkg, path=""), "engine-venv")
source = installer.bundled()
work = os.path.join(bpy.utils.extension_path_user(pkg, path=""), "install")
report["pending_after_failure"] = [s.key for s in installer.pending(installer.plan(source, venv, work), venv)]

# second press: resumes at the engine's step
report["install"] = install()
report["install_seconds"] = round(time.time() - t0, 1)
report["python"] = prefs.python
report["python_in_user_folder"] = prefs.python == installer.venv_python(venv)
report["panel_after_install"] = panel_drawn()
probe = subprocess.run(
    [
        prefs.python,
        "-c",
        "import json, sys, anny, mediapipe, nfe_engine; print(json.dumps([nfe_engine.__file__, sys.path]))",
    ],
    capture_output=True,
    text=True,
    cwd=os.path.dirname(prefs.python),
)
report["imports"] = probe.returncode == 0
engine_file, engine_path = json.loads(probe.stdout) if probe.returncode == 0 else ("", [])
report["engine_in_venv"] = engine_file.startswith(os.path.realpath(venv)) or engine_file.startswith(venv)
report["engine_path_outside_repo"] = not any(p.startswith(os.path.realpath(repo)) for p in engine_path)
with open(os.path.join(venv, "pyvenv.cfg")) as f:
    report["venv_cfg_outside_repo"] = os.path.realpath(repo) not in f.read()

t0 = time.time()
bpy.ops.nfe.generate(seed=3, truncation=0.7)
bpy.ops.nfe.import_mesh(resolution=64, texture_size=256)
report["face_seconds"] = round(time.time() - t0, 1)
scene = bpy.context.scene
report["faces"] = [f.name for f in scene.nfe_faces]
mesh = scene.nfe_faces[0].mesh_object
report["mesh"] = [mesh.type, len(mesh.data.vertices) > 100, sorted(g.name for g in mesh.vertex_groups)[:3]]

# another build of the extension's wheel (as an updated extension brings): the next operation updates the engine
wheel = source.target
with zipfile.ZipFile(wheel, "a") as z:
    z.comment = b"another build"
t0 = time.time()
bpy.ops.nfe.generate(seed=4, truncation=0.7)
report["update_seconds"] = round(time.time() - t0, 1)
report["faces_after_update"] = [f.name for f in scene.nfe_faces]
report["pending_after_update"] = [
    s.key for s in installer.pending(installer.plan(installer.bundled(), venv, work), venv)
]
print("REPORT " + json.dumps(report))
