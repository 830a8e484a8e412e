"""What the hostile-input cases share: running a command as a user would, a real tiny disk, and the checks
every case makes (exit code 2, exactly one line on stderr, no traceback, old files byte for byte, no
temporary file left)."""

from __future__ import annotations

import contextlib
import errno
import os
import resource
import shutil
import struct
import subprocess
import sys
import zlib
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from nfe_engine.cli import main
from nfe_engine.formats.atomic import PART

TINY = ["--model", "init:tiny"]


@dataclass
class Refusal:
    code: int
    stdout: str
    stderr: str

    def assert_one_line(self, *needles: str) -> str:
        """Exit 2, one line on stderr naming each of `needles`, no traceback; returns the line."""
        lines = self.stderr.strip().splitlines()
        assert self.code == 2, (self.code, self.stderr[-2000:])
        assert len(lines) == 1, self.stderr[-2000:]
        assert "Traceback" not in self.stderr and "Exception ignored" not in self.stderr
        for needle in needles:
            assert needle in lines[0], (needle, lines[0])
        return lines[0]


@pytest.fixture
def nfe(capsys):
    """`nfe ARGS...` in this process (as `python -m nfe_engine` runs it): exit code, stdout, stderr.
    Anything but an NFEError escapes `main` and fails the case, as a traceback would."""

    def run(*args) -> Refusal:
        capsys.readouterr()
        code = main([str(a) for a in args])
        out = capsys.readouterr()
        return Refusal(code, out.out, out.err)

    return run


