"""Building the scene from engine outputs: images, camera backgrounds, the imported head (a sculpt: one mesh from
the GLB; a template: Anny's quads, UVs, shape keys and parts from the engine's bundle) with its materials and
per-part vertex groups, and the paint palette of the 15 labels."""

from __future__ import annotations

import bpy
import numpy as np
from mathutils import Matrix

from .cameras import METRES_PER_UNIT, engine_to_blender_points
from .labels import LABEL_NAMES, PALETTE
from .storage import IMAGE_PREFIX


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


# custom properties on what an import makes: which topology a head object has, which part of the bundle an object
# is (the head's children it may replace or update), which texture a material shows
TOPOLOGY = "nfe_topology"
PART = "nfe_part"
TEXTURE = "nfe_texture"
TEXTURE_NODE = "NFE Texture"  # the image node of a template material


def blender_points(points) -> np.ndarray:
    """(N, 3) engine coordinates -> Blender object coordinates in metres, as a float32 array (the axis map and the
    metre scale every import uses; the GLB importer applies glTF's, the same, itself)."""
    return engine_to_blender_points(points).astype(np.float32)


def _smooth(mesh: bpy.types.Mesh) -> None:
    if hasattr(mesh, "shade_smooth"):  # Blender 4.1+
        mesh.shade_smooth()
    else:
        mesh.polygons.foreach_set("use_smooth", [True] * len(mesh.polygons))


def _remove_object(obj: bpy.types.Object) -> None:
    data = obj.data
    bpy.data.objects.remove(obj)
    if data is not None and data.users == 0 and isinstance(data, bpy.types.Mesh):
        bpy.data.meshes.remove(data)


def put_in_place(obj: bpy.types.Object, name: str, replace: bpy.types.Object | None = None) -> bpy.types.Object:
    """`obj` (and its mesh) named `name`; in place of `replace` where given: its name, world transform, parent and
    collections. The parts an import made under `replace` go with it; the user's own children of it stay, parented
    to `obj` where they were."""
    if replace is not None:
        matrix, old_name, parent = replace.matrix_world.copy(), replace.name, replace.parent
        collections = list(replace.users_collection)
        for coll in collections:
            if obj.name not in coll.objects:
                coll.objects.link(obj)
        for coll in list(obj.users_collection):
            if coll not in collections:
                coll.objects.unlink(obj)
        made = [c for c in replace.children_recursive if c.get(PART)]  # an import's parts: they go with it
        keep = [(c, c.matrix_world.copy()) for c in replace.children_recursive if c.parent in (replace, *made)]
        keep = [(c, world) for c, world in keep if not c.get(PART)]  # the user's: parented to `obj` where they are
        for child in made:
            _remove_object(child)
        _remove_object(replace)
        obj.parent = parent
        obj.matrix_world = matrix
        for child, world in keep:
            child.parent = obj
            child.matrix_world = world
        name = old_name
    obj.name = name
    obj.data.name = name
    return obj


def set_label_groups(obj: bpy.types.Object, labels) -> None:
    """A vertex group per label that occurs in `labels` (one per vertex of `obj`), named as the labels are, holding
    those vertices at weight 1; label groups already there are emptied first (a refresh), other groups kept."""
    labels = np.asarray(labels, dtype=np.int64)
    every = list(range(len(obj.data.vertices)))
    for group in obj.vertex_groups:
        if group.name in LABEL_NAMES:
            group.remove(every)
    for label in np.unique(labels).tolist():
        name = LABEL_NAMES[label]
        group = obj.vertex_groups.get(name) or obj.vertex_groups.new(name=name)
        group.add(np.flatnonzero(labels == label).tolist(), 1.0, "REPLACE")


