"""UV atlases with xatlas, contained: it runs in a child process (`python -m nfe_engine.mesh.uv`; it
can crash on some closed meshes and is slow on bumpy, dense ones), on a mesh decimated to a face
budget first (~10k faces unwrap in about a second, 44k take 16-52 s)."""

from __future__ import annotations

import subprocess
import sys
import tempfile
from pathlib import Path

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
    with tempfile.TemporaryDirectory() as tmp:
        src, dst = Path(tmp) / "in.npz", Path(tmp) / "out.npz"
        np.savez(src, verts=verts, faces=faces, size=np.int64(texture_size))
        try:
            proc = subprocess.run(
                [sys.executable, "-m", "nfe_engine.mesh.uv", str(src), str(dst)],
                capture_output=True,
                text=True,
                timeout=timeout,
                check=False,
            )
        except subprocess.TimeoutExpired as exc:
            raise NFEError(
                f"UV unwrapping did not finish in {timeout:.0f} s ({len(faces)} faces); "
                "lower the face budget (--uv-faces)"
            ) from exc
        if proc.returncode != 0 or not dst.exists():
            raise NFEError(
                f"the UV unwrapper (xatlas) failed on this mesh ({len(faces)} faces, exit {proc.returncode}); "
                f"try another --uv-faces budget. {proc.stderr.strip()[-300:]}"
            )
        out = np.load(dst)
        vmapping, indices, uvs = out["vmapping"], out["indices"], out["uvs"]
    return verts[vmapping], indices, uvs, vmapping


if __name__ == "__main__":  # the child: python -m nfe_engine.mesh.uv in.npz out.npz
    data = np.load(sys.argv[1])
    vm, ix, uv = _parametrize(data["verts"], data["faces"], int(data["size"]))
    np.savez(sys.argv[2], vmapping=vm, indices=ix, uvs=uv)
