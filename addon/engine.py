"""The add-on's one engine client, and running jobs: modal with a progress bar and ESC to cancel in the
UI, blocking in background mode (`bpy.app.background`) so that scripts work. A job's first run after the
extension was updated updates the engine Install Engine made, first."""

from __future__ import annotations

import os
import textwrap

import bpy

from . import installer, storage
from .client import EngineClient, EngineError, result_of
from .conventions import ENGINE_VERSION, WORKER_PROTOCOL
from .preferences import prefs

_client: EngineClient | None = None
start_error: str | None = None  # why the engine last failed to start (the panel shows it beside Install Engine)


def client() -> EngineClient:
    global _client
    p = prefs()
    python = p.resolved_python()
    if _client is None or (_client.python, _client.model, _client.device) != (python, p.model, p.device):
        if _client is not None:
            _client.stop()
        _client = EngineClient(python, p.model, p.device, expect=(ENGINE_VERSION, WORKER_PROTOCOL))
    return _client


def started() -> EngineClient:
    """The client with its worker running (and of this add-on's release); a failure is kept for the panel."""
    global start_error
    c = client()
    try:
        c.start()
    except EngineError as exc:
        start_error = str(exc)
        raise
    start_error = None
    return c


def found() -> bool:
    """Whether there is an engine to run: the Python named or found exists, and where it is the environment
    Install Engine makes, an install into it finished."""
    python = prefs().resolved_python()
    if not python or not os.path.exists(python):
        return False
    venv = storage.engine_venv()
    return not _same(python, installer.venv_python(venv)) or installer.installed(venv)


def _same(a: str, b: str) -> bool:
    return os.path.normcase(os.path.abspath(a)) == os.path.normcase(os.path.abspath(b))


def install_work_dir() -> str:
    return storage.user_dir("install")


def pending_update() -> tuple[installer.Installer, str] | None:
    """(installer, message) when the extension was updated since Install Engine made the engine it runs: the
    steps whose inputs changed (the engine wheel; torch where its pin did). None for an engine of the
    user's own (a developer's environment), which the version check refuses instead."""
    venv = storage.engine_venv()
    if not _same(prefs().resolved_python(), installer.venv_python(venv)) or not installer.installed(venv):
        return None
    if installer.record(venv).get("engine") == "":  # installed from a checkout (Engine source): the developer's
        return None
    source = installer.bundled()
    steps = installer.plan(source, venv, install_work_dir())
    todo = installer.pending(steps, venv)
    if not todo:
        return None
    old = installer.record(venv).get("version") or installer.installed_version(venv) or "unknown"
    message = (
        f"The extension was updated: updating its engine ({old} -> {source.version}: "
        f"{', '.join(s.title for s in todo)}) before this operation"
    )
    return installer.Installer(todo, source, venv, install_work_dir(), total=len(steps)), message


def wrapped(text: str, width: int = 60) -> list[str]:
    """A message as lines a panel's labels can show (they do not wrap)."""
    return [line for part in text.splitlines() for line in (textwrap.wrap(part, width) or [""])]


def shutdown() -> None:
    global _client
    if _client is not None:
        _client.stop()
        _client = None


def status_text() -> str:
    if _client is None or not _client.alive:
        return "stopped (starts at the first operation)"
    return f"running ({_client.model}, {_client.device})"


def running_scene() -> str | None:
    """The name of a scene whose job is running: the engine runs one job at a time, for every scene."""
    return next((s.name for s in bpy.data.scenes if s.library is None and s.nfe.busy), None)


def scene_key(scene) -> tuple[int, str]:
    """What finds a scene again later: its session id (a rename keeps it), and its name after a reload."""
    return scene.session_uid, scene.name


def find_scene(key: tuple[int, str]):
    uid, name = key
    return next((s for s in bpy.data.scenes if s.session_uid == uid), None) or bpy.data.scenes.get(name)


