"""Run inside Blender's Python (the bpy module): install the built extension and drive it as a user's
script would. Prints one JSON line with what it saw. argv: ZIP MODEL WORKDIR [--mesh]"""

import json
import os
import sys

import bpy
from session_common import Layout, front_camera, install

zip_path, model, work = sys.argv[1:4]
do_mesh = "--mesh" in sys.argv
report = {}

pkg = install(zip_path, model)
report["operators"] = sorted(name for name in dir(bpy.ops.nfe) if not name.startswith("_"))


def panel_drawn():
    from importlib import import_module

    panel = type("Panel", (), {"layout": Layout()})()
    panels = import_module(pkg + ".panels")
    panels.NFE_PT_face.draw(panel, bpy.context)
    for item in bpy.context.scene.nfe_faces:  # the faces list's rows
        panels.NFE_UL_faces.draw_item(None, bpy.context, panel.layout, None, item, 0, None, "", 0)
    return panel.layout.drawn


scene = bpy.context.scene
front_camera(scene)
cam = scene.camera
cam_data = cam.data

bpy.ops.nfe.generate(seed=7, truncation=0.7)
bpy.ops.nfe.preview(size=64)
report["faces"] = [f.name for f in scene.nfe_faces]
report["panel"] = panel_drawn()
report["preview"] = bool(bpy.data.images.get("NFE Preview Face_7"))  # named after the face file
report["background_fit"] = cam_data.background_images[0].frame_method
other = bpy.data.scenes.new("Other scene")  # its own "Face 7": a file of its own, not the first scene's overwritten
with bpy.context.temp_override(scene=other):
    bpy.ops.nfe.generate(seed=7, truncation=0.7)
report["other_scene_face"] = (
    [f.name for f in other.nfe_faces],
    other.nfe_faces[0].path != scene.nfe_faces[0].path,
    scene.nfe_faces[0].thumbnail is not None and scene.nfe_faces[0].thumbnail != other.nfe_faces[0].thumbnail,
)
bpy.data.scenes.remove(other)
cam_data.type = "ORTHO"  # the engine renders perspective cameras: a message, nothing rendered
try:
    bpy.ops.nfe.preview(size=64)
    report["ortho"] = "accepted"
except RuntimeError as exc:
    report["ortho"] = str(exc)
cam_data.type = "PERSP"
bpy.ops.nfe.paint_mask(size=64)
face = scene.nfe_faces[0]
mask = face.mask_image
px = list(mask.pixels)
w, h = mask.size
hair = (51 / 255, 204 / 255, 51 / 255)
for y in range(h - 20, h - 8):  # a painted hair band near the top (Blender rows run bottom up)
    for x in range(16, 48):
        i = (y * w + x) * 4
        px[i : i + 3] = hair
mask.pixels[:] = px
old_path = face.path
copied = bpy.context.scene.copy()  # a copy of the scene shares the face's images: the edit leaves the copy's alone
bpy.ops.nfe.apply_edit(steps=2)
report["copy_thumbnail_kept"] = [
    copied.nfe_faces[0].thumbnail is not None,
    copied.nfe_faces[0].thumbnail != face.thumbnail,
]
bpy.data.scenes.remove(copied)
report["edited"] = face.path != old_path and os.path.exists(face.path)
report["history"] = [h["op"] for h in json.loads(face.history)]
report["history_line"] = next(x for x in panel_drawn() if x.startswith("History"))
# the thumbnail and the preview show the edited face: rendered from its new file
report["refreshed"] = [
    os.path.basename(os.path.dirname(bpy.path.abspath(im.filepath)))
    for im in (face.thumbnail, face.preview_image, cam_data.background_images[0].image)
]

# a foreign colour in the mask: a message, nothing changed
first_pixel = px[0:3]
px[0:3] = (0.5, 0.1, 0.9)
mask.pixels[:] = px
path_before = face.path
try:
    bpy.ops.nfe.apply_edit(steps=1)
    report["bad_mask"] = "accepted"
except RuntimeError as exc:
    report["bad_mask"] = str(exc)
report["bad_mask_unchanged"] = face.path == path_before

import matplotlib  # noqa: E402

hopper = os.path.join(matplotlib.get_data_path(), "sample_data", "grace_hopper.jpg")
bpy.ops.nfe.invert_photo(filepath=hopper, steps=1, every_step=True)
report["inverted"] = scene.nfe_faces[-1].name

# a failed job (a photo without a face): the engine's message, the scene and the face folder as they were
blank = os.path.join(work, "blank.png")
img = bpy.data.images.new("blank", 64, 64)
img.pixels[:] = [0.5] * (64 * 64 * 4)
img.filepath_raw, img.file_format = blank, "PNG"
img.save()
bpy.data.images.remove(img)
before = (
    len(scene.nfe_faces),
    len(bpy.data.images),
    len(bpy.data.objects),
    sorted(os.listdir(os.path.dirname(face.path))),
)
try:
    bpy.ops.nfe.invert_photo(filepath=blank, steps=1)
    report["failed_job"] = "accepted"
