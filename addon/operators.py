"""The add-on's operators. Each works from a script with keyword arguments (e.g.
`bpy.ops.nfe.generate(seed=7)`) and acts on the active face unless `face_index` says otherwise."""

from __future__ import annotations

import json
import os

import bpy
from bpy.props import BoolProperty, FloatProperty, IntProperty, StringProperty
from mathutils import Matrix

from . import engine, installer, properties, scene_build, storage
from .cameras import engine_camera, orbit_camera
from .client import EngineError
from .preferences import prefs


def _face(context, index: int):
    faces = context.scene.nfe_faces
    i = context.scene.nfe_active if index < 0 else index
    if not 0 <= i < len(faces):
        raise EngineError("no face selected: generate one first (Face panel > Generate)")
    return faces[i]


def _camera(scene, item):
    cam = scene.camera
    if cam is None or cam.type != "CAMERA":
        raise EngineError("the scene has no active camera: add one and make it active (Ctrl+Numpad 0, or Orbit Camera)")
    r, d = scene.render, cam.data
    if d.type != "PERSP":
        raise EngineError(
            f"the active camera {cam.name} is {d.type.lower()}; the engine renders perspective cameras "
            "(Camera properties > Lens > Type: Perspective)"
        )
    head = item.mesh_object.matrix_world if item.mesh_object else None
    return engine_camera(
        [list(row) for row in cam.matrix_world],
        d.lens,
        d.sensor_width,
        d.sensor_height,
        d.sensor_fit,
        r.resolution_x,
        r.resolution_y,
        r.pixel_aspect_x,
        r.pixel_aspect_y,
        d.shift_x,
        d.shift_y,
        [list(row) for row in head] if head is not None else None,
    )


def _job_dir(kind: str, item) -> str:
    """The folder of a job on `item`, named after its face file (unique, unlike face names across scenes)."""
    return storage.job_dir(f"{kind}_{_file_name(item)}")


def _file_name(item) -> str:
    """The face file's name without the folder and `.nfe` ("Face_7@2"): unique in the project, unlike face names."""
    return os.path.splitext(os.path.basename(item.path))[0]


def _lineage(item) -> str:
    """The name of the face file its edits descend from ("Face_7" for Face_7@2.nfe): the datablocks of a face's
    images (thumbnail, preview, mask) are named after it, so that they follow the face through its edits and a
    face of the same name in another scene has its own."""
    return _file_name(item).rsplit("@", 1)[0]


def _image_name(item, kind: str = "") -> str:
    """The datablock name of a face's image: its thumbnail ("NFE Face_7"), "Preview" or "Mask" ("NFE Mask Face_7")."""
    return f"{storage.IMAGE_PREFIX}{kind + ' ' if kind else ''}{_lineage(item)}"


def _face_of(op, context):
    """(scene, face item) a finished job's result goes to: the face of the file `op._face_file` in the scene the
    job started in, found again now (meanwhile the list may have changed: a face removed, an undo, another
    scene active), or an error saying it is gone."""
    scene = op.job_scene(context)
    item = next((f for f in scene.nfe_faces if f.path == op._face_file), None)
    if item is None:
        raise EngineError(
            f"the face of {os.path.basename(op._face_file)} left the faces list of scene {scene.name} while "
            "the job ran (removed, or undone); the scene is as it was"
        )
    return scene, item


def _show_preview(scene, item, path: str) -> None:
    """The render at `path` as the face's preview image and the active camera's background."""
    show = (lambda image: scene_build.set_camera_background(scene.camera, image)) if scene.camera is not None else None
    scene_build.swap_image(item, "preview_image", path, _image_name(item, "Preview"), show)


def _show_thumbnail(item, path: str) -> None:
    scene_build.swap_image(item, "thumbnail", path, _image_name(item), lambda image: image.preview_ensure())


