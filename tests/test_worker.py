"""The worker process: requests in, events out, cancellation, errors that keep it serving."""

import json
import subprocess
import sys

import numpy as np
import pytest

from nfe_engine.conventions import WORKER_PROTOCOL
from nfe_engine.editing.mask_edit import edit_warnings
from nfe_engine.formats.image_io import colourise_labels, read_image, write_png
from nfe_engine.labels import label_index


class Client:
    def __init__(self, *flags: str):
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "nfe_engine", "worker", "--model", "init:tiny", *flags],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            bufsize=1,
        )

    def send(self, request_id, op, **params):
        self.proc.stdin.write(json.dumps({"id": request_id, "op": op, "params": params}) + "\n")
        self.proc.stdin.flush()

    def until_done(self, job):
        events = []
        while True:
            line = self.proc.stdout.readline()
            assert line, self.proc.stderr.read()[-2000:]
            event = json.loads(line)
            if event["id"] != job:
                continue
            events.append(event)
            if event["event"] in ("result", "error"):
                return events


@pytest.fixture(scope="module")
def client():
    c = Client()
    yield c
    c.send("bye", "shutdown")
    assert c.proc.wait(timeout=60) == 0


def test_generate_render_style(client, tmp_path):
    client.send(
        "1",
        "generate",
        seed=3,
        truncation=0.7,
        out=str(tmp_path / "a.nfe"),
        thumbnail=str(tmp_path / "a.png"),
        thumbnail_size=32,
    )
    assert client.until_done("1")[-1]["result"]["outputs"] == {
        "face": str(tmp_path / "a.nfe"),
        "thumbnail": str(tmp_path / "a.png"),
    }
    assert read_image(tmp_path / "a.png").shape == (32, 32, 3)
    client.send(
        "2",
        "render",
        face=str(tmp_path / "a.nfe"),
        camera={"yaw": 20, "pitch": 5},
        size=48,
        outputs=["rgb", "labels", "depth"],
        out_dir=str(tmp_path / "r"),
    )
    result = client.until_done("2")[-1]["result"]
    outputs = result["outputs"]
    assert set(outputs) == {"rgb", "labels", "depth"} and read_image(outputs["labels"]).shape == (48, 48, 3)
    assert "warnings" not in result
    client.send("3", "generate", seed=4, out=str(tmp_path / "b.nfe"))
    client.until_done("3")
    client.send(
        "4",
        "style",
        face=str(tmp_path / "a.nfe"),
        appearance=str(tmp_path / "b.nfe"),
        mix=0.5,
        out=str(tmp_path / "s.nfe"),
    )
    assert client.until_done("4")[-1]["event"] == "result"


def test_a_face_from_another_model_is_rendered_with_a_warning_for_that_job_only(client, tmp_path):
    import dataclasses

    from nfe_engine.face import Face

    client.send("w1", "generate", seed=5, out=str(tmp_path / "a.nfe"))
    client.until_done("w1")
    dataclasses.replace(Face.load(tmp_path / "a.nfe"), model_id="tiny:0123abcd").save(tmp_path / "old.nfe")
    client.send(
        "w2", "style", face=str(tmp_path / "a.nfe"), appearance=str(tmp_path / "old.nfe"), out=str(tmp_path / "s.nfe")
    )
    (note,) = client.until_done("w2")[-1]["result"]["warnings"]
    assert (
        note.startswith(f"{tmp_path / 'old.nfe'} was made with model tiny:0123abcd") and (tmp_path / "s.nfe").is_file()
    )
    client.send(
        "w3",
        "render",
        face=str(tmp_path / "a.nfe"),
        camera={"yaw": 0},
        size=32,
        outputs=["rgb"],
        out_dir=str(tmp_path / "r"),
    )
    assert "warnings" not in client.until_done("w3")[-1]["result"]


