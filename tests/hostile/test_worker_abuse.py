"""The worker under protocol abuse: every bad request is answered by an error event whose message a user
can act on -- never a traceback, never an "engine error", at most 1000 characters however large the
request --, nothing is written, and the worker keeps serving. A cancel stops only a job that exists."""

from __future__ import annotations

import json
import math
import queue
import threading
from pathlib import Path

import pytest

from ..test_worker import Client
from .conftest import snapshot

BIG = "x" * 10_000_000  # 10 MB


class Worker(Client):
    """The tests' worker client, its events read by a thread (so that an answer can be waited for)."""

    def __init__(self):
        super().__init__()
        self.events: queue.Queue = queue.Queue()
        self.stderr: list[str] = []
        threading.Thread(target=self._read, daemon=True).start()
        threading.Thread(target=lambda: self.stderr.extend(self.proc.stderr), daemon=True).start()

    def _read(self):
        for line in self.proc.stdout:
            self.events.put((len(line), json.loads(line)))

    def send_line(self, line: str) -> None:
        self.proc.stdin.write(line + "\n")
        self.proc.stdin.flush()

    def request(self, rid, op, params) -> None:
        self.send_line(json.dumps({"id": rid, "op": op, "params": params}))

    def answer(self, rid, timeout: float = 60) -> tuple[int, dict]:
        """The (size, event) that ends request `rid` (its result or error; progress is skipped)."""
        while True:
            size, event = self.events.get(timeout=timeout)
            if event["id"] == rid and event["event"] in ("result", "error"):
                return size, event


@pytest.fixture(scope="module")
def worker():
    w = Worker()
    yield w
    w.request("bye", "shutdown", {})
    assert w.proc.wait(timeout=60) == 0


@pytest.fixture(scope="module")
def place(tmp_path_factory):
    folder = tmp_path_factory.mktemp("abuse")
    (folder / "plain.txt").write_text("a file, not a folder")
    (folder / "folder.nfe").mkdir()
    return folder


def assert_message(size: int, event: dict) -> str:
    assert event["event"] == "error", event
    message = event["message"]
    assert isinstance(message, str) and 0 < len(message) <= 1000 and size < 2000, (size, message[:300])
    assert "traceback" not in event and "Traceback" not in message
    assert "an engine error" not in message, message  # an input the worker failed to check
    return message


N = 0


def ask(worker, op, params) -> str:
    """Send a request under a new id; the message of its error event."""
    global N
    N += 1
    worker.request(f"a{N}", op, params)
    return assert_message(*worker.answer(f"a{N}"))


PATHS = {  # bad values for a path parameter
    "number": 123,
    "list": ["a.nfe"],
    "object": {"path": "a.nfe"},
    "empty": "",
    "nul": "a\0b.nfe",
    "sys": "/sys/x.nfe",
    "proc": "/proc/x.nfe",
    "long_name": "n" * 300 + ".nfe",
    "file_as_folder": "{place}/plain.txt/x.nfe",
    "a_folder": "{place}/folder.nfe",
    "missing_folder": "{place}/none/x.nfe",
    "huge": BIG,
}
FACE = "{place}/face.nfe"
REQUESTS = {  # op -> (the parameters of a good request, the path parameters to spoil)
    "generate": ({"seed": 1, "out": "{place}/g.nfe"}, ["out"]),
    "render": ({"face": FACE, "camera": {"yaw": 0}, "size": 16, "out_dir": "{place}/r"}, ["face", "out_dir"]),
    "style": ({"face": FACE, "appearance": FACE, "out": "{place}/s.nfe"}, ["face", "appearance", "out"]),
    "edit": ({"face": FACE, "mask": "{place}/m.png", "camera": {"yaw": 0}, "out": "{place}/e.nfe"}, ["mask", "out"]),
    "invert": ({"photo": "{place}/m.png", "out": "{place}/i.nfe"}, ["photo", "out"]),
    "mesh": ({"face": FACE, "out": "{place}/m.obj"}, ["face", "out"]),
    "load": ({"model": "init:tiny"}, ["model"]),
}
FOLDERS = {"out_dir"}  # an existing folder and a missing one (made) are good values for these
SPOILED = [
    (op, key, bad)
    for op, (_, keys) in REQUESTS.items()
    for key in keys
    for bad in PATHS
    if not (key in FOLDERS and bad in ("a_folder", "missing_folder"))
]


def _filled(value, place: Path):
    return value.replace("{place}", str(place)) if isinstance(value, str) and len(value) < 1000 else value


