"""Where the add-on keeps files: never in its own folder. Face files live beside the saved .blend
(`<name>_faces/`), or in the extension's user folder while the .blend is unsaved."""

from __future__ import annotations

import filecmp
import os
import re
import shutil

import bpy

from .conventions import FACE_SUFFIX, TUNING_SUFFIX

IMAGE_PREFIX = "NFE "  # the names of the image datablocks the add-on makes (pack_images keeps them in the .blend)


def user_dir(*parts: str) -> str:
    path = os.path.join(bpy.utils.extension_path_user(__package__, path="", create=True), *parts)
    os.makedirs(path, exist_ok=True)
    return path


def engine_venv() -> str:
    """Where Install Engine makes the engine's Python environment (not created here: its absence means none)."""
    return os.path.join(bpy.utils.extension_path_user(__package__, path="", create=True), "engine-venv")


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
    """base + ".nfe", or base_2.nfe, base_3.nfe, ...: the first path no file (nor its thumbnail or tuning) has."""
    path, n = base + FACE_SUFFIX, 2
    while any(os.path.exists(p) for p in (path, path[: -len(FACE_SUFFIX)] + "_thumb.png", path + TUNING_SUFFIX)):
        path, n = f"{base}_{n}{FACE_SUFFIX}", n + 1
    return path


def _same_face_file(a: str, b: str) -> bool:
    """Whether face file b is a copy of a (with the same tuning file, or none beside either)."""
    if not filecmp.cmp(a, b, shallow=False):
        return False
    ta, tb = a + TUNING_SUFFIX, b + TUNING_SUFFIX
    return os.path.exists(ta) == os.path.exists(tb) and (not os.path.exists(ta) or filecmp.cmp(ta, tb, shallow=False))


def adopt_unsaved_faces(scene, blend_path: str, moved: dict[str, str]) -> list[tuple[int, str]]:
    """Before a save to `blend_path`, copy face files kept elsewhere (the user folder, or beside the
    .blend's old name) into the folder beside it, so the .blend and its faces travel together. A file
    already there is used where it holds the same face (saved there before), and otherwise keeps its
    bytes (another project's): the copy takes a name of its own. `moved` (old path -> copy) is shared by
    the scenes of one save, so a face file two scenes hold is copied once. Returns (face index, old path)
    of each face it moved, for a Save Copy to put back."""
    if not blend_path:
        return []
    target = faces_dir(blend_path)
    changed = []
    for i, item in enumerate(scene.nfe_faces):
        if not item.path or not os.path.exists(item.path):
            continue
        source = os.path.abspath(item.path)
        if os.path.dirname(source) == os.path.abspath(target):
            continue
        if source not in moved:
            same = os.path.join(target, os.path.basename(source))
            if os.path.exists(same) and _same_face_file(source, same):
                moved[source] = same
            else:
                dest = _unused(os.path.join(target, os.path.splitext(os.path.basename(source))[0]))
                # an inverted photo's generator tuning travels with it (the face file names it
                # <face file>.tuning.safetensors)
                if os.path.exists(source + TUNING_SUFFIX):
                    shutil.copy2(source + TUNING_SUFFIX, dest + TUNING_SUFFIX)
                shutil.copy2(source, dest)
                moved[source] = dest
        changed.append((i, item.path))
        item.path = moved[source]
    return changed


def pack_images() -> None:
    """Before a save: the add-on's images (thumbnails, previews, painted masks) travel inside the .blend. A
    painted mask's strokes live only in memory until then, and the jobs' files stay in the old folder."""
    for image in bpy.data.images:
        if (
            image.name.startswith(IMAGE_PREFIX)
            and image.users
            and image.library is None
            and image.source == "FILE"
            and (image.packed_file is None or image.is_dirty)
        ):
            try:
                image.pack()
            except RuntimeError:  # its file is gone and it holds no pixels: nothing to keep
                pass
