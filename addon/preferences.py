"""Add-on preferences: which Python runs the engine, the model, the device; and, for developers, a checkout
to install the engine from instead of the one the extension carries."""

from __future__ import annotations

import os

import bpy
from bpy.props import EnumProperty, StringProperty

from . import installer, storage


def managed_python() -> str:
    """The Python of the environment Install Engine made, once an install into it finished ("" before)."""
    venv = storage.engine_venv()
    return installer.venv_python(venv) if installer.installed(venv) else ""


def find_engine_python() -> str:
    """The engine's Python, found automatically: $NFE_PYTHON, the environment Install Engine made in the
    extension's user folder, then the project's .venv when $NFE_ENGINE_DIR names a checkout."""
    candidates = [os.environ.get("NFE_PYTHON", ""), managed_python()]
    if os.environ.get("NFE_ENGINE_DIR"):
        candidates.append(installer.venv_python(os.path.join(os.environ["NFE_ENGINE_DIR"], ".venv")))
    return next((c for c in candidates if c and os.path.exists(c)), "")


class NFE_Preferences(bpy.types.AddonPreferences):
    bl_idname = __package__

    python: StringProperty(
        name="Engine Python",
        subtype="FILE_PATH",
        description="Python of the environment where nfe_engine is installed (empty: found automatically)",
    )
    model: StringProperty(
        name="Model", default="default", description="default, or a model file (.safetensors / EG3D .pkl)"
    )
    device: EnumProperty(name="Device", items=[("cpu", "CPU", ""), ("cuda", "CUDA GPU", "")], default="cpu")
    engine_source: StringProperty(
        name="Engine source",
        subtype="DIR_PATH",
        description="Developers: a checkout of the project (pyproject.toml) for Install Engine to install from "
        "instead of the engine this extension carries; empty: the carried one",
    )

    def draw(self, context):
        col = self.layout.column()
        col.prop(self, "python")
        col.label(text=f"Using: {self.resolved_python() or 'no engine found'}")
        col.prop(self, "model")
        col.prop(self, "device")
        col.operator("nfe.install_engine")
        col.separator()
        col.label(text="Advanced")
        col.prop(self, "engine_source")

    def resolved_python(self) -> str:
        return bpy.path.abspath(self.python) if self.python else find_engine_python()


def prefs() -> NFE_Preferences:
    return bpy.context.preferences.addons[__package__].preferences
