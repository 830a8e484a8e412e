"""The engine's operations, file in -> file out: what `nfe <command>` and `nfe worker` both run.

`engine` is an `Engine` or a function that loads one (called once the outputs are checked).

Each operation proves its output paths writable before any work (`formats.atomic.check_output`: names
within the filesystem's limits, a temporary file created and removed beside each), loads its inputs
(faces, masks, photos), calls the `Engine`, writes its outputs atomically (all or none) and returns one
`Result`: the paths
written under `outputs`, its figures, and warnings (the job was done, but the user should know). The
CLI and the worker only turn arguments into these calls and results into text or events.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .camera import Camera
from .conventions import FACE_SUFFIX, tuning_file_name
from .errors import Cancelled, NFEError
from .formats.atomic import atomic_group, check_output, folder_path
from .formats.image_io import (
    RENDER_SUFFIXES,
    read_image,
    read_label_mask,
    read_roi_mask,
    write_png,
    write_render,
)


@dataclass
class Result:
    outputs: dict[str, str]  # what was written: name -> path
    figures: dict = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)

    def to_json(self) -> dict:
        out = {"outputs": self.outputs, **self.figures}
        if self.warnings:
            out["warnings"] = self.warnings
        return out


class Job:
    """What a running operation tells its caller and asks it: progress, warnings, whether to stop.

    `progress(fraction, message)` may raise `errors.Cancelled` (the worker's does, once a cancel
    arrived); `cancelled()` is polled between optimisation steps."""

    def __init__(
        self,
        progress: Callable[[float, str], None] | None = None,
        cancelled: Callable[[], bool] | None = None,
        warn: Callable[[str], None] | None = None,
    ):
        self._progress, self._cancelled, self._warn = progress, cancelled, warn
        self.warnings: list[str] = []

    def progress(self, fraction: float, message: str) -> None:
        if self._progress:
            self._progress(fraction, message)

    def cancelled(self) -> bool:
        return bool(self._cancelled and self._cancelled())

    def stop_if_cancelled(self, stage: str) -> None:
        """A point between stages (reading, loading the model, the face) where a cancel stops the job, quietly
        otherwise: raises `errors.Cancelled` naming `stage`."""
        if self.cancelled():
            raise Cancelled(f"{stage}: cancelled; nothing was written")

    def warn(self, note: str) -> None:
        if note in self.warnings:  # the same file given twice is warned about once
            return
        self.warnings.append(note)
        if self._warn:
            self._warn(note)

    def result(self, outputs: dict, **figures) -> Result:
        return Result({k: str(v) for k, v in outputs.items()}, figures, list(self.warnings))


def _loaded(engine):
    """An operation's engine: `engine` itself, or what the loader `engine()` gives (called only once the
    outputs are known to be writable, so a refusal costs no model load)."""
    return engine() if callable(engine) else engine


def load_face(engine, path: str, job: Job):
    """The face file at `path`, checked against the engine's latent shape; a face made by another model
    of the same shapes is a warning of `job` (it renders, but not as it looked)."""
    from .face import Face

    if not isinstance(path, (str, Path)) or not str(path):
        raise NFEError(f"a face is a face file's path ({FACE_SUFFIX}), got {path!r:.100}")
    face = engine.check_face(Face.load(path), path)
    note = engine.foreign_face(face, path)
    if note:
        job.warn(note)
    return face


def check_face_output(out, what: str = "face", tuning: bool = True) -> Path:
    """A face file's output and, where the face may carry a pivotal tuning, the tuning file beside it."""
    path = check_output(out, (FACE_SUFFIX,), what)
    if tuning:
        check_output(path.with_name(tuning_file_name(path.name)), None, f"tuning of the {what}")
    return path


def orbit_camera(yaw: float = 0.0, pitch: float = 0.0, fov: float | None = None) -> Camera:
    """The orbit camera of a command's --yaw/--pitch (degrees) and optional true vertical --fov."""
    from .camera import FFHQ_FOCAL, focal_from_fov

    return Camera.orbit(yaw, pitch, focal=focal_from_fov(fov) if fov is not None else FFHQ_FOCAL)


