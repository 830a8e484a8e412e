"""`nfe worker`: the engine as a long-lived process for the Blender add-on (which never imports torch).

Protocol: one JSON request per line on stdin, `{"id": str, "op": str, "params": {...}}`; JSON events per
line on stdout: `{"id", "event": "progress", "fraction", "message"}`, `{"id", "event": "result",
"result": {...}}` or `{"id", "event": "error", "message"}` (a message a user can act on). A result may
carry `"warnings": [str]`: the job was done, but the user should know (a face made by another model, a
label an edit could not draw). Large payloads
(face files, masks, images, meshes) travel as files whose paths the request names; outputs are written
atomically, so a cancelled or failed job leaves none behind. `{"op": "cancel", "params": {"job": id}}`
stops that job at its next step (edits check between optimisation steps, meshes between stages); it
names a job that was sent before it and has not ended, else it is refused (a cancel that came before its
job must not stop a later job of that id). Errors are messages, never tracebacks (an engine bug's
traceback goes to stderr, the add-on's log); what a request gave is echoed shortened, and an id longer
than 200 characters is refused.
Requests run one at a time in order; cancel is handled as soon as it arrives, shutdown once the
running job ends (the add-on's client waits 5 s for it, then ends the process). The model stays loaded between
requests (`load` changes it; a model that fails to load leaves the one before in place).

Ops: ping, load {model, device, precision?}, generate {seed, truncation, out, thumbnail?, thumbnail_size?},
render {face, camera, size?, outputs?, appearance?, out_dir}, edit {face, mask, camera, steps?, roi?, out},
style {face, appearance, mix?, out},
invert {photo, out, yaw?, pitch?, w_steps?, wplus_steps?, tune_steps?, patience?, aligned?, framed?},
mesh {face, out, resolution?, texture_size?, level?, topology? (sculpt | template), parts?}, shutdown.
`precision` (fp32 | bf16 | auto, as `nfe --precision`) is the loaded model's: `nfe worker --precision`, or `load`
(a load without it keeps the worker's).
A camera is {"yaw", "pitch"} in degrees or {"cam2world": 16 floats (OpenCV, row-major), "intrinsics": 9}.
"""

from __future__ import annotations

import json
import queue
import sys
import threading
import traceback
from collections import Counter

import numpy as np

from .camera import Camera
from .conventions import ENGINE_VERSION, WORKER_PROTOCOL
from .errors import Cancelled, NFEError, shortened
from .params import FINITE, PITCH, SEED, STEPS, STEPS_OR_NONE, WHOLE

MAX_ID = 200  # characters of a request's id
MAX_MESSAGE = 1000  # characters of an error event's message


def _flag(params: dict, key: str, default: bool) -> bool:
    """A true/false parameter: JSON's true or false only (a string "false" is not taken for true)."""
    value = params.get(key, default)
    if not isinstance(value, bool):
        raise NFEError(f"{key} must be true or false, got {json.dumps(value)[:60]}")
    return value


