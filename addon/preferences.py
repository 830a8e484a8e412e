"""Add-on preferences: which Python runs the engine, the model, the device; and the engine installer."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tomllib

import bpy
from bpy.props import EnumProperty, StringProperty

from .client import EngineError


def venv_python(folder: str) -> str:
    return (
        os.path.join(folder, "Scripts", "python.exe")
        if sys.platform == "win32"
        else os.path.join(folder, "bin", "python")
    )


def find_engine_python() -> str:
    """The engine's Python, found automatically: $NFE_PYTHON, the environment Install engine made in
    the extension's user folder, then the project's .venv when $NFE_ENGINE_DIR names a checkout."""
    candidates = [os.environ.get("NFE_PYTHON", "")]
    try:
        candidates.append(venv_python(bpy.utils.extension_path_user(__package__, path="engine-venv", create=False)))
    except (ValueError, KeyError):
        pass
    if os.environ.get("NFE_ENGINE_DIR"):
        candidates.append(venv_python(os.path.join(os.environ["NFE_ENGINE_DIR"], ".venv")))
    for c in candidates:
        if c and os.path.exists(c):
            return c
    return ""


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
        description="Folder of the NeRFFaceEditing project (pyproject.toml) for Install engine",
    )

    def draw(self, context):
        col = self.layout.column()
        col.prop(self, "python")
        col.label(text=f"Using: {self.resolved_python() or 'no engine found'}")
        col.prop(self, "model")
        col.prop(self, "device")
        col.prop(self, "engine_source")
        col.operator("nfe.install_engine")

    def resolved_python(self) -> str:
        return bpy.path.abspath(self.python) if self.python else find_engine_python()


def prefs() -> NFE_Preferences:
    return bpy.context.preferences.addons[__package__].preferences


def install_commands(source: str, venv: str) -> list[list[str]]:
    """The steps Install engine runs: a virtual environment, torch (the pinned CPU wheel spec), the engine,
    the packages the project installs without their declared dependencies (its pyproject's
    [tool.nfe] no_deps, as scripts/setup_env.sh does), the LPIPS weights."""
    path = os.path.join(source, "pyproject.toml")
    try:
        with open(path, "rb") as f:
            project = tomllib.load(f)
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise EngineError(f"cannot read the engine source's {path}: {exc}") from None
    no_deps = project.get("tool", {}).get("nfe", {}).get("no_deps", [])
    torch_spec = [
        d for d in project.get("project", {}).get("dependencies", []) if d.replace(" ", "").startswith("torch==")
    ]
    if not torch_spec:
        raise EngineError(f"the engine source's {path} pins no torch version (expected a 'torch==...' dependency)")
    python = venv_python(venv)
    base = shutil.which("python3.11") or shutil.which("python3") or sys.executable
    steps = [
        [base, "-m", "venv", venv],
        [python, "-m", "pip", "install", "--upgrade", "pip"],
        [python, "-m", "pip", "install", torch_spec[0]],
        [python, "-m", "pip", "install", source],
    ]
    if no_deps:
        steps.append([python, "-m", "pip", "install", "--no-deps", *no_deps])
    return [*steps, [python, "-m", "nfe_engine", "weights", "fetch"]]


def run_install_step(cmd: list[str], log_path: str) -> subprocess.Popen:
    """Start one install step with its output going to `log_path` (a pipe nobody reads until the step
    ends would fill, and pip would wait on it for ever); `install_log_tail` reads it back."""
    with open(log_path, "w") as log:
        return subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, text=True)


def install_log_tail(log_path: str, chars: int = 300) -> str:
    try:
        with open(log_path, errors="replace") as f:
            return f.read()[-chars:].strip()
    except OSError:
        return ""