def import_head(
    glb_path: str, labels_path: str | None, name: str, replace: bpy.types.Object | None = None
) -> bpy.types.Object:
    """Import a sculpt GLB head (glTF's axis map: engine y-up -> Blender z-up), scale it to metres, smooth it,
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
    mesh.transform(Matrix.Scale(METRES_PER_UNIT, 4) @ obj.matrix_world)  # glTF's axes are in it: the scale is left
    obj.matrix_world = Matrix.Identity(4)
    _smooth(mesh)
    if labels_path:
        data = np.load(labels_path)
        set_label_groups(obj, _nearest_labels(mesh, blender_points(data["vertices"]), data["labels"]))
    obj[TOPOLOGY] = "sculpt"
    return put_in_place(obj, name, replace)


def _nearest_labels(mesh, points: np.ndarray, labels) -> np.ndarray:
    """The label of the nearest of `points` to each vertex of `mesh` (the GLB splits vertices at UV seams)."""
    from mathutils.kdtree import KDTree

    tree = KDTree(len(points))
    for i, p in enumerate(points):
        tree.insert(p, i)
    tree.balance()
    labels = np.asarray(labels, dtype=np.int64)
    return np.array([labels[tree.find(v.co)[1]] for v in mesh.vertices], dtype=np.int64)


# --- template heads: built from the engine's bundle (`<stem>_template.npz`) with bpy.data, quads kept -------------


class TemplatePart:
    """One part of a template bundle in Blender's frame: vertices (V, 3) and shape keys (name -> (V, 3)) in metres,
    faces (F, k), corner UVs (F, k, 2), labels (V,), the texture's name."""

    def __init__(self, data, i: int):
        self.name = str(data["part_names"][i])
        self.vertices = blender_points(data[f"part{i}_vertices"])
        self.faces = np.asarray(data[f"part{i}_faces"], dtype=np.int64)
        self.uvs = np.asarray(data[f"part{i}_uvs"], dtype=np.float32)
        self.texture = str(data[f"part{i}_texture"])
        self.labels = np.asarray(data[f"part{i}_labels"]) if f"part{i}_labels" in data.files else None
        names = [str(n) for n in data[f"part{i}_shape_key_names"]] if f"part{i}_shape_key_names" in data.files else []
        keys = data[f"part{i}_shape_keys"] if names else ()
        self.shape_keys = {n: blender_points(k) for n, k in zip(names, keys)}


def read_bundle(path: str) -> tuple[list[TemplatePart], dict[str, str]]:
    """The parts of a template bundle (the head first) and its textures' files (name -> path)."""
    import os

    with np.load(path) as data:
        version = int(data["version"])
        if version != 1:
            raise RuntimeError(
                f"{os.path.basename(path)} is a template bundle of version {version}; this add-on reads 1"
            )
        parts = [TemplatePart(data, i) for i in range(len(data["part_names"]))]
        folder = os.path.dirname(path)
        textures = {str(n): os.path.join(folder, str(f)) for n, f in zip(data["texture_names"], data["texture_files"])}
    return parts, textures


def _set_coords(collection, points: np.ndarray) -> None:
    collection.foreach_set("co", np.ascontiguousarray(points, dtype=np.float32).reshape(-1))


def _coords(collection) -> np.ndarray:
    out = np.empty(len(collection) * 3, dtype=np.float32)
    collection.foreach_get("co", out)
    return out.reshape(-1, 3)


def _part_mesh(part: TemplatePart, name: str) -> bpy.types.Mesh:
    """A mesh of `part`: its quads or triangles as they are, one UV layer, smooth shading."""
    mesh = bpy.data.meshes.new(name)
    mesh.from_pydata(part.vertices.tolist(), [], part.faces.tolist())
    uv = mesh.uv_layers.new(name="UVMap")
    uv.data.foreach_set("uv", np.ascontiguousarray(part.uvs, dtype=np.float32).reshape(-1))
    _smooth(mesh)
    mesh.update()
    return mesh


def _same_topology(mesh: bpy.types.Mesh, part: TemplatePart) -> bool:
    if len(mesh.vertices) != len(part.vertices) or len(mesh.polygons) != len(part.faces):
        return False
    if len(mesh.loops) != part.faces.size:
        return False
    index = np.empty(len(mesh.loops), dtype=np.int64)
    mesh.loops.foreach_get("vertex_index", index)
    return bool(np.array_equal(index, part.faces.reshape(-1)))


