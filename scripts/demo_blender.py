"""The demo as a Blender job (run by scripts/demo.sh in Blender's Python, the bpy module): install the
built extension, generate a face, edit it with a prepared mask (the hair brought lower over the
forehead), transfer another face's appearance, import both as textured meshes, save out/demo/demo.blend
and render out/demo/demo.png with Cycles.  argv: ZIP OUT_DIR"""

import json
import os
import sys

import bpy

zip_path, out = sys.argv[1], os.path.abspath(sys.argv[2])
bpy.ops.wm.read_factory_settings(use_empty=True)
bpy.ops.extensions.package_install_files(filepath=zip_path, repo="user_default", enable_on_install=True)
prefs = bpy.context.preferences.addons["bl_ext.user_default.nerf_face_editing"].preferences
prefs.python = os.environ.get("NFE_PYTHON", sys.executable)

scene = bpy.context.scene
bpy.ops.wm.save_as_mainfile(filepath=os.path.join(out, "demo.blend"))  # faces are kept beside it from now on
scene.render.resolution_x = scene.render.resolution_y = 128
cam = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
cam.data.lens = 4.2647 * cam.data.sensor_width  # the engine's FFHQ focal
scene.collection.objects.link(cam)
scene.camera = cam
cam.location = (0.0, -2.7 * 0.45, 0.2 * 0.45)
cam.rotation_euler = (1.5707963, 0.0, 0.0)

bpy.ops.nfe.generate(seed=7, truncation=0.7)
bpy.ops.nfe.paint_mask(size=128)
face = scene.nfe_faces[0]
mask = face.mask_image
w, h = mask.size
px = list(mask.pixels)
skin, hair = (204 / 255, 102 / 255, 51 / 255), (51 / 255, 204 / 255, 51 / 255)
top = max(y for y in range(h) if any(abs(px[(y * w + x) * 4] - skin[0]) < 0.02 for x in range(w)))  # rows run bottom up
for y in range(top - 10, top + 1):
    for x in range(w):
        i = (y * w + x) * 4
        if abs(px[i] - skin[0]) < 0.02 and abs(px[i + 1] - skin[1]) < 0.02:
            px[i : i + 3] = hair
mask.pixels[:] = px
bpy.ops.nfe.apply_edit(steps=40)
bpy.ops.nfe.generate(seed=11, truncation=0.7)
bpy.ops.nfe.style_transfer(face_index=0, donor_index=1, mix=1.0)
bpy.ops.nfe.import_mesh(face_index=0, resolution=192, texture_size=1024)
bpy.ops.nfe.import_mesh(face_index=2, resolution=192, texture_size=1024)
left, right = scene.nfe_faces[0].mesh_object, scene.nfe_faces[2].mesh_object
left.location.x, right.location.x = -0.13, 0.13

# a picture: both heads, a sun and a wider camera
light = bpy.data.objects.new("Sun", bpy.data.lights.new("Sun", "SUN"))
light.rotation_euler = (0.9, 0.0, 0.4)
scene.collection.objects.link(light)
world = bpy.data.worlds.new("World")
world.color = (0.8, 0.8, 0.8)
scene.world = world
cam.data.lens = 50.0
cam.location = (0.0, -1.0, 0.05)
scene.render.engine = "CYCLES"
scene.cycles.samples = 16
scene.render.resolution_x, scene.render.resolution_y = 512, 320
scene.render.filepath = os.path.join(out, "demo.png")
bpy.ops.render.render(write_still=True)
bpy.ops.wm.save_mainfile()
print(
    json.dumps(
        {
            "blend": bpy.data.filepath,
            "picture": scene.render.filepath,
            "faces": [
                (f.name, json.loads(f.history or "[]")[-1]["op"] if f.history else None) for f in scene.nfe_faces
            ],
        }
    )
)
