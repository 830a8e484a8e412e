"""docs/img/loss_base.png and loss_nfe.png: each shipped stage's training runs as one loss curve.

Stage 1 (base): run 1 (out/train_base, 3000 steps, EG3D's mapping rate), run 2 (out/train_base2, its
first 1200 steps, the mapping's rate raised 100x), run 3 (out/train_base3, 1700 steps) and run 4
(out/train_base4, 2866 steps). Stage 2 (nfe): run 1 (out/train_nfe2, 800 steps) and run 2
(out/train_nfe3, 993 steps of a 1200-step schedule from its weights) on base run 3, run 3 (out/train_nfe4, 1182 steps from
run 2's weights) and run 4 (out/train_nfe5, 1200 steps from run 3's weights, the first taught by the Θ of 0.901) on base run 4.
Steps are laid end to end.
Run: .venv/bin/python scripts/plot_history.py [base|nfe|all] [OUT_DIR]
"""

import json
import sys
from pathlib import Path

from nfe_engine.training.loop import loss_curve_png

RUNS = {
    "base": (("train_base", None), ("train_base2", 1200), ("train_base3", None), ("train_base4", None)),
    "nfe": (("train_nfe2", None), ("train_nfe3", None), ("train_nfe4", None), ("train_nfe5", None)),
}


def plot(stage: str, out: Path) -> int:
    history = out / f"{stage}_history.jsonl"
    offset = 0
    with open(history, "w") as f:
        for run, until in RUNS[stage]:
            last = 0
            for line in open(out / run / "log.jsonl"):
                record = json.loads(line)
                if until and record["step"] > until:
                    break
                last = record["step"]
                f.write(json.dumps({**record, "step": record["step"] + offset}) + "\n")
            offset += last
    loss_curve_png(history, Path(__file__).resolve().parent.parent / "docs" / "img" / f"loss_{stage}.png")
    return offset


def main() -> None:
    stage = sys.argv[1] if len(sys.argv) > 1 else "all"
    out = Path(sys.argv[2] if len(sys.argv) > 2 else "out")
    for s in RUNS if stage == "all" else (stage,):
        print(f"{s}: {plot(s, out)} steps")


if __name__ == "__main__":
    main()