def _set_shape_keys(obj: bpy.types.Object, part: TemplatePart, old_basis: np.ndarray | None) -> None:
    """The Basis and the engine's keys of `obj` at `part`'s positions; every other key (the user's) re-based on the
    new Basis (new basis + (key - old basis)); the keys' values, ranges, mutes and drivers stay as they are. A key
    the engine has and `obj` lacks is added."""
    if not part.shape_keys and obj.data.shape_keys is None:
        return
    if obj.data.shape_keys is None:
        obj.shape_key_add(name="Basis", from_mix=False)
        old_basis = None
    key = obj.data.shape_keys
    basis = key.reference_key
    if old_basis is None or len(old_basis) != len(part.vertices):
        old_basis = part.vertices  # no old positions to re-base from: the user's keys keep their own
    for block in key.key_blocks:
        if block == basis:
            _set_coords(block.data, part.vertices)
        elif block.name in part.shape_keys:
            _set_coords(block.data, part.shape_keys[block.name])
        elif len(block.data) == len(part.vertices):
            _set_coords(block.data, part.vertices + (_coords(block.data) - old_basis))
    for name, points in part.shape_keys.items():
        if key.key_blocks.get(name) is None:
            block = obj.shape_key_add(name=name, from_mix=False)
            block.value = 0.0  # the neutral face (Blender 5.0 adds a key at 1)
            _set_coords(block.data, points)


def _material(name: str, texture: str, image: bpy.types.Image) -> bpy.types.Material:
    """A Principled BSDF material whose base colour is `image` (the node "NFE Texture")."""
    mat = bpy.data.materials.new(name)
    if mat.node_tree is None:  # Blender 4.x (5.0 gives every material its nodes)
        mat.use_nodes = True
    nodes = mat.node_tree.nodes
    bsdf = next(n for n in nodes if n.bl_idname == "ShaderNodeBsdfPrincipled")
    bsdf.inputs["Roughness"].default_value = 0.6
    tex = nodes.new("ShaderNodeTexImage")
    tex.name = tex.label = TEXTURE_NODE
    tex.image = image
    tex.location = (bsdf.location.x - 320, bsdf.location.y)
    mat.node_tree.links.new(tex.outputs["Color"], bsdf.inputs["Base Color"])
    mat[TEXTURE] = texture
    return mat


def _load_image(path: str, name: str) -> bpy.types.Image:
    image = bpy.data.images.load(path, check_existing=False)
    image.name = name
    image.pack()
    return image


def _template_object(part: TemplatePart, name: str, material: bpy.types.Material, collection) -> bpy.types.Object:
    obj = bpy.data.objects.new(name, _part_mesh(part, name))
    collection.objects.link(obj)
    obj.data.materials.append(material)
    _set_shape_keys(obj, part, None)
    if part.labels is not None:
        set_label_groups(obj, part.labels)
    obj[PART] = part.name
    return obj


def import_template(bundle_path: str, name: str, replace: bpy.types.Object | None = None) -> bpy.types.Object:
    """A template head from the engine's bundle: the head object `name` (Anny's quads, one UV layer, a Basis and
    the 52 ARKit shape keys, a vertex group per label, smooth, a Principled BSDF material with the template
    texture) and, parented to it, an object per other part (the eyes; hair, cloth and accessories with the sculpt
    texture), all in metres in Blender's axes. A `replace` that is a template head is updated in place
    (`update_template`); any other takes the new head's place, as a sculpt re-import does."""
    parts, textures = read_bundle(bundle_path)
    if replace is not None and replace.get(TOPOLOGY) == "template":
        update_template(replace, parts, textures)
        return replace
    collection = replace.users_collection[0] if replace is not None and replace.users_collection else None
    collection = collection or bpy.context.collection or bpy.context.scene.collection
    materials = {
        t: _material(f"{name} {t}", t, _load_image(path, f"{IMAGE_PREFIX}{name} {t}")) for t, path in textures.items()
    }
    head = _template_object(parts[0], name, materials[parts[0].texture], collection)
    head[TOPOLOGY] = "template"
    for part in parts[1:]:
        child = _template_object(part, f"{name} {part.name}", materials[part.texture], collection)
        child.parent = head  # the head is at the origin yet: the child's world transform is its own
    return put_in_place(head, name, replace)


def template_parts(head: bpy.types.Object) -> dict[str, bpy.types.Object]:
    """The objects of a template head by part name: the head, and its children (any depth) an import made."""
    found = {"head": head}
    for child in head.children_recursive:
        if child.get(PART) and child.get(PART) not in found:
            found[child[PART]] = child
    return found