@pytest.fixture(scope="module")
def inputs(worker, place):
    import numpy as np

    from nfe_engine.formats.image_io import write_png

    worker.request("face", "generate", {"seed": 2, "out": str(place / "face.nfe")})
    assert worker.answer("face")[1]["event"] == "result"
    write_png(place / "m.png", np.zeros((32, 32, 3), np.uint8))
    return place


@pytest.mark.parametrize("op,key,bad", SPOILED, ids=[f"{op}-{key}-{bad}" for op, key, bad in SPOILED])
def test_a_bad_path_is_a_message(worker, inputs, op, key, bad):
    params = {k: _filled(v, inputs) for k, v in REQUESTS[op][0].items()}
    params[key] = _filled(PATHS[bad], inputs)
    before = snapshot(inputs)
    ask(worker, op, params)
    assert snapshot(inputs) == before


def test_a_read_only_out_dir_is_a_message(worker, inputs, read_only_folder):
    params = {k: _filled(v, inputs) for k, v in REQUESTS["render"][0].items()}
    for out_dir in (read_only_folder, read_only_folder / "sub"):
        assert "read-only" in ask(worker, "render", {**params, "out_dir": str(out_dir)})


NUMBERS = {  # op -> bad values of its numbers
    "generate": {"seed": ["one", 1.5, -1, 2**70, True], "truncation": [math.nan, math.inf, "0.7", 50]},
    "render": {"size": ["big", 1.5, math.nan], "camera": ["front", {"yaw": math.nan}, {"cam2world": "abc"}, 7]},
    "style": {"mix": [math.nan, "half", 7]},
    "edit": {"steps": [0, -3, "many", 1e9 + 0.5]},
}
BAD_NUMBERS = [(op, key, i) for op, keys in NUMBERS.items() for key, values in keys.items() for i in range(len(values))]


@pytest.mark.parametrize("op,key,i", BAD_NUMBERS, ids=[f"{op}-{key}-{i}" for op, key, i in BAD_NUMBERS])
def test_a_bad_number_is_a_message(worker, inputs, op, key, i):
    params = {k: _filled(v, inputs) for k, v in REQUESTS[op][0].items()}
    params[key] = NUMBERS[op][key][i]
    before = snapshot(inputs)
    ask(worker, op, params)
    assert snapshot(inputs) == before


@pytest.mark.parametrize(
    "line",
    [
        "not json",
        "[1, 2]",
        '"a string"',
        "[" * 100_000,
        json.dumps({"id": BIG, "op": "ping"}),
        json.dumps({"id": BIG, "op": "ping", "params": [1]}),
        json.dumps({"id": {"a": 1}, "op": "ping"}),
        json.dumps({"id": None, "op": "ping", "params": [1]}),
        json.dumps({"op": "render", "params": "x"}),
    ],
    ids=[
        "not_json",
        "array",
        "string",
        "deep",
        "huge_id",
        "huge_id_bad_params",
        "object_id",
        "list_params",
        "string_params",
    ],
)
def test_a_malformed_request_is_answered_without_an_id(worker, line):
    worker.send_line(line)
    size, event = worker.answer(None)
    assert "one JSON object per line" in assert_message(size, event)


@pytest.mark.parametrize("op", [BIG, 123, None, ["ping"], "op_ping", "__init__"], ids=lambda o: repr(o)[:12])
def test_an_unknown_op_is_echoed_short(worker, op):
    assert "unknown op" in ask(worker, op, {})


def test_a_cancel_only_cancels_a_job_that_exists(worker, inputs):
    worker.request("c-early", "cancel", {"job": "later"})
    assert "no job 'later' is queued or running" in assert_message(*worker.answer("c-early"))
    worker.request("later", "generate", {"seed": 4, "out": str(inputs / "later.nfe")})
    assert worker.answer("later")[1]["event"] == "result"  # not cancelled by the cancel sent before it
    for job in ("nobody", 123, BIG):
        worker.request("c-none", "cancel", {"job": job})
        assert_message(*worker.answer("c-none"))
    worker.request("c-empty", "cancel", {})
    assert "cancel names the job to stop" in assert_message(*worker.answer("c-empty"))


def test_the_worker_serves_on(worker, inputs):
    worker.request("p", "ping", {})
    size, event = worker.answer("p")
    assert event["event"] == "result" and event["result"]["model"] == "init:tiny"
    assert not any("Traceback" in line for line in worker.stderr), "".join(worker.stderr)[-3000:]
