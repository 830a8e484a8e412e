"""NeRFFaceEditing for Blender: generate 3D faces, edit them by painting label masks on camera views,
transfer appearance, and import them as textured, labelled meshes. The engine (PyTorch) runs in its
own process (`nfe worker`); this add-on never imports torch."""

from __future__ import annotations

import os

import bpy
from bpy.app.handlers import persistent

from . import engine, operators, panels, preferences, properties, scene_build, storage

_CLASSES = (*properties.CLASSES, preferences.NFE_Preferences, *operators.CLASSES, *panels.CLASSES)


_moved_by_save: list[tuple[str, int, str]] = []  # (scene, face index, path before) of the save under way


@persistent
def _before_save(filepath, *_):
    path = filepath if isinstance(filepath, str) and filepath else bpy.data.filepath
    moved = {}
    _moved_by_save.clear()
    for scene in bpy.data.scenes:
        if scene.library is None:  # a linked scene is the other file's: its faces are saved there
            _moved_by_save.extend((scene.name, i, old) for i, old in storage.adopt_unsaved_faces(scene, path, moved))
    storage.pack_images()


def _put_back() -> None:
    for scene_name, i, old in _moved_by_save:
        scene = bpy.data.scenes.get(scene_name)
        if scene is not None and i < len(scene.nfe_faces):
            scene.nfe_faces[i].path = old
    _moved_by_save.clear()


@persistent
def _after_save(filepath, *_):
    """A Save Copy wrote another file (the open one keeps its name, or stays unsaved): the copy took its faces'
    files along, the open file's faces stay where they were."""
    opened = os.path.abspath(bpy.data.filepath) if bpy.data.filepath else ""
    if isinstance(filepath, str) and filepath and os.path.abspath(filepath) != opened:
        _put_back()
    _moved_by_save.clear()


@persistent
def _after_failed_save(*_):
    """No file was written: the faces stay where they were."""
    _put_back()


_SAVE_HANDLERS = (("save_pre", _before_save), ("save_post", _after_save), ("save_post_fail", _after_failed_save))


@persistent
def _after_load(*_):
    for scene in bpy.data.scenes:  # a file saved while a job ran: no job runs in this session
        if scene.library is None:  # a scene linked from another file is read-only
            properties.reset_job_state(scene)
    palette = bpy.data.palettes.get(scene_build.LABEL_PALETTE)
    if palette is not None and palette.library is None:  # Blender 5.0 converts a 4.x file's palette to linear
        scene_build.label_palette()


def register():
    for cls in _CLASSES:
        bpy.utils.register_class(cls)
    properties.register_props()
    for name, handler in _SAVE_HANDLERS:
        if hasattr(bpy.app.handlers, name):
            getattr(bpy.app.handlers, name).append(handler)
    bpy.app.handlers.load_post.append(_after_load)


def unregister():
    engine.shutdown()
    for name, handler in _SAVE_HANDLERS:
        if handler in getattr(bpy.app.handlers, name, ()):
            getattr(bpy.app.handlers, name).remove(handler)
    if _after_load in bpy.app.handlers.load_post:
        bpy.app.handlers.load_post.remove(_after_load)
    properties.unregister_props()
    for cls in reversed(_CLASSES):
        bpy.utils.unregister_class(cls)