def cut_writes_short(monkeypatch) -> list[int]:
    """The first write over 4 KiB writes half and every later one fails with ENOSPC, as write(2) does on a
    disk that fills; -> the file descriptors cut short (empty if no write was that large)."""
    write, short = os.write, []

    def half(fd, data):
        if short:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        if len(data) > 4096:
            short.append(fd)
            return write(fd, data[: len(data) // 2])
        return write(fd, data)

    monkeypatch.setattr(os, "write", half)
    return short


def snapshot(folder: Path) -> dict[str, bytes]:
    """Every file below `folder` (relative name -> bytes): what must be the same after a refusal."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def leftovers(folder: Path) -> list[str]:
    return [str(p) for p in folder.rglob(f"*{PART}*")]


def old_files(folder: Path, *names: str) -> dict[str, bytes]:
    """Old outputs to be overwritten: random bytes, so that a byte changed shows."""
    rng = np.random.default_rng(len(names))
    for name in names:
        (folder / name).parent.mkdir(parents=True, exist_ok=True)
        (folder / name).write_bytes(rng.bytes(700))
    return snapshot(folder)


@pytest.fixture(scope="session")
def face_file(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("inputs") / "face.nfe"
    assert main(["generate", *TINY, "--seed", "3", "--out", str(path)]) == 0
    return path


@pytest.fixture(scope="session")
def photo_file(tmp_path_factory) -> Path:
    from nfe_engine.formats.image_io import write_png

    path = tmp_path_factory.mktemp("inputs") / "photo.png"
    write_png(path, np.random.default_rng(0).random((128, 128, 3)).astype(np.float32))
    return path


MOUNT_REASON = "a real tmpfs needs root and mount(8) (mount -t tmpfs); the simulated cases cover this machine"


def mount_tmpfs(path: Path, options: str) -> bool:
    path.mkdir(parents=True, exist_ok=True)
    if not hasattr(os, "geteuid") or os.geteuid() != 0 or not shutil.which("mount"):
        return False
    mount = ["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(path)]
    return subprocess.run(mount, capture_output=True).returncode == 0


class Disk:
    """A tmpfs of 256 KiB, filled on request to leave `leave` bytes free."""

    def __init__(self, path: Path):
        self.path = path

    def fill(self, leave: int) -> None:
        stat = os.statvfs(self.path)
        free = stat.f_bavail * stat.f_frsize
        with open(self.path / "filler", "wb") as f:
            f.write(b"\0" * max(0, free - leave))
        stat = os.statvfs(self.path)
        assert stat.f_bavail * stat.f_frsize == leave


@pytest.fixture
def small_disk(tmp_path):
    disk = tmp_path / "disk"
    if not mount_tmpfs(disk, "size=256k"):
        pytest.skip(MOUNT_REASON)
    try:
        yield Disk(disk)
    finally:
        subprocess.run(["umount", "-l", str(disk)], capture_output=True)


@pytest.fixture(scope="module")
def read_only_folder(tmp_path_factory):
    """A read-only filesystem (chmod does not stop root) holding an old file: a tmpfs remounted read-only."""
    folder = tmp_path_factory.mktemp("ro") / "ro"
    if not mount_tmpfs(folder, "size=64k"):
        pytest.skip(MOUNT_REASON)
    (folder / "old.png").write_bytes(b"old")
    subprocess.run(["mount", "-o", "remount,ro", str(folder)], check=True, capture_output=True)
    try:
        yield folder
    finally:
        subprocess.run(["umount", "-l", str(folder)], capture_output=True)


def sphere_mesh(make=SimpleNamespace):
    """A small textured mesh with HeadMesh's fields (an icosphere, UVs from x and y, a random 128² texture:
    a PNG of ~50 KB); `make` builds it (a HeadMesh, or a namespace where torch need not be imported)."""
    import trimesh

    sphere = trimesh.creation.icosphere(subdivisions=2)
    n, rng = len(sphere.vertices), np.random.default_rng(0)
    return make(
        vertices=np.asarray(sphere.vertices, np.float32),
        faces=np.asarray(sphere.faces, np.int64),
        normals=np.asarray(sphere.vertex_normals, np.float32),
        uvs=(np.asarray(sphere.vertices[:, :2], np.float32) + 1) / 2,
        texture=rng.random((128, 128, 3)).astype(np.float32),
        label_texture=rng.integers(0, 15, (128, 128)).astype(np.uint8),
        vertex_colours=np.full((n, 3), 0.25, np.float32),
        vertex_labels=np.full(n, 3, np.uint8),
    )


@pytest.fixture(scope="session")
def head_mesh():
    from nfe_engine.mesh.extract import HeadMesh

    return sphere_mesh(HeadMesh)


MEMORY_HEADROOM = 3 * 2**30  # what a refused case may allocate on top of the process's address space


@contextlib.contextmanager
def memory_cap(headroom: int = MEMORY_HEADROOM):
    """The address space capped at what the process holds plus `headroom` (RLIMIT_AS, soft limit, restored
    after): a blind allocation of a hostile file's gigabytes fails (MemoryError, a RuntimeError: not an
    NFEError, so the case fails) instead of swapping the machine."""
    soft, hard = resource.getrlimit(resource.RLIMIT_AS)
    with open("/proc/self/status") as f:
        size = next(int(line.split()[1]) * 1024 for line in f if line.startswith("VmSize:"))
    cap = size + headroom if hard == resource.RLIM_INFINITY else min(size + headroom, hard)
    resource.setrlimit(resource.RLIMIT_AS, (cap, hard))
    try:
        yield
    finally:
        resource.setrlimit(resource.RLIMIT_AS, (soft, hard))


def capped_cli(*args, headroom: int = 2 * 2**30, cwd=None) -> Refusal:
    """`python -m nfe_engine ARGS...` in a child whose address space is capped (RLIMIT_AS, set in the child
    before it starts): what a user's shell would see."""

    def cap():
        resource.setrlimit(resource.RLIMIT_AS, (CHILD_ADDRESS_SPACE + headroom, resource.RLIM_INFINITY))

    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    done = subprocess.run(
        [sys.executable, "-m", "nfe_engine", *map(str, args)],
        capture_output=True,
        text=True,
        preexec_fn=cap,
        env=env,
        cwd=cwd,
        timeout=120,
    )
    return Refusal(done.returncode, done.stdout, done.stderr)


CHILD_ADDRESS_SPACE = 6 * 2**30  # what a CLI process that has imported torch maps before its work (measured: ~4 GiB)


def png_header(width: int, height: int, channels: int = 3) -> bytes:
    """A PNG whose header says `width` x `height` with a few bytes of pixel data: a file of 60 bytes that
    claims gigabytes, which a reader must refuse from its header."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    colour = {1: 0, 3: 2, 4: 6}[channels]
    ihdr = struct.pack(">IIBBBBB", width, height, 8, colour, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\0" * 64)) + chunk(b"IEND", b"")