def _refresh_images(op, scene, item) -> None:
    """After an edit: the face's thumbnail, and its preview where it has one, show the edited face. Short renders
    run in place (the mesh's re-import is the job that may follow); one that cannot run is a warning, the edit
    stands."""
    if engine.running_scene() is not None:  # the engine runs one job at a time: these would wait for that one
        op.report(
            {"WARNING"},
            "the edit is done; its thumbnail and preview show the face before it until the running job ends "
            "(Preview renders it again)",
        )
        return
    renders = [("thumbnail", {"yaw": 0.0, "pitch": 0.0}, 128)]
    try:
        if item.preview_image is not None:
            renders.append(("preview", _camera(scene, item), item.preview_image.size[0] or scene.nfe.preview_size))
    except EngineError as exc:
        op.report({"WARNING"}, f"the edit is done; its preview shows the face before it ({exc})")
    for kind, camera, size in renders:
        try:
            out = engine.client().call(
                "render", face=item.path, camera=camera, size=size, outputs=["rgb"], out_dir=_job_dir(kind, item)
            )
        except EngineError as exc:
            op.report({"WARNING"}, f"the edit is done; its {kind} shows the face before it ({exc})")
            continue
        if kind == "thumbnail":
            _show_thumbnail(item, out["outputs"]["rgb"])
        else:
            _show_preview(scene, item, out["outputs"]["rgb"])


def _render_request(context, index: int, size: int, kind: str, output: str):
    """(face item, ("render", params)) for one output of the active face from the active camera."""
    item = _face(context, index)
    params = {
        "face": item.path,
        "camera": _camera(context.scene, item),
        "size": size or context.scene.nfe.preview_size,
        "outputs": [output],
        "out_dir": _job_dir(kind, item),
    }
    return item, ("render", params)


def _new_face(scene, name: str, result: dict, history_op: dict | None = None):
    """A new face in the faces list of `scene`, the one its job was started in (the active one may be another by
    now)."""
    item = scene.nfe_faces.add()
    item.name = name
    item.path = result["outputs"]["face"]
    item.seed = int(result.get("seed") if result.get("seed") is not None else -1)
    item.history = json.dumps([history_op] if history_op else [])
    thumbnail = result["outputs"].get("thumbnail") or result["outputs"].get("aligned")  # an inverted photo's crop
    if thumbnail:
        _show_thumbnail(item, thumbnail)
    scene.nfe_active = len(scene.nfe_faces) - 1
    return item


def _unique(context, base: str) -> str:
    names = {f.name for f in context.scene.nfe_faces}
    name, n = base, 2
    while name in names:
        name, n = f"{base}.{n}", n + 1
    return name


class NFE_OT_generate(engine.JobOperator, bpy.types.Operator):
    """Generate a new face from a seed"""

    bl_idname = "nfe.generate"
    bl_label = "Generate"
    seed: IntProperty(name="Seed", default=-1, description="-1: the panel's seed")
    truncation: FloatProperty(
        name="Truncation", default=-1.0, min=-1.0, max=2.0, description="-1: the panel's truncation; 0 .. 2 (1: none)"
    )

    def request(self, context):
        s = context.scene.nfe
        seed = s.seed if self.seed < 0 else self.seed
        trunc = s.truncation if self.truncation < 0 else self.truncation
        self._name = _unique(context, f"Face {seed}")
        out = storage.face_path(self._name)
        return "generate", {
            "seed": seed,
            "truncation": trunc,
            "out": out,
            "thumbnail": out[:-4] + "_thumb.png",
            "thumbnail_size": 128,
        }

    def finish(self, context, result):
        _new_face(self.job_scene(context), self._name, result, {"op": "generate", "seed": result.get("seed")})


class NFE_OT_preview(engine.JobOperator, bpy.types.Operator):
    """Render the face from the active camera into an image (and the camera's background)"""

    bl_idname = "nfe.preview"
    bl_label = "Preview"
    face_index: IntProperty(default=-1)
    size: IntProperty(name="Size", default=0, description="0: the panel's preview size")

    def request(self, context):
        item, request = _render_request(context, self.face_index, self.size, "preview", "rgb")
        self._face_file = item.path
        return request

    def finish(self, context, result):
        scene, item = _face_of(self, context)
        _show_preview(scene, item, result["outputs"]["rgb"])


