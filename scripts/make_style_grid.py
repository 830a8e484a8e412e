"""docs/img/style_grid.png: the paper's style map with the default model -- rows keep their geometry,
columns give their appearance (the diagonal is each face as it is). Held-out seeds, frontal-ish view.
Run: .venv/bin/python scripts/make_style_grid.py [--model PATH]
"""

import argparse
from pathlib import Path

import numpy as np

from nfe_engine.camera import Camera
from nfe_engine.engine import Engine
from nfe_engine.formats.image_io import write_png

SEEDS = (900_003, 900_011, 900_020, 900_032, 900_047)
SIZE = 128


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", default="default")
    ap.add_argument("--out", default=str(Path(__file__).resolve().parent.parent / "docs" / "img" / "style_grid.png"))
    args = ap.parse_args()
    engine = Engine.load(args.model)
    faces = [engine.generate(seed=s, truncation=1.0) for s in SEEDS]
    cam = Camera.orbit(15.0, 5.0)
    gap = np.ones((SIZE, 4, 3))
    rows = []
    for geometry in faces:
        cells = []
        for donor in faces:
            cells += [engine.render(engine.style(geometry, donor), cam, SIZE, ("rgb",), jitter=False)["rgb"], gap]
        rows += [np.concatenate(cells[:-1], axis=1), np.ones((4, (SIZE + 4) * len(faces) - 4, 3))]
    write_png(args.out, np.concatenate(rows[:-1], axis=0).astype(np.float32))
    print(args.out)


if __name__ == "__main__":
    main()
