"""Scene data: the faces list (saved with the .blend) and the panel's settings."""

from __future__ import annotations

import bpy
from bpy.props import (
    BoolProperty,
    CollectionProperty,
    EnumProperty,
    FloatProperty,
    IntProperty,
    PointerProperty,
    StringProperty,
)


class NFE_FaceItem(bpy.types.PropertyGroup):
    name: StringProperty(name="Name")
    path: StringProperty(name="Face file", subtype="FILE_PATH")
    seed: IntProperty(name="Seed", default=-1)
    history: StringProperty(name="History", description="Operations that made this face (JSON)")
    thumbnail: PointerProperty(name="Thumbnail", type=bpy.types.Image)
    preview_image: PointerProperty(name="Preview", type=bpy.types.Image)
    mask_image: PointerProperty(name="Mask", type=bpy.types.Image)
    mask_camera: StringProperty(name="Mask camera", description="The engine camera the mask was rendered from (JSON)")
    mesh_object: PointerProperty(name="Mesh", type=bpy.types.Object)
    mesh_topology: StringProperty(
        name="Mesh topology",
        default="sculpt",
        description="The topology of its imported mesh (sculpt | template): what Apply Edit re-imports",
    )
    mesh_parts: BoolProperty(name="Mesh parts", default=True, description="Its template mesh has the covering parts")


class NFE_Settings(bpy.types.PropertyGroup):
    seed: IntProperty(name="Seed", default=0, min=0)
    truncation: FloatProperty(name="Truncation", default=0.7, min=0.0, max=1.0)
    preview_size: IntProperty(name="Preview size", default=256, min=32, max=2048)
    edit_steps: IntProperty(name="Edit steps", default=100, min=1, max=2000)
    donor_index: IntProperty(name="Appearance donor", default=0, min=0)
    mix: FloatProperty(name="Mix", default=1.0, min=0.0, max=1.0)
    mesh_topology: EnumProperty(
        name="Topology",
        items=(
            (
                "TEMPLATE",
                "Template",
                "Anny's head fitted to the face: quads, UVs, 52 ARKit shape keys, vertex groups per part, eyes as "
                "objects of their own",
            ),
            ("SCULPT", "Sculpt", "The face's own surface (marching cubes): triangles, no shape keys"),
        ),
        default="SCULPT",
    )
    mesh_parts: BoolProperty(
        name="Include hair, cloth, accessories",
        default=True,
        description="Template: the parts Anny's head does not model (hair, hat, glasses, cloth, jewellery) as objects "
        "of their own, pieces of the sculpt",
    )
    mesh_resolution: IntProperty(name="Resolution", default=256, min=32, max=1024)
    texture_size: IntProperty(name="Texture", default=2048, min=64, max=8192)
    mesh_auto_level: BoolProperty(
        name="Auto Level",
        default=True,
        description="The surface's level read off the face's renders (EG3D weights: 10, as EG3D's shape extraction); "
        "untick to give it as Level",
    )
    mesh_level: FloatProperty(
        name="Level",
        default=10.0,
        description="Raw density of the mesh's surface: lower grows the mesh, higher shrinks it (EG3D's models: 10)",
    )
    busy: BoolProperty(name="Busy", default=False)
    progress: FloatProperty(name="Progress", default=0.0, min=0.0, max=1.0, subtype="FACTOR")
    status: StringProperty(name="Status", default="")


class NFE_InstallState(bpy.types.PropertyGroup):
    """Install Engine's progress and its last failure, for the panel: the window manager's (never saved in a .blend),
    as the engine is the extension's, not a scene's."""

    busy: BoolProperty(name="Installing", default=False)
    progress: FloatProperty(name="Progress", default=0.0, min=0.0, max=1.0, subtype="FACTOR")
    status: StringProperty(name="Status", default="")
    error: StringProperty(name="Error", default="")


CLASSES = (NFE_FaceItem, NFE_Settings, NFE_InstallState)


def reset_job_state(scene) -> None:
    """No job runs: what a saved .blend (saved while one ran) or a restarted engine still says of one."""
    s = scene.nfe
    s.busy, s.progress, s.status = False, 0.0, ""
    for key in ("nfe_job", "nfe_cancel_requested"):
        scene.pop(key, None)


def register_props() -> None:
    bpy.types.Scene.nfe_faces = CollectionProperty(type=NFE_FaceItem)
    bpy.types.Scene.nfe_active = IntProperty(name="Active face", default=0)
    bpy.types.Scene.nfe = PointerProperty(type=NFE_Settings)
    bpy.types.WindowManager.nfe_install = PointerProperty(type=NFE_InstallState)


def unregister_props() -> None:
    del bpy.types.WindowManager.nfe_install
    del bpy.types.Scene.nfe
    del bpy.types.Scene.nfe_active
    del bpy.types.Scene.nfe_faces
