"""docs/img/loss_base.png: the shipped base generator's three training runs as one loss curve.

Run 1 (out/train_base, 3000 steps, EG3D's mapping rate), run 2 (out/train_base2, its first 1200 steps,
the mapping's rate raised 100x) and run 3 (out/train_base3, 1700 steps), their steps laid end to end.
Run: .venv/bin/python scripts/plot_base_history.py [OUT_DIR]
"""

import json
import sys
from pathlib import Path

from nfe_engine.training.loop import loss_curve_png

RUNS = (("train_base", None), ("train_base2", 1200), ("train_base3", None))


def main() -> None:
    out = Path(sys.argv[1] if len(sys.argv) > 1 else "out")
    history = out / "base_history.jsonl"
    offset = 0
    with open(history, "w") as f:
        for run, until in RUNS:
            last = 0
            for line in open(out / run / "log.jsonl"):
                record = json.loads(line)
                if until and record["step"] > until:
                    break
                last = record["step"]
                f.write(json.dumps({**record, "step": record["step"] + offset}) + "\n")
            offset += last
    loss_curve_png(history, Path(__file__).resolve().parent.parent / "docs" / "img" / "loss_base.png")
    print(f"{offset} steps")


if __name__ == "__main__":
    main()