def update_template(head: bpy.types.Object, parts: list[TemplatePart], textures: dict[str, str]) -> None:
    """The objects of template head `head` at a new fit, in place: the same objects (names, transforms, parents,
    modifiers, materials); vertex positions of the Basis and the engine's shape keys replaced, the user's keys
    re-based, key values kept; label vertex groups refreshed; textures replaced. A part's mesh whose topology
    changed (a covering part is a new marching-cubes piece) is a new mesh on the same object, with its materials;
    a part the face gained is a new child of the head, one it lost is removed."""
    objects = template_parts(head)
    name = head.name
    materials = _template_materials(objects.values())
    images = {t: _load_image(path, f"{IMAGE_PREFIX}{name} {t}") for t, path in textures.items()}
    collection = head.users_collection[0] if head.users_collection else bpy.context.scene.collection
    wanted = {p.name for p in parts}
    for part in parts:
        obj = objects.get(part.name)
        if obj is None:
            if part.texture not in materials:
                materials[part.texture] = [_material(f"{name} {part.texture}", part.texture, images[part.texture])]
            child = _template_object(part, f"{name} {part.name}", materials[part.texture][0], collection)
            child.parent = head
            child.matrix_parent_inverse = Matrix.Identity(4)
            continue
        _update_part(obj, part)
    for part_name, obj in objects.items():
        if part_name not in wanted and obj != head:
            for child in list(obj.children):
                if not child.get(PART):
                    world = child.matrix_world.copy()
                    child.parent = head
                    child.matrix_world = world
            _remove_object(obj)
    for texture, mats in materials.items():
        if texture in images:
            for mat in mats:
                node = mat.node_tree.nodes.get(TEXTURE_NODE) if mat.node_tree else None
                if node is None:
                    continue
                old = node.image
                node.image = images[texture]
                if old is not None and old != images[texture] and not old.users:
                    bpy.data.images.remove(old)
    for texture, image in images.items():
        image.name = f"{IMAGE_PREFIX}{name} {texture}"  # the name the old one held
        if not image.users:
            bpy.data.images.remove(image)


def _template_materials(objects) -> dict[str, list[bpy.types.Material]]:
    """The template materials (those with a texture node the import made) on `objects`, by texture name."""
    found: dict[str, list[bpy.types.Material]] = {}
    for obj in objects:
        for mat in obj.data.materials if obj.data is not None else ():
            if mat is not None and mat.get(TEXTURE) and mat not in found.get(mat[TEXTURE], []):
                found.setdefault(mat[TEXTURE], []).append(mat)
    return found


def _update_part(obj: bpy.types.Object, part: TemplatePart) -> None:
    mesh = obj.data
    key = mesh.shape_keys
    old_basis = _coords(key.reference_key.data) if key is not None else _coords(mesh.vertices)
    if _same_topology(mesh, part):
        _set_coords(mesh.vertices, part.vertices)
        if mesh.uv_layers:
            mesh.uv_layers[0].data.foreach_set("uv", np.ascontiguousarray(part.uvs, dtype=np.float32).reshape(-1))
        _set_shape_keys(obj, part, old_basis)
        mesh.update()
    else:  # a new mesh on the same object: its materials, and the user's shape keys where the vertices match
        user_keys = []
        if key is not None:
            for block in key.key_blocks:
                if block != key.reference_key and block.name not in part.shape_keys:
                    user_keys.append((block.name, _coords(block.data), block.value, block.slider_min, block.slider_max))
        mesh_name = mesh.name
        new = _part_mesh(part, mesh_name)
        for mat in mesh.materials:
            new.materials.append(mat)
        obj.data = new
        if not mesh.users:
            bpy.data.meshes.remove(mesh)
        new.name = mesh_name
        _set_shape_keys(obj, part, None)
        if user_keys and len(old_basis) == len(part.vertices):
            if obj.data.shape_keys is None:
                obj.shape_key_add(name="Basis", from_mix=False)
            for key_name, co, value, lo, hi in user_keys:
                block = obj.shape_key_add(name=key_name, from_mix=False)
                _set_coords(block.data, part.vertices + (co - old_basis))
                block.slider_min, block.slider_max, block.value = lo, hi, value
    if part.labels is not None:
        set_label_groups(obj, part.labels)
