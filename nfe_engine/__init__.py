"""NeRFFaceEditing engine: EG3D-style tri-plane faces with disentangled geometry and appearance.

`Engine`, `Face` and `Camera` are the public API. They load lazily, so that importing the
dependency-free helpers (`nfe_engine.labels`) does not import torch.
"""

from .conventions import ENGINE_VERSION

__version__ = ENGINE_VERSION  # one release number: pyproject.toml and the Blender extension read it there too

__all__ = ["Engine", "Face", "Camera", "NFEError"]


def __getattr__(name):
    if name == "Engine":
        from .engine import Engine

        return Engine
    if name == "Face":
        from .face import Face

        return Face
    if name == "Camera":
        from .camera import Camera

        return Camera
    if name == "NFEError":
        from .errors import NFEError

        return NFEError
    raise AttributeError(name)