def generate(
    engine,
    out: str,
    seed: int = 0,
    truncation: float = 0.7,
    thumbnail: str | None = None,
    thumbnail_size: int = 128,
    job: Job | None = None,
) -> Result:
    """The face of `seed` to `out` (.nfe), and its frontal render to `thumbnail` (.png) where given."""
    job = job or Job()
    check_face_output(out, tuning=False)
    if thumbnail:
        check_output(thumbnail, (".png",), "thumbnail")
    engine = _loaded(engine)
    face = engine.generate(seed=seed, truncation=truncation)
    outputs = {"face": out}
    with atomic_group() as claim:  # the face and its thumbnail: both or neither
        if thumbnail:
            write_png(
                claim(thumbnail), engine.render(face, Camera.frontal(), thumbnail_size, ("rgb",), jitter=False)["rgb"]
            )
            outputs["thumbnail"] = thumbnail
        face.save(out, claim)
    return job.result(outputs, model_id=engine.model_id, seed=seed, truncation=truncation, precision=engine.precision)


def _check_writable(outputs) -> None:
    from .engine import RENDER_OUTPUTS

    unwritable = [
        o for o in outputs if o in RENDER_OUTPUTS and o not in RENDER_SUFFIXES
    ]  # unknown ones: render says so
    if unwritable:
        raise NFEError(
            f"render: {', '.join(unwritable)} cannot be written to a file; "
            f"accepted outputs: {', '.join(RENDER_SUFFIXES)}"
        )


def render_files(folder: str | Path, outputs) -> dict[str, str]:
    """The file of each render output in `folder` (rgb.png, labels.png, depth.exr, ...)."""
    _check_writable(outputs)
    folder = folder_path(folder, "render's out_dir")
    return {name: str(folder / f"{name}{RENDER_SUFFIXES.get(name, '')}") for name in outputs}


def render(
    engine,
    face: str,
    camera: Camera,
    paths: dict[str, str],
    size: int | None = None,
    appearance: str | None = None,
    jitter: bool = True,
    seed: int = 0,
    job: Job | None = None,
) -> Result:
    """Render the face file `face` from `camera`; `paths` names a file for each output wanted
    ({"rgb": "a.png", "labels": "l.png", "depth": "d.exr", "rgb_raw": ...}); `appearance` renders
    with another face file's appearance (the CAM)."""
    job = job or Job()
    _check_writable(paths)
    for name, path in paths.items():
        if name in RENDER_SUFFIXES:
            check_output(path, (RENDER_SUFFIXES[name],))
    images = [Path(p).absolute() for name, p in paths.items() if name != "depth"]
    if len(set(images)) < len(images):
        raise NFEError("two outputs name the same file; give each image its own")
    engine = _loaded(engine)
    geometry = load_face(engine, face, job)
    donor = load_face(engine, appearance, job) if appearance else None
    out = engine.render(geometry, camera, size=size, outputs=list(paths), appearance=donor, jitter=jitter, seed=seed)
    return job.result(
        write_render(out, paths),
        model_id=engine.model_id,
        size=size or engine.cfg.image_resolution,
        precision=engine.precision,
    )


def edit(
    engine,
    face: str,
    mask: str,
    camera: Camera,
    out: str,
    roi: str | None = None,
    steps: int = 100,
    seed: int = 0,
    job: Job | None = None,
) -> Result:
    """Edit the face file `face` so that its label mask at `camera` is the palette-coloured `mask`
    (paper Sec. 3.4); `roi` (white = may change) limits the change. Writes the edited face to `out`."""
    from .editing.mask_edit import edit_warnings

    job = job or Job()
    check_face_output(out, "edited face")
    target = read_label_mask(mask)  # sizes checked before the model is loaded
    region = read_roi_mask(roi) if roi else None
    job.stop_if_cancelled("edit: reading the masks")  # each stage a point where a cancel stops the job
    engine = _loaded(engine)
    job.stop_if_cancelled("edit: loading the model")
    source = load_face(engine, face, job)

    def step(s, n, losses):
        job.progress(s / n, f"edit step {s}/{n} " + " ".join(f"{k} {v:.4f}" for k, v in losses.items()))

    edited = engine.edit(source, camera, target, region, steps=steps, seed=seed, progress=step, cancel=job.cancelled)
    edited.save(out)
    for note in edit_warnings(edited.history[-1]):
        job.warn(note)
    return job.result(
        {"face": out}, edit=edited.history[-1], mask_pixels=int(np.prod(target.shape)), precision=engine.precision
    )


