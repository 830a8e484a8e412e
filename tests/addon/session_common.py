"""What the headless Blender sessions share (imported by them inside Blender's Python, beside them)."""

import sys

import bpy

PKG = "bl_ext.user_default.nerf_face_editing"


def install(zip_path: str, model: str, empty: bool = True) -> str:
    """Blender's factory settings (`empty`: no startup scene), the extension installed from its zip, its
    engine set to this Python and `model`. -> the add-on's package name."""
    bpy.ops.wm.read_factory_settings(use_empty=empty)
    bpy.ops.extensions.package_install_files(filepath=zip_path, repo="user_default", enable_on_install=True)
    prefs = bpy.context.preferences.addons[PKG].preferences
    prefs.python = sys.executable
    prefs.model = model
    return PKG


def front_camera(scene) -> None:
    """A 64² scene camera where the engine's frontal camera is: (0, 0.2, 2.7) in engine units."""
    scene.render.resolution_x = scene.render.resolution_y = 64
    cam_data = bpy.data.cameras.new("Cam")
    cam_data.lens = 4.2647 * cam_data.sensor_width  # the engine's frontal focal
    cam = bpy.data.objects.new("Cam", cam_data)
    scene.collection.objects.link(cam)
    scene.camera = cam
    cam.location = (0.0, -2.7 * 0.45, 0.2 * 0.45)  # engine (0, 0.2, 2.7) -> Blender metres
    cam.rotation_euler = (1.5707963, 0.0, 0.0)


class Layout:
    """Records what a panel draws (headless Blender draws no UI): the properties, the operators and the
    labels whose text starts with `labels` (the history line by default; "" for every label)."""

    def __init__(self, labels: str = "History"):
        self.drawn, self.labels = [], labels

    def __getattr__(self, name):
        def call(*args, **kwargs):
            if name in ("prop", "operator"):
                self.drawn.append(args[1] if name == "prop" else args[0])
            elif name == "label" and kwargs.get("text", "").startswith(self.labels):
                self.drawn.append(kwargs["text"])
            return self

        return call
