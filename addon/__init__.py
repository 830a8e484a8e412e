"""NeRFFaceEditing for Blender: generate 3D faces, edit them by painting label masks on camera views,
transfer appearance, and import them as textured, labelled meshes. The engine (PyTorch) runs in its
own process (`nfe worker`); this add-on never imports torch."""

from __future__ import annotations

import bpy
from bpy.app.handlers import persistent

from . import engine, operators, panels, preferences, properties, storage

_CLASSES = (*properties.CLASSES, preferences.NFE_Preferences, *operators.CLASSES, *panels.CLASSES)


@persistent
def _before_save(filepath, *_):
    moved = {}
    for scene in bpy.data.scenes:
        storage.adopt_unsaved_faces(scene, filepath if isinstance(filepath, str) else bpy.data.filepath, moved)
    storage.pack_images()


@persistent
def _after_load(*_):
    for scene in bpy.data.scenes:  # a file saved while a job ran: no job runs in this session
        if scene.library is None:  # a scene linked from another file is read-only
            properties.reset_job_state(scene)


def register():
    for cls in _CLASSES:
        bpy.utils.register_class(cls)
    properties.register_props()
    bpy.app.handlers.save_pre.append(_before_save)
    bpy.app.handlers.load_post.append(_after_load)


def unregister():
    engine.shutdown()
    if _before_save in bpy.app.handlers.save_pre:
        bpy.app.handlers.save_pre.remove(_before_save)
    if _after_load in bpy.app.handlers.load_post:
        bpy.app.handlers.load_post.remove(_after_load)
    properties.unregister_props()
    for cls in reversed(_CLASSES):
        bpy.utils.unregister_class(cls)
