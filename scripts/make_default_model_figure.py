"""docs/img/default_model.png: the embedded default model against the synthetic world it was trained on.

Rows: seeds (held-out heads the model never saw). For each of three views: the world's render (truth),
the model's super-resolved render and the label mask its geometry decoder renders.
Run: .venv/bin/python scripts/make_default_model_figure.py [--model PATH]
"""

import argparse
from pathlib import Path

import numpy as np

from nfe_engine.camera import Camera
from nfe_engine.engine import Engine
from nfe_engine.formats.image_io import colourise_labels, write_png
from nfe_engine.synthetic.world import SyntheticWorld

SEEDS = (900_003, 900_011, 900_020, 900_032, 900_047)
VIEWS = ((-30.0, 5.0), (0.0, 0.0), (30.0, -5.0))
SIZE = 128


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", default="default")
    ap.add_argument("--out", default=str(Path(__file__).resolve().parent.parent / "docs" / "img" / "default_model.png"))
    args = ap.parse_args()
    engine = Engine.load(args.model)
    world = SyntheticWorld()
    faces = [engine.generate(seed=s, truncation=1.0) for s in SEEDS]
    columns = []
    for yaw, pitch in VIEWS:
        cam = Camera.orbit(yaw, pitch)
        truth = world.render([world.params(seed=s) for s in SEEDS], [cam] * len(SEEDS), SIZE)["rgb"]
        outs = [engine.render(f, cam, SIZE, ("rgb", "labels"), jitter=False) for f in faces]
        columns.append(np.concatenate(list(truth), axis=0))
        columns.append(np.concatenate([o["rgb"] for o in outs], axis=0))
        columns.append(np.concatenate([colourise_labels(o["labels"]) / 255.0 for o in outs], axis=0))
        columns.append(np.ones((SIZE * len(SEEDS), 6, 3)))
    write_png(args.out, np.concatenate(columns[:-1], axis=1).astype(np.float32))
    print(args.out)


if __name__ == "__main__":
    main()
