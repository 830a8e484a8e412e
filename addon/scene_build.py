"""Building the scene from engine outputs: images, camera backgrounds, the imported head mesh with its
material and per-part vertex groups, and the paint palette of the 15 labels."""

from __future__ import annotations

import bpy
import numpy as np
from mathutils import Matrix

from .cameras import METRES_PER_UNIT, engine_to_blender_points
from .labels import LABEL_NAMES, PALETTE


def swap_image(owner, attr: str, path: str, name: str, show=None) -> bpy.types.Image:
    """`owner.attr` becomes a new image datablock of the file at `path`, named `name`, packed at once: the next
    render of that face writes the same file, and an image still shown elsewhere (another camera's
    background, a copied scene) keeps its own pixels. Never an image found by name: another scene's face,
    or a copy of this scene, may hold that one. `show(image)` puts it where the old one was shown; then the
    old one goes if nothing uses it any more, and the new one takes the name it may have waited for
    (Blender adds .001 while another has it)."""
    old = getattr(owner, attr)
    image = bpy.data.images.load(path, check_existing=False)
    image.name = name
    image.pack()
    setattr(owner, attr, image)
    if show is not None:
        show(image)
    if old is not None and old != image and not old.users:
        bpy.data.images.remove(old)
        image.name = name
    return image


def save_pixels(image: bpy.types.Image, path: str) -> None:
    """Write the pixels `image` holds now (strokes painted since its file included; loaded from the .blend
    where it is packed) to a PNG at `path`, leaving the image as it is: its file, packing and unsaved state,
    so that a save of the .blend still keeps the strokes."""
    width, height = image.size
    if not width or not height:
        raise RuntimeError("it holds no pixels")
    pixels = [0.0] * (width * height * 4)
    image.pixels.foreach_get(pixels)
    copy = bpy.data.images.new("nfe_pixels_copy", width, height, alpha=True)
    try:
        copy.colorspace_settings.name = image.colorspace_settings.name  # before its pixels: values written as they are
        copy.pixels.foreach_set(pixels)
        copy.filepath_raw, copy.file_format = path, "PNG"
        copy.save()
    finally:
        bpy.data.images.remove(copy)


def set_camera_background(camera_obj, image) -> None:
    cam = camera_obj.data
    cam.show_background_images = True
    bg = cam.background_images[0] if len(cam.background_images) else cam.background_images.new()
    bg.image = image
    bg.alpha = 1.0
    bg.frame_method = (
        "FIT"  # the engine renders the centred square of the frame (cameras.engine_camera), not all of it stretched
    )


LABEL_PALETTE = "NFE Labels"


def label_palette() -> bpy.types.Palette:
    """The palette "NFE Labels": the 15 label colours as the values a mask's pixels hold (byte / 255). Blender
    paints a brush colour into a Non-Color image as it is, whether the colour is sRGB (Blender 4.x) or scene
    linear (5.0), so these values are the ones painted in both. Rewritten whenever they differ: a 4.x file opened
    in 5.0 has its palette colours converted to linear, which would paint other values, off the palette."""
    palette = bpy.data.palettes.get(LABEL_PALETTE) or bpy.data.palettes.new(LABEL_PALETTE)
    wanted = [[v / 255.0 for v in rgb] for rgb in PALETTE]
    held = [list(c.color) for c in palette.colors]
    if len(held) != len(wanted) or any(abs(a - b) > 1e-6 for h, w in zip(held, wanted) for a, b in zip(h, w)):
        palette.colors.clear()
        for rgb in wanted:
            palette.colors.new().color = rgb
    return palette


def label_brush(brush: bpy.types.Brush) -> None:
    """Hard edges, so that every pixel a stroke touches becomes the chosen label colour and none a blend of two
    (blends are off the palette, or nearer a third label): constant falloff (`curve_preset` before Blender 5.0,
    `curve_distance_falloff_preset` since) and no anti-aliasing, which Blender's default paint brush has on."""
    falloff = "curve_distance_falloff_preset" if hasattr(brush, "curve_distance_falloff_preset") else "curve_preset"
    setattr(brush, falloff, "CONSTANT")
    brush.use_paint_antialiasing = False


def import_head(
    glb_path: str, labels_path: str | None, name: str, replace: bpy.types.Object | None = None
) -> bpy.types.Object:
    """Import a GLB head (glTF's axis map: engine y-up -> Blender z-up), scale it to metres, smooth it,
    add vertex groups per label (matched by position to the engine's per-vertex labels; none where
    `labels_path` is None: a density-only mesh) and put it in place of `replace` (same name and transform)
    if given."""
    before = set(bpy.data.objects)
    bpy.ops.import_scene.gltf(filepath=glb_path)
    new = [o for o in bpy.data.objects if o not in before and o.type == "MESH"]
    empties = [o for o in bpy.data.objects if o not in before and o.type != "MESH"]
    if not new:
        raise RuntimeError(f"{glb_path} held no mesh")
    obj = new[0]
    obj.parent = None
    for o in empties:
        bpy.data.objects.remove(o)
    mesh = obj.data
    mesh.transform(Matrix.Scale(METRES_PER_UNIT, 4) @ obj.matrix_world)
    obj.matrix_world = Matrix.Identity(4)
    for poly in mesh.polygons:
        poly.use_smooth = True
    if labels_path:
        _vertex_groups(obj, labels_path)
    if replace is not None:
        matrix = replace.matrix_world.copy()
        old_name = replace.name
        old_mesh = replace.data
        bpy.data.objects.remove(replace)
        if old_mesh.users == 0:
            bpy.data.meshes.remove(old_mesh)
        obj.matrix_world = matrix
        name = old_name
    obj.name = name
    mesh.name = name
    return obj


def _vertex_groups(obj, labels_path: str) -> None:
    from mathutils.kdtree import KDTree

    data = np.load(labels_path)
    labels = data["labels"].astype(np.int64)
    pts = engine_to_blender_points(data["vertices"])
    tree = KDTree(len(pts))
    for i, p in enumerate(pts):
        tree.insert(p, i)
    tree.balance()
    groups = {}
    for v in obj.data.vertices:
        _, index, _ = tree.find(v.co)
        label = int(labels[index])
        if label not in groups:
            groups[label] = (
                obj.vertex_groups.get(LABEL_NAMES[label]) or obj.vertex_groups.new(name=LABEL_NAMES[label]),
                [],
            )
        groups[label][1].append(v.index)
    for group, members in groups.values():
        group.add(members, 1.0, "REPLACE")
