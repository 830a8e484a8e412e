"""Names and numbers the engine and the Blender add-on must agree on, in one dependency-free module.

`make addon` copies this file into the extension (as it copies `labels.py`): the add-on never imports
the engine, so this is how it learns the face file's names, the orbit camera, the engine's version and the worker
protocol.
"""

FACE_SUFFIX = ".nfe"  # a face file
TUNING_SUFFIX = ".tuning.safetensors"  # a face's pivotal tuning: its face file's name + this, beside it

# EG3D's FFHQ camera: focal length over image size, orbit radius, the point it looks at (engine units)
FFHQ_FOCAL = 4.2647
FRONTAL_RADIUS = 2.7
FRONTAL_PIVOT = (0.0, 0.0, 0.2)

# The engine's release; the extension of the same release carries its wheel and refuses an engine of another
# (pyproject.toml reads it from here, `make addon` checks blender_manifest.toml's version against it)
ENGINE_VERSION = "0.1.0"
WORKER_PROTOCOL = 3  # `nfe worker`'s request/event format; the add-on's client speaks this one


def tuning_file_name(face_file_name: str) -> str:
    """The file name of a face's tuning, beside it: `face.nfe` -> `face.nfe.tuning.safetensors`."""
    return face_file_name + TUNING_SUFFIX
