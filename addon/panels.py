"""The sidebar panel (3D viewport, tab "Face") and the faces list."""

from __future__ import annotations

import json

import bpy

from . import engine, installer, storage
from .client import EngineError
from .preferences import prefs


class NFE_UL_faces(bpy.types.UIList):
    def draw_item(self, context, layout, data, item, icon, active_data, active_prop, index):
        icon_value = item.thumbnail.preview.icon_id if item.thumbnail and item.thumbnail.preview else 0
        row = layout.row()
        icon = {"icon_value": icon_value} if icon_value else {"icon": "USER"}
        row.prop(item, "name", text="", emboss=False, **icon)  # double-click renames (files keep their names)
        if item.mesh_object:
            row.label(text="", icon="MESH_DATA")


class NFE_PT_face(bpy.types.Panel):
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "Face"
    bl_label = "NeRFFaceEditing"

    def draw(self, context):
        layout = self.layout
        if not draw_install(layout, context):
            return
        s = context.scene.nfe
        box = layout.box()
        box.label(text=f"Engine: {engine.status_text()}")
        p = prefs()  # the model and device the next operation runs with (a change restarts the engine then)
        box.prop(p, "model")
        box.prop(p, "device")
        row = box.row()
        row.operator("nfe.restart_engine", icon="FILE_REFRESH")
        if s.busy:
            box.prop(s, "progress", text=s.status or "working", slider=True)
            box.operator("nfe.cancel", icon="CANCEL")

        col = layout.column(align=True)
        col.label(text="Generate")
        row = col.row(align=True)
        row.prop(s, "seed")
        row.prop(s, "truncation")
        col.operator("nfe.generate", icon="ADD")

        row = layout.row()
        row.template_list("NFE_UL_faces", "", context.scene, "nfe_faces", context.scene, "nfe_active", rows=4)
        row.column(align=True).operator("nfe.remove_face", icon="REMOVE", text="")
        faces = context.scene.nfe_faces
        if 0 <= context.scene.nfe_active < len(faces):
            layout.label(text=f"History: {history_text(faces[context.scene.nfe_active].history)}")

        col = layout.column(align=True)
        col.label(text="View and edit (active camera)")
        col.operator("nfe.orbit_camera", icon="VIEW_CAMERA")  # yaw and pitch in the Adjust Last Operation panel
        col.prop(s, "preview_size")
        col.operator("nfe.preview", icon="RENDER_STILL")
        col.operator("nfe.paint_mask", icon="BRUSH_DATA")
        col.prop(s, "edit_steps")
        col.operator("nfe.apply_edit", icon="CHECKMARK")

        col = layout.column(align=True)
        col.label(text="Style")
        if len(context.scene.nfe_faces):
            col.prop(
                s,
                "donor_index",
                text=f"Donor: {context.scene.nfe_faces[min(s.donor_index, len(context.scene.nfe_faces) - 1)].name}",
            )
        col.prop(s, "mix")
        col.operator("nfe.style_transfer", icon="SHADING_TEXTURE")

        layout.operator("nfe.invert_photo", icon="IMAGE_DATA")

        col = layout.column(align=True)
        col.label(text="Mesh")
        col.row(align=True).prop(s, "mesh_topology", expand=True)
        parts = col.row(align=True)
        parts.active = s.mesh_topology == "TEMPLATE"
        parts.prop(s, "mesh_parts")
        row = col.row(align=True)
        row.prop(s, "mesh_resolution")
        row.prop(s, "texture_size")
        row = col.row(align=True)
        row.prop(s, "mesh_auto_level")
        level = row.row(align=True)
        level.active = not s.mesh_auto_level
        level.prop(s, "mesh_level")
        col.operator("nfe.import_mesh", icon="IMPORT")


def draw_install(layout, context) -> bool:
    """Install Engine's box, where there is no engine yet (the first run), while it installs, or where the engine
    failed to start (another release, a step that failed): what it downloads and where, its progress, the
    failure's own words. Returns whether an engine is there for the rest of the panel."""
    state = context.window_manager.nfe_install
    have = engine.found() and not state.busy
    problem = state.error or engine.start_error
    if have and not problem:
        return True
    box = layout.box()
    if state.busy:
        box.label(text="Installing the engine", icon="IMPORT")
        box.prop(state, "progress", text=state.status[:90] or "working", slider=True)
        box.label(text="ESC stops it; Install Engine resumes it")
        return False
    for i, line in enumerate(engine.wrapped(problem or "")):
        box.label(text=line, icon="ERROR" if i == 0 else "BLANK1")
    if not have:
        box.label(text="No engine yet: Install Engine sets it up, once", icon="INFO")
    for line in install_plan_text():
        box.label(text=line)
    row = box.row()
    row.scale_y = 1.5
    row.operator("nfe.install_engine", icon="IMPORT")
    return have


def install_plan_text() -> list[str]:
    """What Install Engine will do: its download (measured when the extension was built), where it goes, and
    where a second press resumes."""
    venv = storage.engine_venv()
    folder = bpy.path.abspath(prefs().engine_source) if prefs().engine_source else ""
    try:
        source = installer.checkout(folder) if folder else installer.bundled()
        steps = installer.plan(source, venv, engine.install_work_dir()) if installer.record(venv) else []
    except EngineError as exc:
        return engine.wrapped(str(exc))
    if folder:
        lines = [f"Installs the engine from the checkout {folder}"]
    else:
        details = [
            f"PyTorch and {source.download_packages - 1} other packages" if source.download_packages else "",
            f"measured for {source.measured_on}" if source.measured_on else "",
        ]
        lines = [f"Downloads about {installer.size_text(source.download_bytes)}"]
        if any(details):
            lines += engine.wrapped(f"({', '.join(d for d in details if d)})")
    lines += engine.wrapped(f"into {venv}")
    todo = installer.pending(steps, venv) if steps else []
    if steps and 0 < len(todo) < len(steps):
        lines.append(f"Resumes at step {len(steps) - len(todo) + 1} of {len(steps)}: {todo[0].title}")
    return lines


def history_text(history: str) -> str:
    """The operations that made a face, in a line: "generate 7 > edit hair > style"."""
    try:
        ops = json.loads(history or "[]")
    except ValueError:
        return "?"
    words = []
    for op in ops:
        name = op.get("op", "?")
        if name == "generate" and op.get("seed") is not None:
            name += f" {op['seed']}"
        elif name == "edit" and op.get("iou"):
            name += " " + "+".join(op["iou"])
        words.append(name)
    return " > ".join(words) or "none"


CLASSES = (NFE_UL_faces, NFE_PT_face)
