"""docs/img/loss_base.png and loss_nfe.png: each shipped stage's training runs as one loss curve.

Each run's log (log.jsonl of its run folder) is kept in docs/training_logs/<run>.jsonl; the ship
script copies the shipped pair's there. Runs whose logs were lost with their machine (base runs 1-4,
stage 2 runs 1-4: docs/img/loss_base.png and docs/img/loss_nfe_runs1-4.png show them) still take
their place: their step counts are known, so later runs sit at their true step.

Stage 1 (base): run 1 (train_base, 3000 steps, EG3D's mapping rate), run 2 (train_base2, its first
1200 steps, the mapping's rate raised 100x), run 3 (train_base3, 1700 steps), run 4 (train_base4,
2866 steps). Stage 2 (nfe): run 1 (train_nfe2, 800 steps) and run 2 (train_nfe3, 993 of 1200 steps)
on base run 3; run 3 (train_nfe4, 1182 steps), run 4 (train_nfe5, 1200 steps, the first taught by the
Θ of 0.901) and run 5 (train_nfe6, the first under bf16 autocast) on base run 4.
Run: .venv/bin/python scripts/plot_history.py [base|nfe|all]
"""

import json
import sys
import tempfile
from pathlib import Path

from nfe_engine.training.loop import loss_curve_png

DOCS = Path(__file__).resolve().parent.parent / "docs"
LOGS = DOCS / "training_logs"
# (run, last step plotted (None: all), its steps where the log is lost)
RUNS = {
    "base": (("train_base", None, 3000), ("train_base2", 1200, 1200), ("train_base3", None, 1700), ("train_base4", None, 2866),
             ("train_base5", None, None)),
    "nfe": (("train_nfe2", None, 800), ("train_nfe3", None, 993), ("train_nfe4", None, 1182), ("train_nfe5", None, 1200),
            ("train_nfe6", None, None), ("train_nfe7", None, None),
            ("train_nfe8", None, None), ("train_nfe9", None, None), ("train_nfe10", None, None),
            ("train_nfe11", None, None), ("train_nfe12", None, None)),
}


def plot(stage: str) -> tuple[int, list[str]]:
    """Writes docs/img/loss_<stage>.png unless no run's log is kept; -> (steps in all, runs drawn)."""
    offset, drawn = 0, []
    with tempfile.TemporaryDirectory() as tmp:
        history = Path(tmp) / f"{stage}_history.jsonl"
        with open(history, "w") as f:
            for run, until, known_steps in RUNS[stage]:
                log = LOGS / f"{run}.jsonl"
                if not log.is_file():
                    offset += known_steps or 0
                    continue
                records = {}  # by step: a resumed sitting logs again the steps after its checkpoint, and wins
                for line in open(log):
                    try:
                        record = json.loads(line)
                    except json.JSONDecodeError:  # blank, or cut short by a killed sitting
                        continue
                    if "step" in record and not (until and record["step"] > until):
                        records = {s: r for s, r in records.items() if s < record["step"]}
                        records[record["step"]] = record
                for step, record in records.items():
                    f.write(json.dumps({**record, "step": step + offset}) + "\n")
                offset += max(records, default=0)
                drawn.append(run)
        if drawn:
            loss_curve_png(history, DOCS / "img" / f"loss_{stage}.png")
    return offset, drawn


def main() -> None:
    listed = {run for runs in RUNS.values() for run, _, _ in runs}
    unlisted = sorted(p.stem for p in LOGS.glob("*.jsonl") if p.stem not in listed)
    if unlisted:
        sys.exit(f"docs/training_logs holds {', '.join(unlisted)}, which RUNS does not place: add each to its stage in RUNS")
    stage = sys.argv[1] if len(sys.argv) > 1 else "all"
    for s in RUNS if stage == "all" else (stage,):
        steps, drawn = plot(s)
        print(f"{s}: {steps} steps; drawn: {', '.join(drawn) or 'none (picture kept)'}")


if __name__ == "__main__":
    main()
