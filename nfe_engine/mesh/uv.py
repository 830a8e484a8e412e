"""UV atlases with xatlas, contained: it runs in a child process (`python -m nfe_engine.mesh.uv`; it
can crash on some closed meshes and is slow on bumpy, dense ones), on a mesh decimated to a face
budget first (~10k faces unwrap in about a second, 44k take 16-52 s).

The mesh and the atlas travel through the child's stdin and stdout (no temporary folder to leave behind),
and the child is tied to its parent: on Linux the kernel ends it when the parent ends (PR_SET_PDEATHSIG),
so a killed command leaves no unwrapper running.
"""

from __future__ import annotations

import contextlib
import io
import os
import subprocess
import sys

import numpy as np
import trimesh

from ..errors import NFEError


def _parametrize(verts: np.ndarray, faces: np.ndarray, resolution: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    import xatlas

    atlas = xatlas.Atlas()
    atlas.add_mesh(verts, faces)
    pack = xatlas.PackOptions()
    pack.resolution = resolution
    pack.padding = max(2, resolution // 256)
    atlas.generate(pack_options=pack)
    vmapping, indices, uvs = atlas[0]
    return vmapping.astype(np.int64), indices.astype(np.int64), uvs.astype(np.float32)


def unwrap(
    mesh: trimesh.Trimesh, texture_size: int = 2048, timeout: float = 300.0
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """-> vertices (V', 3) (split along seams), faces (F, 3), uvs (V', 2) in [0, 1] (v up), vmapping (V',)
    index of each new vertex in `mesh.vertices`."""
    verts = np.ascontiguousarray(mesh.vertices, np.float32)
    faces = np.ascontiguousarray(mesh.faces, np.uint32)
    request = io.BytesIO()
    np.savez(request, verts=verts, faces=faces, size=np.int64(texture_size))
    try:
        proc = subprocess.run(
            [sys.executable, "-m", "nfe_engine.mesh.uv", str(os.getpid())],
            input=request.getvalue(),
            capture_output=True,
            timeout=timeout,
            check=False,
        )
    except subprocess.TimeoutExpired as exc:  # subprocess.run has killed the child
        raise NFEError(
            f"UV unwrapping did not finish in {timeout:.0f} s ({len(faces)} faces); lower the face budget (--uv-faces)"
        ) from exc
    atlas = None
    if proc.returncode == 0:
        with contextlib.suppress(ValueError, OSError, EOFError):
            atlas = np.load(io.BytesIO(proc.stdout))
    if atlas is None or not {"vmapping", "indices", "uvs"} <= set(atlas.files):
        raise NFEError(
            f"the UV unwrapper (xatlas) failed on this mesh ({len(faces)} faces, exit {proc.returncode}); "
            f"try another --uv-faces budget. {proc.stderr.decode(errors='replace').strip()[-300:]}"
        )
    return verts[atlas["vmapping"]], atlas["indices"], atlas["uvs"], atlas["vmapping"]


def _tie_to_parent(parent: int) -> None:
    """End this child when its parent ends (Linux: PR_SET_PDEATHSIG = SIGKILL), and at once if the parent
    ended before the tie was made. Elsewhere the child ends at its next write to the closed pipe."""
    if sys.platform.startswith("linux"):
        import ctypes
        import signal

        PR_SET_PDEATHSIG = 1
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL)
    if os.getppid() != parent:
        os._exit(1)


if __name__ == "__main__":  # the child: python -m nfe_engine.mesh.uv PARENT_PID < mesh.npz > atlas.npz
    _tie_to_parent(int(sys.argv[1]))
    data = np.load(io.BytesIO(sys.stdin.buffer.read()))
    vm, ix, uv = _parametrize(data["verts"], data["faces"], int(data["size"]))
    atlas = io.BytesIO()
    np.savez(atlas, vmapping=vm, indices=ix, uvs=uv)
    sys.stdout.buffer.write(atlas.getvalue())
