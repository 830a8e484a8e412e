"""SIGKILL at several points of a write: before it (the checks), with temporary files half made, with
all of them made, between the renames. The old files stay byte for byte (between the renames each file
is whole: the old one or the new one); what the kill left is named for its output, and the next run of
that output removes it. A killed mesh export's UV unwrapper ends with it."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path
from unittest import mock

import numpy as np
import pytest

from nfe_engine.formats.atomic import PART, _temporary, check_output
from nfe_engine.formats.image_io import write_png
from nfe_engine.mesh.export import companions, export

from .conftest import TINY, leftovers, old_files, snapshot

# The child pauses after the nth call of one step of `formats.atomic` (the write of a temporary file or of
# the check's probe, the fsync of one, a rename), says so through a file, and waits to be killed.
CHILD = textwrap.dedent(
    """
    import os, sys, time
    import numpy as np
    from nfe_engine.formats import atomic
    step, nth, ready, what, *args = sys.argv[1:]
    calls = [0]
    def pausing(original):
        def paused(*a, **k):
            result = original(*a, **k)
            calls[0] += 1
            if calls[0] == int(nth):
                open(ready, "w").close()
                time.sleep(120)
            return result
        return paused
    if step == "replace":
        os.replace = pausing(os.replace)
    else:
        setattr(atomic, step, pausing(getattr(atomic, step)))
    if what == "export":
        from nfe_engine.mesh.export import export
        from tests.hostile.conftest import sphere_mesh
        export(sphere_mesh(), args[0])
    else:
        from nfe_engine.cli import main
        main(args)
    """
)


def kill_at(step: str, nth: int, what: str, *args, ready: Path) -> None:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    child = subprocess.Popen([sys.executable, "-c", CHILD, step, str(nth), str(ready), what, *map(str, args)], env=env)
    try:
        deadline = time.monotonic() + 90
        while not ready.exists():
            assert child.poll() is None, f"the child ended (exit {child.returncode}) before {step} #{nth}"
            assert time.monotonic() < deadline, f"the child never reached {step} #{nth}"
            time.sleep(0.02)
    finally:
        child.send_signal(signal.SIGKILL)
        child.wait()


EXPORT_POINTS = [  # (format, step, nth): the checks write one probe per file (5 for OBJ, 3 for GLB), then
    (".obj", "_write_all", 1),  # killed while checking
    (".obj", "_write_all", 6),  # the first temporary file written
    (".obj", "_write_all", 8),  # all written, none flushed
    (".obj", "_flush", 3),
    (".obj", "replace", 2),  # between the renames
    (".glb", "_write_all", 4),
    (".glb", "_flush", 1),
    (".glb", "replace", 1),
    (".ply", "_flush", 1),
]


@pytest.mark.parametrize("suffix,step,nth", EXPORT_POINTS, ids=[f"{s[1:]}-{p}-{n}" for s, p, n in EXPORT_POINTS])
def test_a_killed_export_keeps_the_old_files_and_the_next_run_clears_up(tmp_path, head_mesh, suffix, step, nth):
    new = tmp_path / "new"
    new.mkdir()
    export(head_mesh, new / f"head{suffix}")  # what the export writes, to tell new files from old
    out = tmp_path / "out"
    target = out / f"head{suffix}"
    names = [target.name, *(p.name for p in companions(target).values())]
    old = old_files(out, *names)
    kill_at(step, nth, "export", target, ready=tmp_path / "ready")
    for name in names:
        assert (out / name).read_bytes() in (
            (old[name],) if step != "replace" else (old[name], (new / name).read_bytes())
        )
    left = leftovers(out)
    assert left and all(Path(p).name.startswith(tuple(f".{n}{PART}" for n in names)) for p in left), left
    export(head_mesh, target)  # the next run of the same output
    assert leftovers(out) == [] and snapshot(out) == snapshot(new)


CLI_POINTS = [
    ("generate", "_write_all", 2),  # the face written, not renamed
    ("generate", "_flush", 1),
    ("render", "_flush", 2),  # a group of three: one flushed
    ("render", "replace", 1),
]


@pytest.mark.parametrize("command,step,nth", CLI_POINTS, ids=[f"{c}-{p}-{n}" for c, p, n in CLI_POINTS])
def test_a_killed_command_keeps_the_old_files(tmp_path, face_file, command, step, nth):
    if command == "generate":
        names, args = ["keep.nfe"], ["generate", *TINY, "--out", tmp_path / "out" / "keep.nfe"]
    else:
        names = ["rgb.png", "labels.png", "depth.exr"]
        args = ["render", face_file, *TINY, "--size", "32", "--no-jitter", "--out", tmp_path / "out" / "rgb.png"]
        args += ["--labels", tmp_path / "out" / "labels.png", "--depth", tmp_path / "out" / "depth.exr"]
    old = old_files(tmp_path / "out", *names)
    kill_at(step, nth, "cli", *args, ready=tmp_path / "ready")
    now = snapshot(tmp_path / "out")
    if step == "replace":  # renamed last to first: the last claimed is new, the others old
        assert now[names[-1]] != old[names[-1]] and all(now[n] == old[n] for n in names[:-1])
    else:
        assert {n: now[n] for n in names} == old
    assert leftovers(tmp_path / "out")
    for name in names:  # the next run's checks clear up
        check_output(tmp_path / "out" / name)
    assert leftovers(tmp_path / "out") == []


GRID = textwrap.dedent(
    """
    import numpy as np, trimesh
    from nfe_engine.mesh import uv
    n = 200  # a bumpy open grid of 79k faces: xatlas takes minutes
    x, y = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n))
    v = np.stack([x, y, 0.05 * np.sin(40 * x) * np.cos(37 * y)], -1).reshape(-1, 3)
    i = np.arange(n * n).reshape(n, n)
    a, b, c, d = i[:-1, :-1].ravel(), i[:-1, 1:].ravel(), i[1:, :-1].ravel(), i[1:, 1:].ravel()
    f = np.concatenate([np.stack([a, b, c], 1), np.stack([b, d, c], 1)])
    uv.unwrap(trimesh.Trimesh(v, f, process=False), 512)
    """
)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the parent-death signal is Linux's (prctl)")
def test_the_uv_unwrapper_ends_with_its_parent_and_leaves_no_folder(tmp_path):
    scratch = tmp_path / "tmp"
    scratch.mkdir()
    env = {**os.environ, "OMP_NUM_THREADS": "1", "TMPDIR": str(scratch)}
    parent = subprocess.Popen([sys.executable, "-c", GRID], env=env)
    children = Path(f"/proc/{parent.pid}/task/{parent.pid}/children")
    deadline, child = time.monotonic() + 60, None
    while child is None:
        assert parent.poll() is None and time.monotonic() < deadline, "no unwrapper started"
        found = children.read_text().split() if children.exists() else []
        child = int(found[0]) if found else None
        time.sleep(0.05)
    time.sleep(1.0)  # the child is in xatlas, tied to its parent
    parent.send_signal(signal.SIGKILL)
    parent.wait()
    deadline = time.monotonic() + 10
    while Path(f"/proc/{child}").exists() and Path(f"/proc/{child}/stat").read_text().split()[2] != "Z":
        assert time.monotonic() < deadline, "the unwrapper outlived its parent"
        time.sleep(0.05)
    assert list(scratch.iterdir()) == []


@pytest.mark.skipif(os.name == "nt", reason="leftovers are told by their process id, which Windows cannot probe")
@pytest.mark.parametrize("length", [8, 251], ids=["short-name", "name-at-the-limit"])
def test_only_the_leftovers_of_ended_processes_are_removed(tmp_path, length):
    """A name at the limit (255 bytes with .png) leaves no room for a temporary name: a digest stands for it."""
    target = tmp_path / ("n" * length + ".png")
    ended = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    dead, alive = int(ended.stdout), os.getppid()
    write_png(target, np.zeros((4, 4, 3), np.uint8))
    names = {}
    for pid in (dead, alive):  # what a kill leaves, named as the writer names it
        with mock.patch("os.getpid", return_value=pid):
            names[pid] = _temporary(target).name
    assert all(len(name.encode()) <= 255 and PART in name for name in names.values())
    check_output(target)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([target.name, names[alive]])
    os.unlink(tmp_path / names[alive])
