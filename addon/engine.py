"""The add-on's one engine client, and running jobs: modal with a progress bar and ESC to cancel in the
UI, blocking in background mode (`bpy.app.background`) so that scripts work."""

from __future__ import annotations

import bpy

from .client import EngineClient, EngineError, result_of
from .preferences import prefs

_client: EngineClient | None = None


def client() -> EngineClient:
    global _client
    p = prefs()
    python = p.resolved_python()
    if _client is None or (_client.python, _client.model, _client.device) != (python, p.model, p.device):
        if _client is not None:
            _client.stop()
        _client = EngineClient(python, p.model, p.device)
    return _client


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
            c = client()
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
        wm = context.window_manager
        self._timer = wm.event_timer_add(0.1, window=context.window)
        wm.modal_handler_add(self)
        wm.progress_begin(0, 1)
        return {"RUNNING_MODAL"}

    def modal(self, context, event):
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
