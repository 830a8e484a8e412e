"""Where the add-on keeps files: never in its own folder. Face files live beside the saved .blend
(`<name>_faces/`), or in the extension's user folder while the .blend is unsaved."""

from __future__ import annotations

import os
import re
import shutil

import bpy

TUNING_SUFFIX = ".tuning.safetensors"  # nfe_engine/face.py: a face's tuning file is its own file name + this
IMAGE_PREFIX = "NFE "  # the names of the image datablocks the add-on makes (pack_images keeps them in the .blend)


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


def adopt_unsaved_faces(scene, blend_path: str, moved: dict[str, str]) -> None:
    """Before a save to `blend_path`, copy face files kept elsewhere (the user folder, or beside the
    .blend's old name) into the folder beside it, so the .blend and its faces travel together. A file
    already there keeps its bytes (another project saved under that name before): the copy takes a
    name of its own. `moved` (old path -> copy) is shared by the scenes of one save, so a face file two
    scenes hold is copied once."""
    if not blend_path:
        return
    target = faces_dir(blend_path)
    for item in scene.nfe_faces:
        if not item.path or not os.path.exists(item.path):
            continue
        source = os.path.abspath(item.path)
        if os.path.dirname(source) == os.path.abspath(target):
            continue
        if source not in moved:
            dest = _unused(os.path.join(target, os.path.splitext(os.path.basename(source))[0]))
            # an inverted photo's generator tuning travels with it (the face file names it <face file>.tuning.safetensors)
            if os.path.exists(source + TUNING_SUFFIX):
                shutil.copy2(source + TUNING_SUFFIX, dest + TUNING_SUFFIX)
            shutil.copy2(source, dest)
            moved[source] = dest
        item.path = moved[source]


def pack_images() -> None:
    """Before a save: the add-on's images (thumbnails, previews, painted masks) travel inside the .blend. A
    painted mask's strokes live only in memory until then, and the jobs' files stay in the old folder."""
    for image in bpy.data.images:
        if image.name.startswith(IMAGE_PREFIX) and image.source == "FILE" and (image.packed_file is None or image.is_dirty):
            try:
                image.pack()
            except RuntimeError:  # its file is gone and it holds no pixels: nothing to keep
                pass