def _show_mask(image) -> None:
    """A new mask, in the first Image Editor in paint mode (before the old mask goes: it was shown there)."""
    image.colorspace_settings.name = "Non-Color"  # palette values are painted and read back as they are
    if not bpy.app.background:
        for area in bpy.context.screen.areas:
            if area.type == "IMAGE_EDITOR":
                area.spaces.active.image = image
                area.spaces.active.ui_mode = "PAINT"
                break


class NFE_OT_paint_mask(engine.JobOperator, bpy.types.Operator):
    """Render the face's label mask from the active camera and open it for painting with the label palette"""

    bl_idname = "nfe.paint_mask"
    bl_label = "Paint Mask"
    face_index: IntProperty(default=-1)
    size: IntProperty(name="Size", default=0)

    def request(self, context):
        item, request = _render_request(context, self.face_index, self.size, "mask", "labels")
        self._face_file = item.path
        self._camera = request[1]["camera"]
        return request

    def finish(self, context, result):
        _, item = _face_of(self, context)
        scene_build.swap_image(item, "mask_image", result["outputs"]["labels"], _image_name(item, "Mask"), _show_mask)
        item.mask_camera = json.dumps(self._camera)
        paint = context.tool_settings.image_paint
        paint.palette = scene_build.label_palette()
        if paint.brush is not None:  # Blender makes one when an Image Editor enters Paint mode (_show_mask)
            scene_build.label_brush(paint.brush)


class NFE_OT_apply_edit(engine.JobOperator, bpy.types.Operator):
    """Edit the face so its mask from the mask's camera becomes the painted one"""

    bl_idname = "nfe.apply_edit"
    bl_label = "Apply Edit"
    face_index: IntProperty(default=-1)
    steps: IntProperty(name="Steps", default=0, description="0: the panel's edit steps")

    def request(self, context):
        item = _face(context, self.face_index)
        if item.mask_image is None or not item.mask_camera:
            raise EngineError("paint a mask first (Paint Mask renders it from the active camera)")
        self._face_file = item.path
        mask_path = os.path.join(_job_dir("edit", item), "painted.png")
        try:
            scene_build.save_pixels(item.mask_image, mask_path)
        except RuntimeError as exc:  # e.g. its pixels are gone with the file it was loaded from
            raise EngineError(
                f"cannot save the painted mask {item.mask_image.name} for the edit ({exc}); "
                "paint a mask again (Paint Mask)"
            ) from None
        self._out = storage.edit_path(item.path, len(json.loads(item.history or "[]")) + 1)
        steps = self.steps or context.scene.nfe.edit_steps
        return "edit", {
            "face": item.path,
            "mask": mask_path,
            "camera": json.loads(item.mask_camera),
            "steps": steps,
            "out": self._out,
        }

    def finish(self, context, result):
        scene, item = _face_of(self, context)
        item.path = result["outputs"]["face"]
        history = json.loads(item.history or "[]")
        item.history = json.dumps([*history, result["edit"]])
        _refresh_images(self, scene, item)
        if item.mesh_object is not None:
            with context.temp_override(scene=scene):  # the topology it has: a template is re-fitted in place
                bpy.ops.nfe.import_mesh(
                    face_index=list(scene.nfe_faces).index(item),
                    topology=item.mesh_topology or "sculpt",
                    parts=1 if item.mesh_parts else 0,
                )


class NFE_OT_style_transfer(engine.JobOperator, bpy.types.Operator):
    """A new face with this face's geometry and the donor's appearance"""

    bl_idname = "nfe.style_transfer"
    bl_label = "Style Transfer"
    face_index: IntProperty(default=-1)
    donor_index: IntProperty(default=-1, description="-1: the panel's donor")
    mix: FloatProperty(
        default=-1.0, min=-1.0, max=1.0, description="-1: the panel's mix; 0 (own look) .. 1 (the donor's)"
    )

    def request(self, context):
        item = _face(context, self.face_index)
        donor = _face(context, context.scene.nfe.donor_index if self.donor_index < 0 else self.donor_index)
        mix = context.scene.nfe.mix if self.mix < 0 else self.mix
        self._name = _unique(context, f"{item.name} x {donor.name}")
        self._op = {"op": "style", "geometry": item.name, "appearance": donor.name, "mix": mix}
        return "style", {"face": item.path, "appearance": donor.path, "mix": mix, "out": storage.face_path(self._name)}

    def finish(self, context, result):
        _new_face(self.job_scene(context), self._name, result, self._op)