def test_edit_reports_progress_and_cancel_leaves_nothing(client, tmp_path):
    client.send("g", "generate", seed=5, out=str(tmp_path / "a.nfe"))
    client.until_done("g")
    client.send(
        "r",
        "render",
        face=str(tmp_path / "a.nfe"),
        camera={"yaw": 0},
        size=64,
        outputs=["labels"],
        out_dir=str(tmp_path),
    )
    client.until_done("r")
    from nfe_engine.formats.image_io import read_label_mask

    labels = read_label_mask(tmp_path / "labels.png")
    labels[10:30, 10:50] = label_index("hair")
    write_png(tmp_path / "mask.png", colourise_labels(labels))
    client.send(
        "e",
        "edit",
        face=str(tmp_path / "a.nfe"),
        mask=str(tmp_path / "mask.png"),
        camera={"yaw": 0},
        steps=2,
        out=str(tmp_path / "e.nfe"),
    )
    events = client.until_done("e")
    assert [e["event"] for e in events] == ["progress", "progress", "result"] and events[1]["fraction"] == 1.0
    result = events[-1]["result"]
    assert set(result["edit"]["iou"]) == {"hair"} and result.get("warnings", []) == edit_warnings(result["edit"])
    client.send(
        "e2",
        "edit",
        face=str(tmp_path / "a.nfe"),
        mask=str(tmp_path / "mask.png"),
        camera={"yaw": 0},
        steps=500,
        out=str(tmp_path / "e2.nfe"),
    )
    client.send("c", "cancel", job="e2")
    events = client.until_done("e2")
    assert events[-1]["event"] == "error" and events[-1]["cancelled"]
    assert not (tmp_path / "e2.nfe").exists()


def test_errors_keep_the_worker_serving(client, tmp_path):
    client.send("x", "nonsense")
    assert "unknown op" in client.until_done("x")[-1]["message"]
    client.send("y", "render", face=str(tmp_path / "missing.nfe"), camera={"yaw": 0}, out_dir=str(tmp_path))
    assert client.until_done("y")[-1]["event"] == "error"
    write_png(tmp_path / "bad.png", np.full((8, 8, 3), 0.5, np.float32))
    client.send("g", "generate", seed=1, out=str(tmp_path / "a.nfe"))
    client.until_done("g")
    client.send(
        "z",
        "edit",
        face=str(tmp_path / "a.nfe"),
        mask=str(tmp_path / "bad.png"),
        camera={"yaw": 0},
        out=str(tmp_path / "z.nfe"),
    )
    message = client.until_done("z")[-1]["message"]
    assert "colour" in message or "palette" in message
    client.send("p", "ping")
    assert client.until_done("p")[-1]["result"]["protocol"] == WORKER_PROTOCOL
    client.send(
        "l", "load", model=str(tmp_path / "missing.safetensors")
    )  # a failed load keeps the model that was loaded
    assert client.until_done("l")[-1]["event"] == "error"
    client.send("p2", "ping")
    assert client.until_done("p2")[-1]["result"]["model"] == "init:tiny"
    client.send(
        "r2",
        "render",
        face=str(tmp_path / "a.nfe"),
        camera={"yaw": 0},
        size=32,
        outputs=["rgb"],
        out_dir=str(tmp_path / "r2"),
    )
    assert client.until_done("r2")[-1]["event"] == "result"
    client.send(
        "m",
        "style",
        face=str(tmp_path / "a.nfe"),
        appearance=str(tmp_path / "a.nfe"),
        mix=7,
        out=str(tmp_path / "m.nfe"),
    )
    assert "mix must be between 0" in client.until_done("m")[-1]["message"]
    client.send("t", "generate", seed=1, truncation=50, out=str(tmp_path / "t.nfe"))
    assert "truncation must be between 0" in client.until_done("t")[-1]["message"]
    client.send("o", "generate", seed=1, out=5)
    assert client.until_done("o")[-1]["message"] == "the face must be a file name, got 5"
    client.send(
        "lg",
        "render",
        face=str(tmp_path / "a.nfe"),
        camera={"yaw": 0},
        outputs=["rgb", "logits"],
        out_dir=str(tmp_path / "lg"),
    )
    assert "logits cannot be written to a file" in client.until_done("lg")[-1]["message"]
    client.send("c0", "cancel")
    assert "cancel names the job to stop" in client.until_done("c0")[-1]["message"]
    assert not any((tmp_path / name).exists() for name in ("m.nfe", "t.nfe", "lg"))


def test_invert_takes_its_steps_and_patience(client, tmp_path):
    """patience 0 runs every step of every stage (the reference path); the result says how many ran; a
    negative patience is refused with what is accepted."""
    photo = tmp_path / "photo.png"
    write_png(photo, np.random.default_rng(0).uniform(size=(64, 64, 3)).astype(np.float32))
    steps = {"w_steps": 3, "wplus_steps": 2, "tune_steps": 1}
    client.send("i", "invert", photo=str(photo), out=str(tmp_path / "i.nfe"), framed=True, patience=0, **steps)
    result = client.until_done("i")[-1]
    assert result["event"] == "result", result
    assert result["result"]["steps"] == {"w": 3, "w+": 2, "tuning": 1}
    client.send("j", "invert", photo=str(photo), out=str(tmp_path / "j.nfe"), framed=True, patience=-1, **steps)
    assert "0 or more" in client.until_done("j")[-1]["message"]
    assert not (tmp_path / "j.nfe").exists()


