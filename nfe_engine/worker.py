"""`nfe worker`: the engine as a long-lived process for the Blender add-on (which never imports torch).

Protocol: one JSON request per line on stdin, `{"id": str, "op": str, "params": {...}}`; JSON events per
line on stdout: `{"id", "event": "progress", "fraction", "message"}`, `{"id", "event": "result",
"result": {...}}` or `{"id", "event": "error", "message"}` (a message a user can act on). Large payloads
(face files, masks, images, meshes) travel as files whose paths the request names; outputs are written
atomically, so a cancelled or failed job leaves none behind. `{"op": "cancel", "params": {"job": id}}`
stops that job at its next step (edits check between optimisation steps, meshes between stages).
Requests run one at a time in order; cancel and shutdown are handled as soon as they arrive. The
model stays loaded between requests (`load` changes it).

Ops: ping, load {model, device}, generate {seed, truncation, out, thumbnail?, thumbnail_size?},
render {face, camera, size?, outputs?, appearance?, out_dir}, edit {face, mask, camera, steps?, roi?, out},
style {face, appearance, mix?, out}, invert {photo, out, yaw?, pitch?, w_steps?, wplus_steps?, tune_steps?, aligned?, framed?},
mesh {face, out, resolution?, texture_size?}, shutdown.
A camera is {"yaw", "pitch"} in degrees or {"cam2world": 16 floats (OpenCV, row-major), "intrinsics": 9}.
"""

from __future__ import annotations

import json
import queue
import sys
import threading
import traceback
from pathlib import Path

import numpy as np

from .camera import Camera
from .editing import Cancelled
from .errors import NFEError

PROTOCOL_VERSION = 1


