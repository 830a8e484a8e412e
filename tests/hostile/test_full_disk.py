"""A full disk: the command refuses in one line that names the file and says the disk is full; the old
files are byte for byte as they were and no temporary file is left.

Real: a 256 KiB tmpfs (where this machine lets one be mounted) filled to leave 0 bytes (the check before
the work refuses), 4 KiB (room for the check, not for the output: the write fails) or 16 KiB (the write
fails part way). Simulated, everywhere: fsync reports ENOSPC or EDQUOT (as filesystems that allocate
late do), or a write writes half and then fails (a short write).
"""

from __future__ import annotations

import errno
import os
from types import SimpleNamespace

import pytest

from nfe_engine.errors import NFEError
from nfe_engine.formats.model_file import save_model
from nfe_engine.mesh.export import companions, export
from nfe_engine.model.config import preset
from nfe_engine.model.generator import TriPlaneGenerator

from .conftest import TINY, Refusal, cut_writes_short, leftovers, old_files, snapshot

pytestmark = pytest.mark.filterwarnings("error::pytest.PytestUnraisableExceptionWarning")  # "Exception ignored"


def _mesh_case(suffix):
    def case(folder, inputs):
        path = folder / f"head{suffix}"
        names = [path.name, *(p.name for p in companions(path).values())]
        return (lambda: export(inputs.mesh, path)), names

    return case


def _model(folder, inputs):
    return (lambda: save_model(folder / "model.safetensors", TriPlaneGenerator(preset("tiny")))), ["model.safetensors"]


RENDER = ["--size", "128", "--no-jitter"]
CASES = {  # name -> (folder, inputs) -> (what to run: CLI arguments or a call, the outputs it writes)
    "generate": lambda d, i: (["generate", *TINY, "--out", d / "keep.nfe"], ["keep.nfe"]),
    "render": lambda d, i: (
        ["render", i.face, *TINY, "--size", "256", "--no-jitter", "--out", d / "keep.png"],
        ["keep.png"],
    ),
    "render_all": lambda d, i: (
        ["render", i.face, *TINY, *RENDER, "--out", d / "a.png", "--raw", d / "r.png"]
        + ["--labels", d / "l.png", "--depth", d / "d.exr"],
        ["a.png", "r.png", "l.png", "d.exr"],
    ),
    "render_large": lambda d, i: (
        ["render", i.face, *TINY, "--size", "512", "--out", d / "big.png"],
        ["big.png"],
    ),
    "style": lambda d, i: (["style", i.face, "--appearance", i.face, *TINY, "--out", d / "s.nfe"], ["s.nfe"]),
    "segment": lambda d, i: (["segment", i.photo, "--out", d / "seg.png"], ["seg.png"]),
    "synth": lambda d, i: (
        ["synth", "--out", d / "s", "--size", "128"],
        ["s/rgb.png", "s/labels.png", "s/depth.exr", "s/params.json"],
    ),
    "mesh_glb": _mesh_case(".glb"),
    "mesh_obj": _mesh_case(".obj"),
    "mesh_ply": _mesh_case(".ply"),
    "model": _model,
}
# the cases whose outputs cannot fit in 4 KiB, and those that cannot fit in 16 KiB (render: 9.6 KB, render_large: 23 KB)
OVER_4K = [name for name in CASES if name != "segment"]
OVER_16K = ["render_all", "render_large", "synth", "mesh_glb", "mesh_obj", "model"]
REAL = [(name, 0) for name in CASES] + [(name, 4096) for name in OVER_4K] + [(name, 16384) for name in OVER_16K]
SHORT_WRITES = ["generate", "style", "mesh_glb", "mesh_obj", "model"]  # written by our own checked writes


@pytest.fixture
def inputs(face_file, photo_file, head_mesh):
    return SimpleNamespace(face=face_file, photo=photo_file, mesh=head_mesh)


def attempt(run, nfe) -> Refusal:
    if isinstance(run, list):
        return nfe(*run)
    try:
        run()
    except NFEError as exc:  # as the CLI prints it
        return Refusal(2, "", f"nfe: error: {exc}\n")
    return Refusal(0, "", "")


def assert_refused(folder, before, refusal, outputs, needle="the disk is full"):
    line = refusal.assert_one_line(needle)
    assert any(name.split("/")[-1] in line for name in outputs), line
    assert snapshot(folder) == before
    assert leftovers(folder) == []


@pytest.mark.parametrize("name,leave", REAL, ids=[f"{n}-{leave // 1024}KiB-free" for n, leave in REAL])
def test_a_real_full_disk_keeps_the_old_files(small_disk, inputs, nfe, name, leave):
    run, outputs = CASES[name](small_disk.path, inputs)
    old_files(small_disk.path, *outputs)
    small_disk.fill(leave)
    before = snapshot(small_disk.path)
    assert_refused(small_disk.path, before, attempt(run, nfe), outputs)


FSYNC = [(name, errno.ENOSPC) for name in CASES] + [(name, errno.EDQUOT) for name in ("generate", "render_all")]
SAID = {errno.ENOSPC: "the disk is full", errno.EDQUOT: "the disk quota is used up"}


@pytest.mark.parametrize("name,code", FSYNC, ids=[f"{n}-{errno.errorcode[c]}" for n, c in FSYNC])
def test_a_disk_full_at_fsync_keeps_the_old_files(tmp_path, inputs, nfe, monkeypatch, name, code):
    run, outputs = CASES[name](tmp_path, inputs)
    before = old_files(tmp_path, *outputs)

    def full(fd):
        raise OSError(code, os.strerror(code))

    monkeypatch.setattr(os, "fsync", full)
    assert_refused(tmp_path, before, attempt(run, nfe), outputs, SAID[code])


@pytest.mark.parametrize("name", SHORT_WRITES)
def test_a_short_write_is_a_full_disk(tmp_path, inputs, nfe, monkeypatch, name):
    """Writes larger than the check's block write half, then the disk is full (what write(2) does)."""
    run, outputs = CASES[name](tmp_path, inputs)
    before = old_files(tmp_path, *outputs)
    short = cut_writes_short(monkeypatch)
    assert_refused(tmp_path, before, attempt(run, nfe), outputs)
    assert short, "no write was cut short"