def style(engine, face: str, appearance: str, out: str, mix: float = 1.0, job: Job | None = None) -> Result:
    """The face file `face` with the appearance of `appearance` (the CAM; `mix` 0..1 interpolates), to `out`;
    on a model without disentangled decoders it is done with a warning that the geometry changes too."""
    job = job or Job()
    check_face_output(out, "result")
    engine = _loaded(engine)
    styled = engine.style(load_face(engine, face, job), load_face(engine, appearance, job), mix)
    styled.save(out)
    note = engine.style_changes_geometry()
    if note:
        job.warn(note)
    return job.result({"face": out}, mix=mix)


def invert(
    engine,
    photo: str,
    out: str,
    yaw: float | None = None,
    pitch: float | None = None,
    aligned: str | None = None,
    framed: bool = False,
    job: Job | None = None,
    **steps,
) -> Result:
    """A photo file as a face file `out` (with its pivotal tuning beside it); `aligned` also writes the
    aligned crop. `steps`: w_steps, wplus_steps, tune_steps, patience (None: every step)."""
    job = job or Job()
    check_face_output(out)
    if aligned:
        check_output(aligned, (".png",), "aligned crop")
    image = read_image(photo, what="photo")
    job.stop_if_cancelled("invert: reading the photo")  # each stage a point where a cancel stops the job
    engine = _loaded(engine)
    job.stop_if_cancelled("invert: loading the model")

    def step(s, n, stage, losses):
        job.progress(s / n, f"invert: {stage} {s}/{n} " + " ".join(f"{k} {v:.4f}" for k, v in losses.items()))

    face, info = engine.invert(image, yaw, pitch, **steps, framed=framed, progress=step, cancel=job.cancelled)
    outputs = {"face": out}
    with atomic_group() as claim:  # the face, its tuning and the crop: all or none
        face.save(out, claim)
        if aligned:
            write_png(claim(aligned), info["aligned"])
            outputs["aligned"] = aligned
    if face.tuning:
        outputs["tuning"] = str(Path(out).with_name(tuning_file_name(Path(out).name)))
    return job.result(
        outputs,
        yaw=info["yaw"],
        pitch=info["pitch"],
        estimated_pose=info["estimated_pose"],
        losses=info["losses"],
        steps=info["steps"],
        precision=engine.precision,
    )


MESH_STAGES = ("density grid", "surface", "uv unwrap", "bake")
TEMPLATE_STAGES = ("fit", "sculpt", "bake")


def mesh(
    engine,
    face: str,
    out: str,
    resolution: int = 256,
    texture_size: int = 2048,
    job: Job | None = None,
    topology: str = "sculpt",
    parts: bool = True,
    expression: bool = False,
    **options,
) -> Result:
    """The face file's head as a mesh file `out` (.glb, .obj or .ply) with its companions; `options` as
    `mesh.extract.MeshConfig` (level, max_faces, uv_faces, scale). topology "template": Anny's head fitted to the
    face (`Engine.mesh`), written with its bundle and textures (`mesh.template_export`). A model without a
    geometry decoder gives a density-only sculpt, with a warning that it has no labels."""
    from .mesh.export import check_mesh_output, export
    from .mesh.template_export import check_template_output, export_template

    job = job or Job()
    template = topology == "template"
    (check_template_output if template else check_mesh_output)(out)
    engine = _loaded(engine)
    head = load_face(engine, face, job)
    stages = TEMPLATE_STAGES if template else MESH_STAGES
    built = engine.mesh(
        head,
        resolution,
        texture_size,
        topology=topology,
        parts=parts,
        expression=expression,
        **options,
        progress=lambda stage: job.progress(stages.index(stage) / len(stages), f"mesh: {stage}"),
    )
    job.progress(0.95, "mesh: writing")
    if template:
        written = export_template(built, out)
        return job.result(written, mesh=built.stats, precision=engine.precision)
    written = export(built, out)
    if built.vertex_labels is None:
        job.warn(
            f"model {engine.model_id} has no geometry decoder (EG3D weights): the mesh is its density only, with "
            "colour but no part labels (no label texture, no vertex labels, no vertex groups in Blender)"
        )
    return job.result(written, mesh=built.stats, precision=engine.precision)