class Worker:
    def __init__(self, model: str = "default", device: str = "cpu", out=sys.stdout):
        self.model, self.device = model, device
        self.engine = None
        self.out = out
        self.lock = threading.Lock()
        self.cancelled: set[str] = set()

    # -- events -------------------------------------------------------------------------------------
    def emit(self, event: dict) -> None:
        with self.lock:
            self.out.write(json.dumps(event) + "\n")
            self.out.flush()

    def progress(self, job: str, fraction: float, message: str) -> None:
        if job in self.cancelled:
            raise Cancelled(f"{message}: cancelled; nothing was written")
        self.emit({"id": job, "event": "progress", "fraction": round(float(fraction), 4), "message": message})

    # -- helpers ------------------------------------------------------------------------------------
    def _engine(self):
        if self.engine is None:
            from .engine import Engine

            self.engine = Engine.load(self.model, self.device)
        return self.engine

    def _face(self, path: str):
        from .face import Face

        return self._engine().check_face(Face.load(path), path)

    @staticmethod
    def _camera(spec: dict) -> Camera:
        if "cam2world" in spec:
            c2w = np.asarray(spec["cam2world"], np.float32).reshape(4, 4)
            intr = np.asarray(spec["intrinsics"], np.float32).reshape(3, 3)
            return Camera(c2w, intr)
        if "yaw" in spec or "pitch" in spec:
            return Camera.orbit(float(spec.get("yaw", 0.0)), float(spec.get("pitch", 0.0)))
        raise NFEError("a camera is {'yaw', 'pitch'} in degrees or {'cam2world': 16 numbers, 'intrinsics': 9 numbers}")

    # -- ops ----------------------------------------------------------------------------------------
    def op_ping(self, job, p):
        e = self.engine
        return {"protocol": PROTOCOL_VERSION, "model_id": e.model_id if e else None, "model": self.model}

    def op_load(self, job, p):
        self.model, self.device = p.get("model", self.model), p.get("device", self.device)
        self.engine = None
        e = self._engine()
        return {"model_id": e.model_id, "image_resolution": e.cfg.image_resolution, "labels": e.generator.disentangled}

    def op_generate(self, job, p):
        e = self._engine()
        face = e.generate(seed=int(p.get("seed", 0)), truncation=float(p.get("truncation", 0.7)))
        face.save(p["out"])
        result = {"face": p["out"], "seed": face.seed, "model_id": e.model_id}
        if p.get("thumbnail"):
            from .image_io import write_png

            size = int(p.get("thumbnail_size", 128))
            write_png(p["thumbnail"], e.render(face, Camera.frontal(), size, ("rgb",), jitter=False)["rgb"])
            result["thumbnail"] = p["thumbnail"]
        return result

    def op_render(self, job, p):
        from .image_io import colourise_labels, write_exr, write_png

        e = self._engine()
        face = self._face(p["face"])
        appearance = self._face(p["appearance"]) if p.get("appearance") else None
        outputs = tuple(p.get("outputs", ["rgb"]))
        out = e.render(face, self._camera(p["camera"]), p.get("size"), outputs, appearance=appearance, jitter=False)
        folder = Path(p["out_dir"])
        folder.mkdir(parents=True, exist_ok=True)
        written = {}
        for name in outputs:
            if name in ("rgb", "rgb_raw", "opacity"):
                path = folder / f"{name}.png"
                write_png(path, out[name])
            elif name == "labels":
                path = folder / "labels.png"
                write_png(path, colourise_labels(out["labels"]))
            elif name == "depth":
                path = folder / "depth.exr"
                write_exr(path, out["depth"])
            else:
                continue
            written[name] = str(path)
        return {"outputs": written}

    def op_edit(self, job, p):
        from .image_io import read_label_mask, read_roi_mask

        e = self._engine()
        face = self._face(p["face"])
        target = read_label_mask(p["mask"])
        roi = read_roi_mask(p["roi"]) if p.get("roi") else None
        steps = int(p.get("steps", 100))
        edited = e.edit(face, self._camera(p["camera"]), target, roi, steps=steps,
                        progress=lambda s, n, losses: self.progress(job, s / n, f"edit step {s}/{n}"),
                        cancel=lambda: job in self.cancelled)
        edited.save(p["out"])
        return {"face": p["out"], "edit": edited.history[-1]}

    def op_style(self, job, p):
        e = self._engine()
        styled = e.style(self._face(p["face"]), self._face(p["appearance"]), float(p.get("mix", 1.0)))
        styled.save(p["out"])
        return {"face": p["out"]}

    def op_invert(self, job, p):
        from .image_io import read_image, write_png

        e = self._engine()
        photo = read_image(p["photo"])
        steps = {k: int(p[k]) for k in ("w_steps", "wplus_steps", "tune_steps") if k in p}
        face, info = e.invert(photo, p.get("yaw"), p.get("pitch"), **steps, framed=bool(p.get("framed", False)),
                              progress=lambda s, n, stage, losses: self.progress(job, s / n, f"invert: {stage} {s}/{n}"),
                              cancel=lambda: job in self.cancelled)
        face.save(p["out"])
        result = {"face": p["out"], "yaw": info["yaw"], "pitch": info["pitch"]}
        if p.get("aligned"):
            write_png(p["aligned"], info["aligned"])
            result["aligned"] = p["aligned"]
        return result

    def op_mesh(self, job, p):
        from .mesh.export import export

        e = self._engine()
        face = self._face(p["face"])
        stages = ["density grid", "surface", "uv unwrap", "bake"]
        mesh = e.mesh(face, int(p.get("resolution", 256)), int(p.get("texture_size", 2048)),
                      progress=lambda stage: self.progress(job, stages.index(stage) / len(stages), f"mesh: {stage}"))
        self.progress(job, 0.95, "mesh: writing")
        return {"outputs": export(mesh, p["out"]), "stats": mesh.stats}

    # -- loop ---------------------------------------------------------------------------------------
    def handle(self, request: dict) -> bool:
        """Run one request; returns False on shutdown."""
        job = str(request.get("id", ""))
        op = request.get("op")
        if op == "shutdown":
            self.emit({"id": job, "event": "result", "result": {"shutdown": True}})
            return False
        fn = getattr(self, f"op_{op}", None) if isinstance(op, str) else None
        if fn is None:
            known = sorted(name[3:] for name in dir(self) if name.startswith("op_")) + ["cancel", "shutdown"]
            self.emit({"id": job, "event": "error", "message": f"unknown op {op!r}; known: {', '.join(known)}"})
            return True
        if job in self.cancelled:
            self.cancelled.discard(job)
            self.emit({"id": job, "event": "error", "message": f"{op}: cancelled before it started", "cancelled": True})
            return True
        try:
            result = fn(job, request.get("params") or {})
            self.emit({"id": job, "event": "result", "result": result})
        except Cancelled as exc:
            self.emit({"id": job, "event": "error", "message": str(exc), "cancelled": True})
        except NFEError as exc:
            self.emit({"id": job, "event": "error", "message": str(exc)})
        except KeyError as exc:
            self.emit({"id": job, "event": "error", "message": f"{op}: missing parameter {exc}"})
        except Exception as exc:  # an engine bug: report it, keep serving
            self.emit({"id": job, "event": "error", "message": f"{op} failed: {type(exc).__name__}: {exc}",
                       "traceback": traceback.format_exc(limit=5)})
        finally:
            self.cancelled.discard(job)
        return True


def serve(model: str = "default", device: str = "cpu", stdin=sys.stdin, stdout=sys.stdout) -> int:
    worker = Worker(model, device, stdout)
    requests: queue.Queue = queue.Queue()

    def read():
        for line in stdin:
            line = line.strip()
            if not line:
                continue
            try:
                request = json.loads(line)
                if not isinstance(request, dict):
                    raise ValueError("not an object")
            except ValueError as exc:
                worker.emit({"id": None, "event": "error", "message": f"a request is one JSON object per line ({exc})"})
                continue
            if request.get("op") == "cancel":
                target = str((request.get("params") or {}).get("job", ""))
                worker.cancelled.add(target)
                worker.emit({"id": request.get("id"), "event": "result", "result": {"cancelling": target}})
                continue
            requests.put(request)
        requests.put({"op": "shutdown", "id": None})

    threading.Thread(target=read, daemon=True).start()
    while worker.handle(requests.get()):
        pass
    return 0
