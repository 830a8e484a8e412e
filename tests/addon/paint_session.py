"""Run inside Blender's Python (the bpy module): paint a face's mask with Blender's own paint operator and the
add-on's palette and brush, as a person does in the Image Editor, then apply the edit. Prints one JSON line with
what it saw; the painted labels it expects go to WORKDIR/expected.npy. argv: ZIP MODEL WORKDIR

Headless Blender draws nothing, so an Image Editor made here never gets the view that maps the mouse onto the
image (`paint.image_paint` then finishes and paints nothing). The one of Blender's own Texture Paint workspace
was drawn when its startup file was saved and keeps that view: the strokes are made there."""

import json
import os
import sys
from importlib import import_module

import bpy
import numpy as np
from session_common import front_camera, install

zip_path, model, work = sys.argv[1:4]
report = {"blender": bpy.app.version_string}

pkg = install(zip_path, model, empty=False)  # the startup file, with its workspaces
ops_mod = import_module(pkg + ".operators")
labels_mod = import_module(pkg + ".labels")

scene = bpy.context.scene
front_camera(scene)
cam = scene.camera

# Blender's own paint brush, made as when a person first enters a paint mode (in the UI, Paint Mask's Image
# Editor in Paint mode makes it; headless Blender updates no editor)
paint = scene.tool_settings.image_paint
bpy.context.view_layer.objects.active = bpy.data.objects["Cube"]
bpy.ops.object.mode_set(mode="TEXTURE_PAINT")
bpy.ops.object.mode_set(mode="OBJECT")
brush = paint.brush
report["brush"] = brush.name if brush else None
report["brush_antialiasing_before"] = brush.use_paint_antialiasing

# a palette of other values, as Blender 5.0 makes of a 4.x file's (its colours converted to scene linear)
stale = bpy.data.palettes.new("NFE Labels")
for rgb in labels_mod.PALETTE:
    stale.colors.new().color = [(v / 255.0) ** 2.2 for v in rgb]

bpy.ops.nfe.generate(seed=7, truncation=0.7)
bpy.ops.nfe.paint_mask(size=64)
face = scene.nfe_faces[0]
mask = face.mask_image
palette = paint.palette
report["palette"] = [palette.name, len(palette.colors), palette == stale]
report["palette_values"] = [[round(v * 255.0, 3) for v in c.color] for c in palette.colors]
report["brush_antialiasing"] = brush.use_paint_antialiasing
falloff = "curve_distance_falloff_preset" if hasattr(brush, "curve_distance_falloff_preset") else "curve_preset"
report["brush_falloff"] = getattr(brush, falloff)
report["mask_colorspace"] = mask.colorspace_settings.name
report["mask_file"] = bpy.path.abspath(mask.filepath)

# the mask in the Texture Paint workspace's Image Editor, in Paint mode
screen = bpy.data.screens["Texture Paint"]
area = next(a for a in screen.areas if a.type == "IMAGE_EDITOR")
region = next(r for r in area.regions if r.type == "WINDOW")
space = area.spaces.active
space.image = mask
space.ui_mode = "PAINT"
override = {"window": bpy.context.window, "screen": screen, "area": area, "region": region}
w, h = mask.size
unified = getattr(paint, "unified_paint_settings", None) or scene.tool_settings.unified_paint_settings


def to_region(x, y):
    """Pixel (x, y) of the mask (rows bottom up, as Blender's) -> the region's mouse coordinates."""
    return region.view2d.view_to_region((x + 0.5) / w, (y + 0.5) / h, clip=False)


def pick(label):
    """A click on the palette's swatch: the palette's active colour, set on the brush as Blender's UI does
    (on the unified colour when the brush uses it)."""
    palette.colors.active = palette.colors[label]
    (unified if unified.use_unified_color else brush).color = palette.colors[label].color


def stroke(points):
    """One stroke through mask pixels `points` (sub-pixel steps between them), with Blender's paint operator."""
    xy = []
    for (x0, y0), (x1, y1) in zip(points, points[1:]):
        n = max(int(4 * max(abs(x1 - x0), abs(y1 - y0))), 1)
        xy += [(x0 + (x1 - x0) * t / n, y0 + (y1 - y0) * t / n) for t in range(n)]
    xy.append(points[-1])
    items = [
        {
            "name": "",
            "location": (0.0, 0.0, 0.0),
            "mouse": to_region(x, y),
            "mouse_event": (0.0, 0.0),
            "is_start": i == 0,
            "pressure": 1.0,
            "size": float(radius),
            "time": 0.0,
            "x_tilt": 0.0,
            "y_tilt": 0.0,
        }
        for i, (x, y) in enumerate(xy)
    ]
    with bpy.context.temp_override(**override):
        bpy.ops.ed.undo_push()
        return bpy.ops.paint.image_paint(stroke=items, mode="NORMAL")


def pixels():
    return np.array(mask.pixels[:], dtype=np.float32).reshape(h, w, 4)


radius = 2
(unified if unified.use_unified_size else brush).size = radius
report["mapped"] = [to_region(0, 0), to_region(w - 1, h - 1)]
# one stroke for each label, crossing the last ones where they meet (the last stroke's label wins there)
expected = np.full((h, w), -1, dtype=np.int8)  # per pixel (rows top down, as in the PNG): the label painted last
strokes = []
labels = [*range(1, len(labels_mod.PALETTE)), 0]  # background last, across the others: it changes pixels
for i, label in enumerate(labels):
    y = 3 + i * 4
    path = [(4, y), (30, y + (3 if i % 2 else -3)), (59, y)]
    if i == len(labels) - 1:
        path = [(6, 4), (32, 40), (58, 60)]  # a diagonal across all the others
    pick(label)
    before = pixels()
    result = stroke(path)
    after = pixels()
    changed = np.abs(after[..., :3] - before[..., :3]).max(axis=-1) > 0
    colours = {tuple(int(round(v * 255.0)) for v in c) for c in after[changed][:, :3]}
    strokes.append([label, sorted(result), int(changed.sum()), sorted(colours)])
    expected[::-1][changed] = label
report["strokes"] = strokes
np.save(os.path.join(work, "expected.npy"), expected)

# Apply Edit: the add-on saves the painted pixels and the engine reads them as labels
report["painted_file"] = os.path.join(ops_mod._job_dir("edit", face), "painted.png")
old_path = face.path
bpy.ops.nfe.apply_edit(steps=1)
report["edited"] = face.path != old_path and os.path.exists(face.path)
report["history"] = json.loads(face.history)[-1]

# a file whose palette holds other values (as Blender 5.0 reads a 4.x file's) has the label values again once open
for c in palette.colors:
    c.color = [v**2.2 for v in c.color]
blend = os.path.join(work, "painted.blend")
bpy.ops.wm.save_as_mainfile(filepath=blend)
bpy.ops.wm.open_mainfile(filepath=blend)
report["palette_values_after_reopen"] = [
    [round(v * 255.0, 3) for v in c.color] for c in bpy.data.palettes["NFE Labels"].colors
]
print("REPORT " + json.dumps(report))