class Worker:
    def __init__(self, model: str = "default", device: str = "cpu", out=sys.stdout, precision: str = "auto"):
        self.model, self.device, self.precision = model, device, precision
        self.engine = None
        self.out = out
        self.lock = threading.Lock()
        self.jobs_lock = threading.Lock()  # `pending` and `cancelled` change together
        self.pending: Counter[str] = Counter()  # ids of the jobs sent and not ended (queued or running)
        self.cancelled: set[str] = set()

    # -- events -------------------------------------------------------------------------------------
    def emit(self, event: dict) -> None:
        with self.lock:
            self.out.write(json.dumps(event) + "\n")
            self.out.flush()

    def error(self, job, message: str, **extra) -> None:
        self.emit({"id": job, "event": "error", "message": shortened(message, MAX_MESSAGE), **extra})

    def accept(self, job: str) -> None:
        """A job is on its way (the reader queued it): from now on a cancel may name it."""
        with self.jobs_lock:
            self.pending[job] += 1

    def cancel(self, job: str) -> bool:
        """Mark `job` cancelled if it was sent and has not ended; False if there is no such job."""
        with self.jobs_lock:
            if not self.pending[job]:
                return False
            self.cancelled.add(job)
            return True

    def ended(self, job: str) -> None:
        with self.jobs_lock:
            self.pending[job] -= 1
            if self.pending[job] <= 0:
                del self.pending[job]
                self.cancelled.discard(job)

    def progress(self, job: str, fraction: float, message: str) -> None:
        if job in self.cancelled:
            raise Cancelled(f"{message}: cancelled; nothing was written")
        self.emit({"id": job, "event": "progress", "fraction": round(float(fraction), 4), "message": message})

    # -- helpers ------------------------------------------------------------------------------------
    def _engine(self):
        if self.engine is None:
            from .engine import Engine

            self.engine = Engine.load(self.model, self.device, precision=self.precision)
        return self.engine

    def _job(self, job: str):
        from .operations import Job

        return Job(lambda fraction, message: self.progress(job, fraction, message), lambda: job in self.cancelled)

    @staticmethod
    def _camera(spec) -> Camera:
        usage = "a camera is {'yaw', 'pitch'} in degrees or {'cam2world': 16 numbers, 'intrinsics': 9 numbers}"
        try:
            if isinstance(spec, dict) and "cam2world" in spec:
                c2w = np.asarray(spec["cam2world"], np.float32).reshape(4, 4)
                intr = np.asarray(spec["intrinsics"], np.float32).reshape(3, 3)
                if np.isfinite(c2w).all() and np.isfinite(intr).all():
                    return Camera(c2w, intr)
            elif isinstance(spec, dict) and ("yaw" in spec or "pitch" in spec):
                return Camera.orbit(FINITE.read(spec, "yaw", 0.0), PITCH.read(spec, "pitch", 0.0))
        except (KeyError, TypeError, ValueError) as exc:
            raise NFEError(f"{usage} ({exc})") from exc
        raise NFEError(f"{usage}; got {json.dumps(spec)[:200]}")

    # -- ops ----------------------------------------------------------------------------------------
    def op_ping(self, job, p):
        e = self.engine
        return {
            "protocol": WORKER_PROTOCOL,  # the add-on's client refuses a worker of another protocol or version
            "version": ENGINE_VERSION,
            "model_id": e.model_id if e else None,
            "model": self.model,
            "precision": e.precision if e else self.precision,
        }

    def op_load(self, job, p):
        from .engine import Engine

        model, device = p.get("model", self.model), p.get("device", self.device)
        precision = p.get("precision", self.precision)
        e = Engine.load(model, device, precision=precision)  # a model that fails to load leaves the one before
        self.model, self.device, self.precision, self.engine = model, device, precision, e
        return {
            "model_id": e.model_id,
            "image_resolution": e.cfg.image_resolution,
            "labels": e.generator.disentangled,
            "precision": e.precision,
        }

    def op_generate(self, job, p):
        from . import operations

        return operations.generate(
            self._engine,
            p["out"],
            SEED.read(p, "seed", 0),
            FINITE.read(p, "truncation", 0.7),
            p.get("thumbnail"),
            WHOLE.read(p, "thumbnail_size", 128),
            self._job(job),
        )

    def op_render(self, job, p):
        from . import operations

        outputs = p.get("outputs", ["rgb"])
        outputs = (outputs,) if isinstance(outputs, str) else tuple(outputs) if isinstance(outputs, list) else None
        if outputs is None or not all(isinstance(o, str) for o in outputs):
            raise NFEError(
                f'render: outputs is a list of names, e.g. ["rgb", "labels"]; got {json.dumps(p.get("outputs"))[:200]}'
            )
        from .formats.atomic import make_folder

        paths = operations.render_files(p["out_dir"], outputs)
        camera = self._camera(p["camera"])
        make_folder(p["out_dir"], "render's out_dir")
        return operations.render(
            self._engine,
            p["face"],
            camera,
            paths,
            WHOLE.read(p, "size"),
            p.get("appearance"),
            jitter=False,
            job=self._job(job),
        )

    def op_edit(self, job, p):
        from . import operations

        return operations.edit(
            self._engine,
            p["face"],
            p["mask"],
            self._camera(p["camera"]),
            p["out"],
            p.get("roi"),
            STEPS.read(p, "steps", 100),
            SEED.read(p, "seed", 0),
            self._job(job),
        )

    def op_style(self, job, p):
        from . import operations

        return operations.style(
            self._engine, p["face"], p["appearance"], p["out"], FINITE.read(p, "mix", 1.0), self._job(job)
        )

    def op_invert(self, job, p):
        from . import operations

        steps = {k: STEPS_OR_NONE.read(p, k) for k in ("w_steps", "wplus_steps", "tune_steps") if p.get(k) is not None}
        if p.get("patience") is not None:  # 0: every stage runs all its steps
            steps["patience"] = STEPS_OR_NONE.read(p, "patience") or None
        return operations.invert(
            self._engine,
            p["photo"],
            p["out"],
            FINITE.read(p, "yaw"),
            PITCH.read(p, "pitch"),
            p.get("aligned"),
            bool(p.get("framed", False)),
            self._job(job),
            **steps,
        )

    def op_mesh(self, job, p):
        from . import operations

        return operations.mesh(
            self._engine,
            p["face"],
            p["out"],
            WHOLE.read(p, "resolution", 256),
            WHOLE.read(p, "texture_size", 2048),
            self._job(job),
            topology=p.get("topology", "sculpt"),  # checked by Engine.mesh
            parts=_flag(p, "parts", True),
            level=FINITE.read(p, "level"),
        )

    # -- loop ---------------------------------------------------------------------------------------
    def handle(self, request: dict) -> bool:
        """Run one request (the reader has `accept`ed its id); returns False on shutdown."""
        rid = request.get("id")
        job = "" if rid is None else str(rid)
        op = request.get("op")
        if op == "shutdown":
            self.emit({"id": rid if rid is None else job, "event": "result", "result": {"shutdown": True}})
            return False
        try:
            self._run(job, op, request.get("params") or {})
        finally:
            self.ended(job)
        return True

    def _run(self, job: str, op, params: dict) -> None:
        fn = getattr(self, f"op_{op}", None) if isinstance(op, str) else None
        if fn is None:
            known = sorted(name[3:] for name in dir(self) if name.startswith("op_")) + ["cancel", "shutdown"]
            self.error(job, f"unknown op {shortened(repr(op), 100)}; known: {', '.join(known)}")
            return
        if job in self.cancelled:
            self.error(job, f"{op}: cancelled before it started", cancelled=True)
            return
        try:
            result = fn(job, params)
            if not isinstance(result, dict):  # an operation's Result: outputs, figures, warnings
                result = result.to_json()
            self.emit({"id": job, "event": "result", "result": result})
        except Cancelled as exc:
            self.error(job, str(exc), cancelled=True)
        except NFEError as exc:
            self.error(job, str(exc))
        except KeyError as exc:
            self.error(job, f"{op}: missing parameter {shortened(exc, 100)}")
        except OSError as exc:  # the environment's, not the request's: said as the system says it
            self.error(job, f"{op}: {exc.strerror or exc}: {shortened(exc.filename or '')}")
        except Exception as exc:  # an engine bug: a message for the user, the traceback for the log; keep serving
            traceback.print_exc(limit=8, file=sys.stderr)
            self.error(
                job,
                f"{op} failed: {type(exc).__name__}: {shortened(exc, 300)} "
                "(an engine error; the worker's log has the details, please report it)",
            )