class NFE_OT_invert_photo(engine.JobOperator, bpy.types.Operator):
    """Turn a photo with one face into a new face (alignment, pose estimate, optimisation, tuning)"""

    bl_idname = "nfe.invert_photo"
    bl_label = "Invert Photo"
    filepath: StringProperty(name="Photo", subtype="FILE_PATH")
    steps: IntProperty(name="Steps", default=0, description="optimisation steps per stage (0: the engine's defaults)")
    every_step: BoolProperty(
        name="Every Step",
        default=False,
        description="run every step of each stage; off, a stage stops once its loss stops falling (minutes sooner)",
    )

    def invoke(self, context, event):
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}

    def request(self, context):
        photo = bpy.path.abspath(self.filepath)
        if not os.path.isfile(photo):
            raise EngineError(f"choose a photo file (got {photo or 'nothing'})")
        self._name = _unique(context, os.path.splitext(os.path.basename(photo))[0])
        out = storage.face_path(self._name)
        params = {"photo": photo, "out": out, "aligned": out[:-4] + "_thumb.png"}
        if self.steps:
            params.update(w_steps=self.steps, wplus_steps=max(1, self.steps // 2), tune_steps=max(1, self.steps // 2))
        if self.every_step:
            params["patience"] = 0
        return "invert", params

    def finish(self, context, result):
        item = _new_face(self.job_scene(context), self._name, result, {"op": "invert"})
        item.seed = -1


class NFE_OT_import_mesh(engine.JobOperator, bpy.types.Operator):
    """Import the face as a textured mesh with part vertex groups where the model has labels: its sculpt, or Anny's
    template head fitted to it with shape keys, eyes and parts (re-import replaces it in place; a template head is
    updated in place, its shape keys kept)"""

    bl_idname = "nfe.import_mesh"
    bl_label = "Import Mesh"
    face_index: IntProperty(default=-1)
    resolution: IntProperty(default=0, description="0: the panel's resolution")
    texture_size: IntProperty(default=0, description="0: the panel's texture size")
    topology: StringProperty(default="", description="sculpt | template; empty: the panel's Topology")
    parts: IntProperty(
        default=-1, min=-1, max=1, description="template: 1 with hair, cloth, accessories, 0 without; -1: the panel's"
    )

    def request(self, context):
        item = _face(context, self.face_index)
        self._face_file = item.path
        s = context.scene.nfe
        topology = self.topology or s.mesh_topology.lower()
        if topology not in ("sculpt", "template"):
            raise EngineError(f"topology must be sculpt or template, got {topology!r}")
        self._topology = topology
        self._parts = s.mesh_parts if self.parts < 0 else bool(self.parts)
        self._glb = os.path.join(_job_dir("mesh", item), "head.glb")
        params = {
            "face": item.path,
            "out": self._glb,
            "resolution": self.resolution or s.mesh_resolution,
            "texture_size": self.texture_size or s.texture_size,
        }
        if topology == "template":
            params.update(topology="template", parts=self._parts)
        if not s.mesh_auto_level:
            params["level"] = s.mesh_level
        return "mesh", params

    def finish(self, context, result):
        _, item = _face_of(self, context)
        outputs = result["outputs"]
        if self._topology == "template":
            item.mesh_object = scene_build.import_template(outputs["bundle"], item.name, replace=item.mesh_object)
        else:
            labels = outputs.get("vertex_labels")  # none from a model without labels (EG3D weights)
            item.mesh_object = scene_build.import_head(self._glb, labels, item.name, replace=item.mesh_object)
        item.mesh_topology, item.mesh_parts = self._topology, self._parts


ORBIT_CAMERA = "NFE Camera"


class NFE_OT_orbit_camera(bpy.types.Operator):
    """Make the camera "NFE Camera" (made if missing) the active one, looking at the face from the engine's
    orbit at this yaw and pitch: the framing faces are generated and trained at"""

    bl_idname = "nfe.orbit_camera"
    bl_label = "Orbit Camera"
    bl_options = {"REGISTER", "UNDO"}
    yaw: FloatProperty(
        name="Yaw", default=0.0, min=-180.0, max=180.0, description="Degrees about the head's vertical axis"
    )
    pitch: FloatProperty(
        name="Pitch", default=0.0, min=-80.0, max=80.0, description="Degrees above (+) or below the face"
    )
    face_index: IntProperty(default=-1)

    def execute(self, context):
        scene = context.scene
        faces = scene.nfe_faces
        i = scene.nfe_active if self.face_index < 0 else self.face_index
        head = (
            faces[i].mesh_object if 0 <= i < len(faces) else None
        )  # the camera follows an imported head where it stands
        # the orbit camera made before in this scene ("NFE Camera", or NFE Camera.001 where another object had the
        # name); another scene's stays where it frames that scene's head
        obj = next(
            (
                o
                for o in scene.objects
                if o.type == "CAMERA"
                and o.library is None
                and (o.name == ORBIT_CAMERA or o.name.startswith(ORBIT_CAMERA + "."))
            ),
            None,
        )
        if obj is None:
            obj = bpy.data.objects.new(ORBIT_CAMERA, bpy.data.cameras.new(ORBIT_CAMERA))
        if scene not in obj.users_scene:
            scene.collection.objects.link(obj)
        r, cam = scene.render, obj.data
        cam.type, cam.sensor_fit, cam.shift_x, cam.shift_y = "PERSP", "AUTO", 0.0, 0.0
        matrix, cam.lens = orbit_camera(
            self.yaw, self.pitch, cam.sensor_width, r.resolution_x, r.resolution_y, r.pixel_aspect_x, r.pixel_aspect_y
        )
        obj.matrix_world = (head.matrix_world if head is not None else Matrix.Identity(4)) @ Matrix(matrix)
        scene.camera = obj
        return {"FINISHED"}


class NFE_OT_remove_face(bpy.types.Operator):
    """Remove the face from the faces list (its files and its mesh object stay; Undo brings it back)"""

    bl_idname = "nfe.remove_face"
    bl_label = "Remove Face"
    bl_options = {"REGISTER", "UNDO"}
    face_index: IntProperty(default=-1)

    def execute(self, context):
        scene = context.scene
        if scene.nfe.busy:  # the running job's result would be dropped (it finds its face by file when it ends)
            self.report({"ERROR"}, "a face operation is running; wait or press Cancel, then remove the face")
            return {"CANCELLED"}
        try:
            index = list(scene.nfe_faces).index(_face(context, self.face_index))
        except EngineError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        scene.nfe_faces.remove(index)
        scene.nfe_active = _index_after_removal(scene.nfe_active, index, len(scene.nfe_faces))
        scene.nfe.donor_index = _index_after_removal(scene.nfe.donor_index, index, len(scene.nfe_faces))
        return {"FINISHED"}


def _index_after_removal(i: int, removed: int, count: int) -> int:
    """Where the face at `i` is once the one at `removed` is gone (the one before it, if it was that one)."""
    if i > removed or (i == removed and i > 0):
        i -= 1
    return min(i, max(count - 1, 0))


class NFE_OT_cancel(bpy.types.Operator):
    """Cancel the running face operation"""

    bl_idname = "nfe.cancel"
    bl_label = "Cancel"

    def execute(self, context):
        context.scene["nfe_cancel_requested"] = True
        return {"FINISHED"}


class NFE_OT_restart_engine(bpy.types.Operator):
    """Restart the engine process"""

    bl_idname = "nfe.restart_engine"
    bl_label = "Restart Engine"

    def execute(self, context):
        for (
            scene
        ) in bpy.data.scenes:  # a job the old process ran is gone with it (its operator ends on the old client's error)
            properties.reset_job_state(scene)
        try:
            engine.shutdown()
            engine.started()
        except EngineError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        return {"FINISHED"}


class NFE_OT_install_engine(bpy.types.Operator):
    """Install the engine this extension carries into a Python environment in the extension's user folder: it
    downloads PyTorch and the engine's other packages (ESC stops it; pressed again, it resumes)"""

    bl_idname = "nfe.install_engine"
    bl_label = "Install Engine"
    source: StringProperty(
        name="Engine source",
        default="",
        subtype="DIR_PATH",
        description="A checkout to install from (developers); empty: the preferences' Engine source, else the "
        "engine this extension carries",
    )
    _timer = None
    _installer: installer.Installer | None = None

    def _prepare(self) -> installer.Installer:
        folder = self.source or prefs().engine_source
        source = installer.checkout(bpy.path.abspath(folder)) if folder else installer.bundled()
        venv, work = storage.engine_venv(), engine.install_work_dir()
        steps = installer.plan(source, venv, work)
        return installer.Installer(installer.pending(steps, venv), source, venv, work, total=len(steps))

    def execute(self, context):
        state = context.window_manager.nfe_install
        if state.busy:
            self.report({"ERROR"}, "Install Engine is running already (ESC stops it)")
            return {"CANCELLED"}
        if engine.running_scene() is not None:
            self.report({"ERROR"}, "a face operation is running; wait or press Cancel, then Install Engine")
            return {"CANCELLED"}
        try:
            self._installer = self._prepare()
        except EngineError as exc:
            state.error = str(exc)
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        state.error = ""
        engine.shutdown()  # its files are about to change: the next operation starts the engine installed now
        if bpy.app.background:
            try:
                self._installer.run(
                    lambda fraction, status: print(f"Install Engine {fraction:.0%} {status}", flush=True)
                )
            except EngineError as exc:
                state.error = str(exc)
                self.report({"ERROR"}, str(exc))
                return {"CANCELLED"}
            return self._installed()
        state.busy, state.progress, state.status = True, self._installer.fraction, self._installer.status
        wm = context.window_manager
        self._timer = wm.event_timer_add(0.5, window=context.window)
        wm.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    def modal(self, context, event):
        state = context.window_manager.nfe_install
        if event.type == "ESC":
            self._installer.cancel()
            self._end(context)
            self.report({"WARNING"}, "Install Engine was stopped; press it again to resume")
            return {"CANCELLED"}
        if event.type != "TIMER":
            return {"PASS_THROUGH"}
        try:
            finished = self._installer.poll()
        except EngineError as exc:
            self._end(context)
            state.error = str(exc)
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        state.progress, state.status = self._installer.fraction, self._installer.status
        for window in context.window_manager.windows:  # the sidebar and the preferences window
            for area in window.screen.areas:
                area.tag_redraw()
        if not finished:
            return {"PASS_THROUGH"}
        self._end(context)
        return self._installed()

    def _installed(self):
        inst = self._installer
        prefs().python = installer.venv_python(inst.venv)
        engine.start_error = None
        done = "is installed and up to date" if not inst.steps else "installed"
        self.report({"INFO"}, f"engine {inst.source.version} {done} in {inst.venv}")
        return {"FINISHED"}

    def _end(self, context):
        state = context.window_manager.nfe_install
        state.busy, state.progress, state.status = False, 0.0, ""
        if self._timer is not None:
            context.window_manager.event_timer_remove(self._timer)
            self._timer = None


CLASSES = (
    NFE_OT_generate,
    NFE_OT_preview,
    NFE_OT_paint_mask,
    NFE_OT_apply_edit,
    NFE_OT_style_transfer,
    NFE_OT_invert_photo,
    NFE_OT_import_mesh,
    NFE_OT_orbit_camera,
    NFE_OT_remove_face,
    NFE_OT_cancel,
    NFE_OT_restart_engine,
    NFE_OT_install_engine,
)