except RuntimeError as exc:
    report["failed_job"] = str(exc)
report["failed_job_unchanged"] = before == (
    len(scene.nfe_faces),
    len(bpy.data.images),
    len(bpy.data.objects),
    sorted(os.listdir(os.path.dirname(face.path))),
)

bpy.ops.nfe.generate(seed=8)
bpy.ops.nfe.style_transfer(face_index=0, donor_index=2, mix=1.0)
report["faces_after_style"] = [f.name for f in scene.nfe_faces]

if do_mesh:
    bpy.ops.nfe.import_mesh(face_index=0, resolution=64, texture_size=256)
    obj = scene.nfe_faces[0].mesh_object
    report["mesh"] = {
        "name": obj.name,
        "groups": sorted(g.name for g in obj.vertex_groups),
        "vertices": len(obj.data.vertices),
        "height_m": obj.dimensions.z,
        "material": obj.active_material.name if obj.active_material else None,
    }
    bpy.ops.nfe.import_mesh(face_index=0, resolution=64, texture_size=256)
    report["mesh_objects_after_reimport"] = sum(1 for o in bpy.data.objects if o.type == "MESH")
    # the engine's silhouette and Blender's render of the imported mesh from the same cameras
    import math  # noqa: E402
    from importlib import import_module  # noqa: E402

    import numpy as np  # noqa: E402

    ops_mod = import_module(pkg + ".operators")
    eng_mod = import_module(pkg + ".engine")
    scene.render.engine = "BLENDER_WORKBENCH"
    scene.render.film_transparent = True
    scene.render.resolution_x = scene.render.resolution_y = 96
    ious = []
    for yaw, pitch in ((0.0, 0.0), (30.0, 10.0), (-35.0, -5.0)):
        r = 2.7 * 0.45
        y, p = math.radians(yaw), math.radians(pitch)
        cam.location = (r * math.sin(y) * math.cos(p), -r * math.cos(y) * math.cos(p), r * math.sin(p))
        direction = -np.array(cam.location)
        cam.rotation_euler = (
            math.pi / 2 + math.atan2(direction[2], math.hypot(direction[0], direction[1])),
            0.0,
            math.atan2(-direction[0], direction[1]),
        )
        bpy.context.view_layer.update()
        face = scene.nfe_faces[0]
        out_dir = os.path.join(work, f"sil_{yaw:g}")
        res = eng_mod.client().call(
            "render",
            face=face.path,
            camera=ops_mod._camera(bpy.context.scene, face),
            size=96,
            outputs=["opacity"],
            out_dir=out_dir,
        )
        eng_img = bpy.data.images.load(res["outputs"]["opacity"])
        eng_alpha = np.array(eng_img.pixels[:]).reshape(96, 96, 4)[..., 0] > 0.5
        scene.render.filepath = os.path.join(work, f"blender_{yaw:g}.png")
        bpy.ops.render.render(write_still=True)
        bl_img = bpy.data.images.load(scene.render.filepath)
        bl_alpha = np.array(bl_img.pixels[:]).reshape(96, 96, 4)[..., 3] > 0.5
        ious.append(float((eng_alpha & bl_alpha).sum() / max((eng_alpha | bl_alpha).sum(), 1)))
    report["silhouette_iou"] = ious

# a killed worker is restarted at the next operation
from importlib import import_module  # noqa: E402

eng = import_module(pkg + ".engine")
eng.client().proc.kill()
eng.client().proc.wait()
bpy.ops.nfe.generate(seed=9)
report["after_kill"] = len(scene.nfe_faces)

# a Save Copy of the unsaved file: the copy gets its faces, this session's stay in the user folder
unsaved_paths = [f.path for f in scene.nfe_faces]
bpy.ops.wm.save_as_mainfile(filepath=os.path.join(work, "early_copy.blend"), copy=True)
report["unsaved_copy"] = [
    [f.path for f in scene.nfe_faces] == unsaved_paths,
    len(os.listdir(os.path.join(work, "early_copy_faces"))) > 0,
]
# a scene renamed while a job runs is found again by its session id
eng_mod = import_module(pkg + ".engine")
key = eng_mod.scene_key(scene)
scene.name = "Renamed scene"
report["renamed_scene_found"] = eng_mod.find_scene(key) == scene
scene.name = key[1]
# a second camera's preview: the first camera's background keeps its own render through a save
cam2 = bpy.data.objects.new("Cam2", bpy.data.cameras.new("Cam2"))
scene.collection.objects.link(cam2)
cam2.matrix_world, cam2.data.lens = cam.matrix_world.copy(), cam_data.lens
scene.camera = cam2
bpy.ops.nfe.preview(face_index=0, size=48)
scene.camera = cam
report["first_camera_preview"] = list(cam_data.background_images[0].image.size)

blend = os.path.join(work, "faces.blend")
os.makedirs(os.path.join(work, "faces_faces"))
taken = os.path.join(work, "faces_faces", "Face_9.nfe")  # a file of another project once saved under this name
with open(taken, "wb") as f:
    f.write(b"another project's face")
