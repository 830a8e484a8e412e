"""Where the add-on keeps files: never in its own folder. Face files live beside the saved .blend
(`<name>_faces/`), or in the extension's user folder while the .blend is unsaved."""

from __future__ import annotations

import os
import re
import shutil

import bpy

TUNING_SUFFIX = ".tuning.safetensors"  # nfe_engine/face.py: a face's tuning file is its own file name + this


def user_dir(*parts: str) -> str:
    path = os.path.join(bpy.utils.extension_path_user(__package__, path="", create=True), *parts)
    os.makedirs(path, exist_ok=True)
    return path


def faces_dir(blend_path: str | None = None) -> str:
    blend_path = blend_path if blend_path is not None else bpy.data.filepath
    if blend_path:
        folder = os.path.splitext(blend_path)[0] + "_faces"
    else:
        folder = user_dir("unsaved_faces")
    os.makedirs(folder, exist_ok=True)
    return folder


def _safe(name: str, keep: str = "") -> str:
    return re.sub(rf"[^A-Za-z0-9_.{keep}-]", "_", name)


def job_dir(name: str) -> str:
    """A job's working files (renders, masks, meshes), with the project's faces: one .blend's jobs are not another's.
    `name` may carry a face file's name ("mask_Face_7@2": '@' is kept, so that it is not Face_7_2's)."""
    path = os.path.join(faces_dir(), "jobs", _safe(name, keep="@"))
    os.makedirs(path, exist_ok=True)
    return path


def face_path(name: str) -> str:
    """A new face file's path: named after the face, and a file of its own (another scene, or another
    unsaved session, may have a face of that name)."""
    return _unused(os.path.join(faces_dir(), _safe(name)))


def edit_path(face: str, n: int) -> str:
    """The file of the n-th operation on the face file `face` ("Face_7@3.nfe" beside "Face_7@2.nfe"), never one
    that exists (a scene copied with its faces, an undone edit: their files stay another face's)."""
    return _unused(f"{os.path.splitext(face)[0].rsplit('@', 1)[0]}@{n}")


def _unused(base: str) -> str:
    """base + ".nfe", or base_2.nfe, base_3.nfe, ...: the first path no file (nor its thumbnail) has."""
    path, n = base + ".nfe", 2
    while os.path.exists(path) or os.path.exists(path[:-4] + "_thumb.png"):
        path, n = f"{base}_{n}.nfe", n + 1
    return path


def adopt_unsaved_faces(scene, blend_path: str) -> None:
    """Before a save to `blend_path`, copy face files kept elsewhere (the user folder, or beside the
    .blend's old name) into the folder beside it, so the .blend and its faces travel together."""
    if not blend_path:
        return
    target = faces_dir(blend_path)
    for item in scene.nfe_faces:
        if item.path and os.path.exists(item.path) and os.path.dirname(os.path.abspath(item.path)) != os.path.abspath(target):
            dest = os.path.join(target, os.path.basename(item.path))
            # an inverted photo's generator tuning travels with it (the face file names it <face file>.tuning.safetensors)
            if os.path.exists(item.path + TUNING_SUFFIX):
                shutil.copy2(item.path + TUNING_SUFFIX, dest + TUNING_SUFFIX)
            shutil.copy2(item.path, dest)
            item.path = dest
        if item.thumbnail is not None and not item.thumbnail.packed_file:
            item.thumbnail.pack()  # thumbnails travel inside the .blend
