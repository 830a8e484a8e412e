"""The engine connection: an `nfe worker` child process spoken to in JSON lines (see
nfe_engine/worker.py). No bpy and no torch here, so it is usable (and tested) anywhere.

The client starts the worker with the Python the preferences name, keeps it alive between jobs,
restarts it at the next request after a crash, and stops it on unregister. Events are read by a
thread into a queue; `poll()` hands them out without blocking (the modal operators call it from a
timer), `wait()` blocks (background mode and scripts).
"""

from __future__ import annotations

import itertools
import json
import os
import queue
import subprocess
import threading
import time

_JOB_IDS = itertools.count(1)
PING_TIMEOUT = 60.0  # seconds a started worker has to answer the version check (its first imports)


class EngineError(Exception):
    """The engine reported an error (its message is meant for the user) or could not be started."""

    def __init__(self, message: str, cancelled: bool = False):
        super().__init__(message)
        self.cancelled = cancelled


class EngineClient:
    def __init__(
        self,
        python: str,
        model: str = "default",
        device: str = "cpu",
        env: dict | None = None,
        expect: tuple[str, int] | None = None,
    ):
        self.python, self.model, self.device = python, model, device
        self.env = env
        self.expect = expect  # (engine version, worker protocol) a started worker must report; None: any
        self.proc: subprocess.Popen | None = None
        self.events: dict[str, queue.Queue] = {}
        self.sent_to: dict[str, subprocess.Popen] = {}  # the worker each job went to: only its end fails the job
        self.ids = _JOB_IDS  # shared by every client: a job of a stopped client is never confused with a new one's
        self.lock = threading.Lock()
        self.stderr_tail: list[str] = []

    # -- process ------------------------------------------------------------------------------------
    @property
    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def start(self) -> None:
        if self.alive:
            return
        if not self.python or not os.path.exists(self.python):
            raise EngineError(
                f"the engine's Python ({self.python or 'not set'}) does not exist; set it in the add-on's "
                "preferences or press Install engine"
            )
        cmd = [self.python, "-m", "nfe_engine", "worker", "--model", self.model, "--device", self.device]
        env = {**os.environ, **(self.env or {})}
        env.pop("PYTHONPATH", None)  # Blender's own modules must not shadow the engine's environment
        env.pop("PYTHONHOME", None)
        try:
            self.proc = subprocess.Popen(
                cmd,
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
                text=True,
                bufsize=1,
                env=env,
            )
        except OSError as exc:
            raise EngineError(f"could not start the engine ({' '.join(cmd)}): {exc}") from exc
        ping = f"ping{next(self.ids)}"
        self.events[ping], self.sent_to[ping] = queue.Queue(), self.proc  # before the reader: an early end fails it
        threading.Thread(target=self._read, args=(self.proc,), daemon=True).start()
        threading.Thread(target=self._read_stderr, args=(self.proc,), daemon=True).start()
        self._check_engine(ping)

    def _check_engine(self, ping: str) -> None:
        """The started worker's first answer is its version and protocol: an engine of another release is stopped
        before it gets a job (its requests and results may not be this add-on's)."""
        try:
            self._write({"id": ping, "op": "ping", "params": {}})
        except OSError:
            pass  # it ended already: the reader fails the ping with the engine's last words
        try:
            answer = self.wait(ping, timeout=PING_TIMEOUT)
        except EngineError as exc:
            self.stop()
            raise EngineError(f"the engine at {self.python} did not start: {exc}") from None
        problem = mismatch(answer, *self.expect) if self.expect else None
        if problem:
            self.stop()
            raise EngineError(
                f"the engine at {self.python} {problem}: press Install Engine (Face panel, or the add-on's "
                "preferences) to install the engine this extension carries, or set Engine Python to an environment "
                f"with engine {self.expect[0]}"
            )

    def _read(self, proc: subprocess.Popen) -> None:
        for line in proc.stdout:
            try:
                event = json.loads(line)
            except ValueError:
                continue
            q = self.events.get(str(event.get("id")))
            if q is not None:
                q.put(event)
        # the process ended: every job still waiting on it gets an error (not those sent to a worker started since)
        for job, q in list(self.events.items()):
            if self.sent_to.get(job) is not proc:
                continue
            q.put(
                {
                    "id": job,
                    "event": "error",
                    "message": "the engine stopped unexpectedly"
                    + (f": {self.stderr_tail[-1]}" if self.stderr_tail else "")
                    + " (it restarts at the next operation)",
                }
            )

    def _read_stderr(self, proc: subprocess.Popen) -> None:
        for line in proc.stderr:
            self.stderr_tail = (self.stderr_tail + [line.rstrip()])[-20:]

    def stop(self, timeout: float = 5.0) -> None:
        if not self.alive:
            self.proc = None
            return
        try:
            self._write({"id": "shutdown", "op": "shutdown", "params": {}})
            self.proc.wait(timeout=timeout)
        except (OSError, subprocess.TimeoutExpired):
            self.proc.kill()
        self.proc = None

    def restart(self) -> None:
        self.stop()
        self.start()

    # -- requests -----------------------------------------------------------------------------------
    def _write(self, request: dict) -> None:
        with self.lock:
            self.proc.stdin.write(json.dumps(request) + "\n")
            self.proc.stdin.flush()

    def submit(self, op: str, **params) -> str:
        """Send a request (starting the worker if needed); returns its job id."""
        self.start()
        job = f"j{next(self.ids)}"
        self.events[job] = queue.Queue()
        try:
            self.sent_to[job] = self.proc
            self._write({"id": job, "op": op, "params": params})
        except OSError:  # it died since: start afresh once
            self.proc = None
            self.start()
            self.sent_to[job] = self.proc
            self._write({"id": job, "op": op, "params": params})
        return job

    def cancel(self, job: str) -> None:
        if self.alive:
            self._write({"id": f"cancel-{job}", "op": "cancel", "params": {"job": job}})

    def poll(self, job: str) -> list[dict]:
        """Events of `job` that have arrived (non-blocking)."""
        q = self.events.get(job)
        out = []
        while q is not None:
            try:
                out.append(q.get_nowait())
            except queue.Empty:
                break
        if out and out[-1]["event"] in ("result", "error"):
            self.events.pop(job, None)
            self.sent_to.pop(job, None)
        return out

    def wait(self, job: str, on_progress=None, timeout: float | None = None) -> dict:
        """Block until `job` ends: its result, or EngineError with the engine's message."""
        q = self.events[job]
        end = None if timeout is None else time.time() + timeout
        while True:
            try:
                event = q.get(timeout=None if end is None else max(0.0, end - time.time()))
            except queue.Empty as exc:
                raise EngineError(f"the engine did not answer within {timeout:.0f} s") from exc
            if event["event"] == "progress":
                if on_progress:
                    on_progress(event["fraction"], event["message"])
                continue
            self.events.pop(job, None)
            self.sent_to.pop(job, None)
            if event["event"] == "error":
                raise EngineError(event["message"], bool(event.get("cancelled")))
            return event["result"]

    def call(self, op: str, on_progress=None, timeout: float | None = None, **params) -> dict:
        return self.wait(self.submit(op, **params), on_progress, timeout)


def mismatch(ping: dict, version: str, protocol: int) -> str | None:
    """What makes the worker that answered `ping` another release than the add-on expects, or None."""
    theirs = (ping.get("version"), ping.get("protocol"))
    if theirs == (version, protocol):
        return None
    return (
        f"is engine {theirs[0] or 'of a release before 0.1.0'} (worker protocol {theirs[1]}); this add-on needs "
        f"engine {version} (protocol {protocol})"
    )


def result_of(events: list[dict]) -> dict | None:
    """The result among polled events (None while running); raises EngineError for an error event."""
    for event in events:
        if event["event"] == "error":
            raise EngineError(event["message"], bool(event.get("cancelled")))
        if event["event"] == "result":
            return event["result"]
    return None