mask = scene.nfe_faces[0].mask_image  # painted strokes, in memory only: the .blend keeps them
px = list(mask.pixels)
px[0:3] = first_pixel
px[4:7] = hair
mask.pixels[:] = px
scene.nfe.busy = True  # as when the file is saved while a job runs (Ctrl+S reaches Blender during one)
bpy.ops.wm.save_as_mainfile(filepath=blend)
bpy.ops.wm.open_mainfile(filepath=blend)
scene = bpy.context.scene
with open(taken, "rb") as f:
    report["taken_file_kept"] = f.read() == b"another project's face"
report["face_9_path"] = os.path.basename(scene.nfe_faces[-1].path)
report["first_camera_preview_after_reopen"] = list(bpy.data.objects["Cam"].data.background_images[0].image.size)
before_edit = scene.nfe_faces[0].path
bpy.ops.nfe.apply_edit(face_index=0, steps=1)  # straight after reopening: the packed strokes are what it edits to
report["edit_after_reopen"] = scene.nfe_faces[0].path != before_edit
mask = scene.nfe_faces[0].mask_image
report["mask_after_reopen"] = [
    mask.packed_file is not None,
    [round(v, 2) for v in mask.pixels[0:3]],
    [round(v, 2) for v in mask.pixels[4:7]],
]
report["first_pixel"] = [round(v, 2) for v in first_pixel]
# Save Copy: the copy takes its faces' files along; the open file's faces stay where they were
paths = [f.path for f in scene.nfe_faces]
bpy.ops.wm.save_as_mainfile(filepath=os.path.join(work, "copy.blend"), copy=True)
report["save_copy"] = [
    [f.path for f in scene.nfe_faces] == paths,
    sorted(os.listdir(os.path.join(work, "copy_faces"))) != [],
]
report["busy_after_reopen"] = scene.nfe.busy
report["reopened"] = [
    (f.name, os.path.exists(f.path), os.path.dirname(f.path).endswith("faces_faces")) for f in scene.nfe_faces
]
bpy.ops.nfe.preview(face_index=0, size=32)
report["preview_after_reopen"] = bool(bpy.data.images.get("NFE Preview Face_7"))
bpy.ops.wm.save_mainfile()  # packs the new preview; a preview after it shows the new render, not the packed one
bpy.ops.nfe.preview(face_index=0, size=48)
report["preview_size_after_save"] = list(scene.nfe_faces[0].preview_image.size)
inverted = next(i for i, f in enumerate(scene.nfe_faces) if f.name == report["inverted"])
bpy.ops.nfe.preview(face_index=inverted, size=32)  # its generator tuning came along beside the .blend
report["inverted_preview_after_reopen"] = os.path.exists(
    scene.nfe_faces[inverted].path + ".tuning.safetensors"
) and bool(bpy.data.images.get(f"NFE Preview {report['inverted']}"))

# a face file from an earlier model file: it previews, and the engine's warning is reported (printed in background mode)
import dataclasses  # noqa: E402

from nfe_engine.face import Face  # noqa: E402

dataclasses.replace(Face.load(scene.nfe_faces[0].path), model_id="tiny:0123abcd").save(scene.nfe_faces[0].path)
report["preview_of_old_face"] = bpy.ops.nfe.preview(face_index=0, size=32) == {"FINISHED"}
# the orbit camera: the engine sees it as its own orbit camera at that yaw and pitch
from importlib import import_module  # noqa: E402

import numpy as np  # noqa: E402

from nfe_engine.camera import Camera  # noqa: E402

bpy.data.objects.new("NFE Camera", None)  # an object of that name that is no camera: the orbit camera is NFE Camera.001
bpy.ops.nfe.orbit_camera(yaw=-20.0)
bpy.ops.nfe.orbit_camera(yaw=30.0, pitch=10.0)  # the same camera again
report["orbit_cameras"] = sorted(
    o.name for o in bpy.data.objects if o.type == "CAMERA" and o.name.startswith("NFE Camera")
)
seen = import_module(pkg + ".operators")._camera(bpy.context.scene, scene.nfe_faces[0])
report["orbit_camera"] = [
    scene.camera.name,
    bool(np.allclose(np.reshape(seen["cam2world"], (4, 4)), Camera.orbit(30.0, 10.0).cam2world, atol=1e-5)),
    bool(np.allclose(np.reshape(seen["intrinsics"], (3, 3)), Camera.orbit(30.0, 10.0).intrinsics, atol=1e-5)),
]

# removing a face from the list: the active face and the donor stay the faces they were
names = [f.name for f in scene.nfe_faces]
scene.nfe_active, scene.nfe.donor_index = len(names) - 1, 0
removed_path = scene.nfe_faces[1].path
bpy.ops.nfe.remove_face(face_index=1)
report["after_remove"] = [
    [f.name for f in scene.nfe_faces] == names[:1] + names[2:],
    scene.nfe_faces[scene.nfe_active].name == names[-1],
    scene.nfe_faces[scene.nfe.donor_index].name == names[0],
    os.path.exists(removed_path),
]
print("REPORT " + json.dumps(report))
