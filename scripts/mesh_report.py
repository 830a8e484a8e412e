"""Mesh figures for docs/mesh.md (results/mesh_report.json) and the picture docs/img/meshes.png, with the default model.

For held-out heads (seeds 900003, 900011, 900020; truncation 1, so the world's head of the same seed
is the truth): Chamfer distance between the model's mesh and the oracle's surface, as a fraction of
the oracle head's height (skin, face parts, hair and hat; not the shoulders); PSNR between a render of
the textured mesh and the neural render at three views none of the bake views coincide with, on the
pixels where both are opaque; watertightness and UV coverage.
Chamfer points are the surface points cameras see (depth unprojected from 39 views: yaw -90..90 in
15 deg steps at pitch -20, 0, 20) in the front half (z > 0) and inside the box the mesh is cut to:
the oracle's scene goes on below the box (cloth) and inside the head (mouth cavity), which no mesh
of the box's visible surface can match. PSNR leaves out the neural render's soft rim (opacity < 0.95),
where it blends into the backdrop and the mesh has a hard edge.
Run: .venv/bin/python scripts/mesh_report.py [--model PATH] [--json results/mesh_report.json]
"""

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from nfe_engine.camera import Camera
from nfe_engine.engine import Engine
from nfe_engine.evaluation.bench import _chamfer
from nfe_engine.formats.image_io import write_png
from nfe_engine.labels import label_index
from nfe_engine.mesh.grid import EG3D_TRIM
from nfe_engine.mesh.render import render_mesh
from nfe_engine.rendering.raster import rasterize
from nfe_engine.rendering.rays import pixel_rays
from nfe_engine.synthetic.world import SyntheticWorld

SEEDS = (900_003, 900_011, 900_020)
VIEWS = ((20.0, 10.0), (-40.0, -5.0), (45.0, 15.0))
SIZE = 128


HEAD_LABELS = ("skin", "brow", "eye", "nose", "mouth", "lip", "ear", "hair", "hat")
CHAMFER_VIEWS = [(float(yaw), pitch) for pitch in (-20.0, 0.0, 20.0) for yaw in range(-90, 91, 15)]


def _visible_points(vertices, faces, box: float, size: int = 192) -> np.ndarray:
    """Surface points (N, 3) the CHAMFER_VIEWS see, in the front half and inside the cut box |x| < box."""
    v = torch.from_numpy(np.asarray(vertices, np.float32))
    f = torch.from_numpy(np.asarray(faces, np.int64))
    points = []
    for yaw, pitch in CHAMFER_VIEWS:
        cam = Camera.orbit(yaw, pitch)
        c2w, k = torch.from_numpy(cam.cam2world).float(), torch.from_numpy(cam.intrinsics).float()
        frag = rasterize(v, f, c2w, k, size)
        origins, dirs = pixel_rays(c2w[None], k[None], size)
        hit = (frag.triangle >= 0).reshape(-1)
        points.append((origins[0][hit] + dirs[0][hit] * frag.depth.reshape(-1)[hit][:, None]).numpy())
    pts = np.concatenate(points)
    return pts[(np.abs(pts) < box).all(1) & (pts[:, 2] > 0)]


def _head_height(scene) -> float:
    labels = scene.labels.numpy()
    head = np.isin(labels, [label_index(n) for n in HEAD_LABELS])
    v = scene.vertices.numpy()[np.unique(scene.faces.numpy()[head])]
    return float(v[:, 1].max() - v[:, 1].min())


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", default="default")
    ap.add_argument("--json", default=None)
    ap.add_argument("--picture", default=str(Path(__file__).resolve().parent.parent / "docs" / "img" / "meshes.png"))
    args = ap.parse_args()
    engine = Engine.load(args.model)
    world = SyntheticWorld()
    rows, report = [], []
    box = engine.cfg.rendering.box_warp * (0.5 - EG3D_TRIM) - 0.004  # inside the trimmed border
    for seed in SEEDS:
        face = engine.generate(seed=seed, truncation=1.0)
        mesh = engine.mesh(face, 256, 2048)
        scene = world.scenes([world.params(seed=seed)])[0]
        chamfer = _chamfer(
            _visible_points(mesh.vertices, mesh.faces, box),
            _visible_points(scene.vertices.numpy(), scene.faces.numpy(), box),
        )
        psnrs, row = [], []
        for yaw, pitch in VIEWS:
            cam = Camera.orbit(yaw, pitch)
            neural = engine.render(face, cam, SIZE, ("rgb", "opacity"), jitter=False)
            textured = render_mesh(mesh, cam, SIZE)
            both = (neural["opacity"] > 0.95) & (textured["coverage"] > 0.99)
            psnrs.append(float(-10 * np.log10(((textured["rgb"] - neural["rgb"]) ** 2)[both].mean())))
            plain = render_mesh(mesh, cam, SIZE, background=1.0, textured=False)
            row += [neural["rgb"], plain["rgb"], textured["rgb"]]
        rows.append(np.concatenate(row, axis=1))
        report.append(
            {
                "seed": seed,
                "chamfer_over_head_height": chamfer / _head_height(scene),
                "psnr_textured_vs_neural": psnrs,
                "watertight": mesh.stats["watertight"],
                "uv_coverage": mesh.stats["uv_coverage"],
                "faces": mesh.stats["faces"],
                "seconds": mesh.stats["seconds"],
                "level": mesh.stats["level"],
            }
        )
    write_png(args.picture, np.concatenate(rows, axis=0).astype(np.float32))
    text = json.dumps(report, indent=1)
    if args.json:
        Path(args.json).write_text(text)
    print(text)


if __name__ == "__main__":
    main()
