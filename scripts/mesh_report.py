"""Mesh figures for docs/mesh.md and the picture docs/img/meshes.png, with the default model.

For held-out heads (seeds 900003, 900011, 900020; truncation 1, so the world's head of the same seed
is the truth): Chamfer distance between the model's mesh and the oracle's surface (points sampled on
both, the part the cameras see: the oracle's front half, z > 0), as a fraction of the oracle head's
height; PSNR between a render of the textured mesh and the neural render at three views none of the
bake views coincide with (on pixels both cover); watertightness and UV coverage.
Run: .venv/bin/python scripts/mesh_report.py [--model PATH] [--json out.json]
"""

import argparse
import json
from pathlib import Path

import numpy as np
import trimesh

from nfe_engine.bench import _chamfer
from nfe_engine.camera import Camera
from nfe_engine.engine import Engine
from nfe_engine.image_io import write_png
from nfe_engine.mesh.render import render_mesh
from nfe_engine.synthetic.world import SyntheticWorld

SEEDS = (900_003, 900_011, 900_020)
VIEWS = ((20.0, 10.0), (-40.0, -5.0), (45.0, 15.0))
SIZE = 128


def _front_points(vertices, faces, count=20000):
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    pts, _ = trimesh.sample.sample_surface(mesh, count * 2, seed=0)
    return pts[pts[:, 2] > 0][:count]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", default="default")
    ap.add_argument("--json", default=None)
    ap.add_argument("--picture", default=str(Path(__file__).resolve().parent.parent / "docs" / "img" / "meshes.png"))
    args = ap.parse_args()
    engine = Engine.load(args.model)
    world = SyntheticWorld()
    rows, report = [], []
    for seed in SEEDS:
        face = engine.generate(seed=seed, truncation=1.0)
        mesh = engine.mesh(face, 256, 2048)
        scene = world.scenes([world.params(seed=seed)])[0]
        ov = scene.vertices.numpy()
        height = float(ov[:, 1].max() - ov[:, 1].min())
        chamfer = _chamfer(_front_points(mesh.vertices, mesh.faces), _front_points(ov, scene.faces.numpy()))
        psnrs, row = [], []
        for yaw, pitch in VIEWS:
            cam = Camera.orbit(yaw, pitch)
            neural = engine.render(face, cam, SIZE, ("rgb", "opacity"), jitter=False)
            textured = render_mesh(mesh, cam, SIZE)
            both = (neural["opacity"] > 0.5) & (textured["coverage"] > 0.5)
            psnrs.append(float(-10 * np.log10(((textured["rgb"] - neural["rgb"]) ** 2)[both].mean())))
            plain = render_mesh(mesh, cam, SIZE, background=1.0, textured=False)
            row += [neural["rgb"], plain["rgb"], textured["rgb"]]
        rows.append(np.concatenate(row, axis=1))
        report.append({"seed": seed, "chamfer_over_height": chamfer / height, "psnr_textured_vs_neural": psnrs,
                       "watertight": mesh.stats["watertight"], "uv_coverage": mesh.stats["uv_coverage"],
                       "faces": mesh.stats["faces"], "seconds": mesh.stats["seconds"], "level": mesh.stats["level"]})
    write_png(args.picture, np.concatenate(rows, axis=0).astype(np.float32))
    text = json.dumps(report, indent=1)
    if args.json:
        Path(args.json).write_text(text)
    print(text)


if __name__ == "__main__":
    main()