def _cancel(worker: Worker, request: dict) -> None:
    target = (request.get("params") or {}).get("job")
    if target is None or str(target) == "":
        worker.error(request.get("id"), 'cancel names the job to stop: {"op": "cancel", "params": {"job": id}}')
    elif not worker.cancel(str(target)):
        worker.error(
            request.get("id"),
            f"cancel: no job {shortened(repr(target), 100)} is queued or running; "
            "a cancel names a job sent before it that has not ended",
        )
    else:
        worker.emit({"id": request.get("id"), "event": "result", "result": {"cancelling": str(target)}})


def serve(
    model: str = "default", device: str = "cpu", stdin=sys.stdin, stdout=sys.stdout, precision: str = "auto"
) -> int:
    worker = Worker(model, device, stdout, precision)
    requests: queue.Queue = queue.Queue()

    def read():
        try:
            for line in stdin:
                line = line.strip()
                if not line:
                    continue
                request = None
                try:
                    request = json.loads(line)
                    if not isinstance(request, dict):
                        raise ValueError("not an object")
                    rid = request.get("id")
                    if rid is not None and (not isinstance(rid, (str, int)) or len(str(rid)) > MAX_ID):
                        request = None  # an id not to echo
                        raise ValueError(f"an id is a string or a number of at most {MAX_ID} characters")
                    if not isinstance(request.get("params", {}), (dict, type(None))):
                        raise ValueError(f"params must be an object, got {json.dumps(request['params'])[:100]}")
                except (ValueError, RecursionError) as exc:  # RecursionError: JSON nested too deep
                    rid = request.get("id") if isinstance(request, dict) else None
                    worker.error(
                        rid, f'a request is one JSON object per line, {{"id", "op", "params": {{...}}}} ({exc})'
                    )
                    continue
                if request.get("op") == "cancel":
                    _cancel(worker, request)
                    continue
                worker.accept("" if rid is None else str(rid))
                requests.put(request)
        finally:  # end of input, or a reader that failed: the loop ends either way, it never waits forever
            requests.put({"op": "shutdown", "id": None})

    threading.Thread(target=read, daemon=True).start()
    while worker.handle(requests.get()):
        pass
    return 0