def test_malformed_requests_are_answered_and_end_of_input_ends_the_worker(tmp_path):
    lines = [
        {"id": "1", "op": "cancel", "params": [1]},
        {"id": "2", "op": "render", "params": "x"},
        {"id": "3", "op": "generate", "params": {"seed": "one", "out": str(tmp_path / "a.nfe")}},
        {
            "id": "4",
            "op": "generate",
            "params": {"seed": 1, "out": str(tmp_path / "b.nfe"), "thumbnail": str(tmp_path / "no" / "t.png")},
        },
        {"id": "5", "op": "generate", "params": {"seed": 2**70, "out": str(tmp_path / "c.nfe")}},
        {"id": "6", "op": "ping"},
    ]
    proc = subprocess.run(
        [sys.executable, "-m", "nfe_engine", "worker", "--model", "init:tiny"],
        input="".join(json.dumps(r) + "\n" for r in lines) + "not json\n" + "[" * 100000 + "\n",
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    events = [json.loads(line) for line in proc.stdout.splitlines()]
    by_id = {e["id"]: e for e in events}
    assert by_id["1"]["event"] == "error" and "params must be an object" in by_id["1"]["message"]
    assert by_id["2"]["event"] == "error" and "params must be an object" in by_id["2"]["message"]
    assert by_id["3"]["event"] == "error" and "seed must be a whole number" in by_id["3"]["message"]
    assert by_id["4"]["event"] == "error" and "does not exist" in by_id["4"]["message"]
    assert by_id["5"]["event"] == "error" and "seed: expected a seed in 0 .. 4294967295" in by_id["5"]["message"]
    assert by_id["6"]["result"]["protocol"] == WORKER_PROTOCOL
    unnamed = [
        e for e in events if e["id"] is None and e["event"] == "error"
    ]  # the reader answers these as they arrive
    assert len(unnamed) == 2 and all("one JSON object per line" in e["message"] for e in unnamed)
    assert events[-1] == {"id": None, "event": "result", "result": {"shutdown": True}}  # end of input: a clean exit
    assert list(tmp_path.iterdir()) == []  # no face without its thumbnail


def test_an_eg3d_model_s_mesh_takes_the_level_and_precision_is_the_loaded_model_s(tmp_path):
    from .eg3d_tiny import SEED, eg3d_tiny_file

    c = Client("--precision", "fp32")
    try:
        c.send("p", "ping")
        assert c.until_done("p")[-1]["result"]["precision"] == "fp32"
        model = eg3d_tiny_file(tmp_path / "eg3d.safetensors")
        c.send("l0", "load", model=model, precision="fp16")  # refused before the model is read; the one before stays
        assert "unknown precision 'fp16'" in c.until_done("l0")[-1]["message"]
        c.send("l", "load", model=model, precision="bf16")
        loaded = c.until_done("l")[-1]["result"]
        assert loaded["labels"] is False and loaded["precision"] == "bf16"
        c.send("l2", "load", model=model)  # a load without precision keeps the worker's last
        assert c.until_done("l2")[-1]["result"]["precision"] == "bf16"
        for name, seed in (("a", SEED), ("b", 2)):
            c.send(name, "generate", seed=seed, out=str(tmp_path / f"{name}.nfe"))
            assert c.until_done(name)[-1]["result"]["precision"] == "bf16"
        mesh = {"face": str(tmp_path / "a.nfe"), "resolution": 48, "texture_size": 64}
        c.send("m", "mesh", **mesh, out=str(tmp_path / "m.glb"), level=5.0)
        result = c.until_done("m")[-1]["result"]
        assert result["outputs"] == {"mesh": str(tmp_path / "m.glb")} and result["mesh"]["level"] == 5.0
        assert result["mesh"]["labels"] is False and "no geometry decoder" in result["warnings"][0]
        c.send("n", "mesh", **mesh, out=str(tmp_path / "n.glb"), level=1e6)
        message = c.until_done("n")[-1]["message"]
        assert "never reaches the surface level" in message and "Auto Level" in message
        c.send("bad", "mesh", **mesh, out=str(tmp_path / "n.glb"), level="high")
        assert "level must be a number" in c.until_done("bad")[-1]["message"]
        c.send(
            "s", "style", face=str(tmp_path / "a.nfe"), appearance=str(tmp_path / "b.nfe"), out=str(tmp_path / "s.nfe")
        )
        assert "geometry" in c.until_done("s")[-1]["result"]["warnings"][0]
        assert not (tmp_path / "n.glb").exists()
    finally:
        c.send("bye", "shutdown")
        assert c.proc.wait(timeout=60) == 0