class JobOperator:
    """Mixin for operators that run one engine job. Subclasses define `request(context)` ->
    (op, params) or None, and `finish(context, result)`; errors are reported and change nothing."""

    bl_options = {"UNDO"}  # Ctrl+Z takes a job's result back (its files stay: new ones never overwrite them)
    _job: str | None = None
    _client: EngineClient | None = None
    _timer = None
    _update: installer.Installer | None = None  # the engine's update running before the job
    _request: tuple | None = None

    def _job_scene(self, context):
        """The scene the job was started in: its busy flag, progress and Cancel (the user may switch scenes, or
        rename this one, meanwhile)."""
        key = getattr(self, "_job_scene_key", None)
        return (find_scene(key) if key else None) or context.scene

    def job_scene(self, context):
        """The scene a finished job's result goes to; an error if it is gone."""
        scene = find_scene(self._job_scene_key)
        if scene is None:
            raise EngineError(f"scene {self._job_scene_key[1]} was deleted while the job ran; nothing was added")
        return scene

    def _settings(self, context):
        return self._job_scene(context).nfe

    def execute(self, context):
        try:
            req = self.request(context)
        except EngineError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        if req is None:
            return {"CANCELLED"}
        op, params = req
        self._job_scene_key = scene_key(context.scene)
        settings = self._settings(context)
        running = running_scene()
        if running is not None and not bpy.app.background:
            where = "" if running == context.scene.name else f" in scene {running}"
            self.report({"ERROR"}, f"another face operation is running{where}; wait or press Cancel")
            return {"CANCELLED"}
        try:
            update = pending_update()
        except EngineError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        if update is not None:
            self.report({"INFO"}, update[1])
            shutdown()  # the old engine's worker: its files are about to change
            if bpy.app.background:
                try:
                    update[0].run()
                except EngineError as exc:
                    context.window_manager.nfe_install.error = str(exc)  # the panel offers Install Engine with it
                    self.report({"ERROR"}, str(exc))
                    return {"CANCELLED"}
                context.window_manager.nfe_install.error = ""
            else:  # the update runs in this operator's modal, with the job's progress bar and ESC; then the job
                self._update, self._request = update[0], (op, params)
                settings.busy, settings.progress, settings.status = True, 0.0, self._update.status
                self._job_scene(context)["nfe_cancel_requested"] = False
                self._begin_modal(context)
                return {"RUNNING_MODAL"}
        return self._submit(context, op, params, modal=False)

    def _submit(self, context, op, params, modal: bool):
        settings = self._settings(context)
        try:
            c = started()
            if bpy.app.background:  # scripts: block until done
                result = c.call(op, **params)
                self._finished(context, result)
                return {"FINISHED"}
            self._job = c.submit(op, **params)
            self._client = c  # polled until the job ends: a restarted engine's new client does not know this job
        except EngineError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        settings.busy, settings.progress, settings.status = True, 0.0, f"{op}..."
        scene = self._job_scene(context)
        scene["nfe_job"] = self._job
        scene["nfe_cancel_requested"] = False  # a Cancel pressed while no job ran is not this job's
        if not modal:
            self._begin_modal(context)
        return {"RUNNING_MODAL"}

    def _begin_modal(self, context):
        wm = context.window_manager
        self._timer = wm.event_timer_add(0.1, window=context.window)
        wm.modal_handler_add(self)
        wm.progress_begin(0, 1)

    def _modal_update(self, context, event):
        """The engine's update before the job: ESC stops it (the next operation resumes it), then the job."""
        settings, scene = self._settings(context), self._job_scene(context)
        if event.type == "ESC" or scene.get("nfe_cancel_requested"):
            self._update.cancel()
            self._update = None
            self._end(context)
            self.report({"WARNING"}, "the engine's update was stopped; the next operation resumes it")
            return {"CANCELLED"}
        if event.type != "TIMER":
            return {"PASS_THROUGH"}
        try:
            done = self._update.poll()
        except EngineError as exc:
            self._update = None
            self._end(context)
            context.window_manager.nfe_install.error = str(exc)
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        settings.progress, settings.status = self._update.fraction, self._update.status
        context.window_manager.progress_update(self._update.fraction)
        for area in context.screen.areas if context.screen else []:
            area.tag_redraw()
        if not done:
            return {"PASS_THROUGH"}
        self._update = None
        context.window_manager.nfe_install.error = ""
        self.report({"INFO"}, "the engine is updated")
        status = self._submit(context, *self._request, modal=True)
        if "CANCELLED" in status:
            self._end(context)
        return status

    def modal(self, context, event):
        if self._update is not None:
            return self._modal_update(context, event)
        settings = self._settings(context)
        scene = self._job_scene(context)
        if event.type == "ESC" or scene.get("nfe_cancel_requested"):
            scene["nfe_cancel_requested"] = False
            self._client.cancel(self._job)
        if event.type != "TIMER":
            return {"PASS_THROUGH"}
        try:
            events = self._client.poll(self._job)
            for e in events:
                if e["event"] == "progress":
                    settings.progress, settings.status = e["fraction"], e["message"]
                    context.window_manager.progress_update(e["fraction"])
            result = result_of(events)
        except EngineError as exc:
            self._end(context)
            self.report({"WARNING" if exc.cancelled else "ERROR"}, str(exc))
            return {"CANCELLED"}
        for area in context.screen.areas if context.screen else []:
            area.tag_redraw()
        if result is None:
            return {"PASS_THROUGH"}
        self._end(context)
        try:
            self._finished(context, result)
        except EngineError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        return {"FINISHED"}

    def _finished(self, context, result):
        """`finish`, then the engine's warnings for the user to see (a face made by another model, a label an
        edit could not draw)."""
        self.finish(context, result)
        for note in result.get("warnings", ()):
            self.report({"WARNING"}, note)

    def _end(self, context):
        settings = self._settings(context)
        settings.busy, settings.progress, settings.status = False, 0.0, ""
        self._job_scene(context).pop("nfe_job", None)
        wm = context.window_manager
        wm.progress_end()
        if self._timer is not None:
            wm.event_timer_remove(self._timer)
            self._timer = None
