"""docs/img/template.png: for held-out faces of the default model, one row each: the neural render | the sculpt
mesh (clay) | the template's wireframe | the textured template | jawOpen | mouthSmileLeft, all but the first
rendered by Blender with Cycles from the meshes the add-on's Import Mesh makes (scripts/template_figure_blender.py).
Run: .venv/bin/python scripts/make_template_figure.py [--seeds 900003 900011 900020]   (needs dist/*.zip: make addon)
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from nfe_engine.camera import Camera
from nfe_engine.engine import Engine
from nfe_engine.formats.image_io import read_image, write_png

ROOT = Path(__file__).resolve().parent.parent
COLUMNS = ("sculpt", "wireframe", "textured", "jawOpen", "mouthSmileLeft")
YAW, PITCH, SIZE = 25.0, 5.0, 256


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, nargs="+", default=[900_003, 900_011, 900_020])
    ap.add_argument("--out", default=str(ROOT / "docs" / "img" / "template.png"))
    args = ap.parse_args()
    zips = sorted(glob.glob(str(ROOT / "dist" / "*.zip")))
    if not zips:
        sys.exit("no dist/*.zip: run `make addon` first")
    engine = Engine.load("default")
    with tempfile.TemporaryDirectory() as folder:
        env = {**os.environ, "NFE_PYTHON": sys.executable}
        proc = subprocess.run(
            [
                sys.executable,
                str(ROOT / "scripts" / "template_figure_blender.py"),
                zips[-1],
                folder,
                str(SIZE),
                str(YAW),
                str(PITCH),
                *map(str, args.seeds),
            ],
            env=env,
            capture_output=True,
            text=True,
            check=False,
        )
        if proc.returncode:
            sys.exit(f"the Blender session failed:\n{proc.stdout[-2000:]}\n{proc.stderr[-3000:]}")
        renders = json.loads(proc.stdout.strip().splitlines()[-1])
        rows = []
        for seed in args.seeds:
            face = engine.generate(seed=seed, truncation=1.0)
            neural = engine.render(face, Camera.orbit(YAW, PITCH), SIZE, ("rgb",), jitter=False)["rgb"]
            cells = [neural] + [read_image(renders[f"{seed}_{c}"])[..., :3] / np.float32(255) for c in COLUMNS]
            rows.append(np.concatenate(cells, axis=1))
        write_png(args.out, np.concatenate(rows, axis=0).astype(np.float32))
    print(args.out)


if __name__ == "__main__":
    main()
