"""docs/img/synthetic_gallery.png: synthetic heads (rows: seeds) from three views, each RGB beside its label map.

Run: .venv/bin/python scripts/make_synthetic_gallery.py
"""

from pathlib import Path

import numpy as np

from nfe_engine.camera import Camera
from nfe_engine.formats.image_io import colourise_labels, write_png
from nfe_engine.synthetic.world import SyntheticWorld

SEEDS = (0, 1, 2, 5, 6, 7)
VIEWS = ((-35.0, 5.0), (0.0, 0.0), (35.0, -5.0))
SIZE = 160


def main() -> None:
    world = SyntheticWorld()
    params = [world.params(seed=s) for s in SEEDS]
    columns = []
    for yaw, pitch in VIEWS:
        out = world.render(params, [Camera.orbit(yaw, pitch)] * len(params), SIZE)
        columns.append(np.concatenate(list(out["rgb"]), axis=0))
        columns.append(np.concatenate([colourise_labels(labels) / 255.0 for labels in out["labels"]], axis=0))
        columns.append(np.ones((SIZE * len(SEEDS), 6, 3)))  # gap between views
    image = np.concatenate(columns[:-1], axis=1)
    path = Path(__file__).resolve().parent.parent / "docs" / "img" / "synthetic_gallery.png"
    write_png(path, image.astype(np.float32))
    print(path)


if __name__ == "__main__":
    main()
