"""The editing, inversion and photo figures of docs/editing.md, measured with a model against the oracle
(`nfe_engine/edit_eval.py` says what each number is).

Part "edits" writes results/edit_eval.json (oracle edits, inversion of held-out renders) and
docs/img/edits.png (per edit: source, its mask, the painted target, the edited mask, the edited face
from the edit camera and 30 deg to each side); part "photos" writes results/photo_inversion.json and
docs/img/inversion.png (the astronaut and Grace Hopper photos: aligned crop, inverted face at the
estimated pose and 30 deg to each side); part "paper-loss" writes results/edit_eval_paper_loss.json:
the same edits with the paper's loss and the official code's shared offset and step size (no ROI
cross-entropy, one offset for all W+ layers, Adam lr 0.02), to compare with the defaults; part "step-size" writes
results/edit_eval_step_size.json: the edits under the step sizes and loss weights `STEP_SIZES` names (how the
defaults lr 0.05, MSE 20 were chosen); part "limits" writes results/edit_eval_limits.json: per edit, the IoU
against the target of a mask that renders each ray of the neural grid (and of one twice as fine) its
cell's label fractions (`edit_eval.fraction_grid_iou`), beside the edits' IoU after twice the default steps.
The parts run as separate processes.
Run: .venv/bin/python scripts/edit_report.py [--part edits|photos|paper-loss|step-size|limits|all]
[--model default] [--quick]
"""

import argparse
import json
import time
from pathlib import Path

import numpy as np

from nfe_engine.camera import Camera
from nfe_engine.engine import Engine
from nfe_engine.evaluation.bench import sample_photo
from nfe_engine.evaluation.edit_eval import evaluate_edits, evaluate_inversion, fraction_grid_iou
from nfe_engine.evaluation.model_eval import image_psnr
from nfe_engine.formats.image_io import colourise_labels, write_png
from nfe_engine.labels import label_index

ROOT = Path(__file__).resolve().parent.parent
GAP = 4
# name -> EditConfig fields: the defaults before (the official code's lr), larger steps, heavier MSE, heavier ROI term
STEP_SIZES = {
    "lr 0.02, mse 10": {"lr": 0.02, "mse": 10.0},
    "lr 0.035, mse 10": {"lr": 0.035, "mse": 10.0},
    "lr 0.05, mse 10": {"lr": 0.05, "mse": 10.0},
    "lr 0.1, mse 10": {"lr": 0.1, "mse": 10.0},
    "lr 0.05, mse 20 (default)": {"lr": 0.05, "mse": 20.0},
    "lr 0.02, mse 10, ce_roi 3": {"lr": 0.02, "mse": 10.0, "ce_roi": 3.0},
}


def _row(cells: list[np.ndarray]) -> np.ndarray:
    size = cells[0].shape[0]
    out = []
    for c in cells:
        out += [c.astype(np.float32), np.ones((size, GAP, 3), np.float32)]
    return np.concatenate(out[:-1], axis=1)


def _stack(rows: list[np.ndarray]) -> np.ndarray:
    out = []
    for r in rows:
        out += [r, np.ones((GAP, r.shape[1], 3), np.float32)]
    return np.concatenate(out[:-1], axis=0)


def _mask(labels: np.ndarray) -> np.ndarray:
    return colourise_labels(labels).astype(np.float32) / 255


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", default="default")
    ap.add_argument("--quick", action="store_true", help="few steps: checks the script, not the figures")
    ap.add_argument(
        "--out", default=str(ROOT), help="folder the pictures (docs/img/) and JSON files (results/) go under"
    )
    ap.add_argument("--part", choices=("edits", "photos", "paper-loss", "step-size", "limits", "all"), default="all")
    args = ap.parse_args()
    out = Path(args.out)
    (out / "docs" / "img").mkdir(parents=True, exist_ok=True)
    (out / "results").mkdir(parents=True, exist_ok=True)
    engine = Engine.load(args.model)
    edit_steps = 5 if args.quick else 100
    inv = {"w_steps": 10, "wplus_steps": 5, "tune_steps": 5} if args.quick else {}
    command = f"python scripts/edit_report.py --part {args.part}" + (" --quick" if args.quick else "")
    if args.part in ("edits", "all"):
        _edits(engine, out, edit_steps, inv, {"model": args.model, "command": command})
    if args.part in ("photos", "all"):
        _photos(engine, out, inv, {"model": args.model, "command": command})
    if args.part == "paper-loss":
        edits, _ = evaluate_edits(engine, steps=edit_steps, log=print, ce_roi=0.0, per_layer=False, lr=0.02)
        (out / "results" / "edit_eval_paper_loss.json").write_text(
            json.dumps({"model": args.model, "command": command, "edits": edits}, indent=1) + "\n"
        )
        print(json.dumps(edits["mean"], indent=1))
    if args.part == "step-size":
        report = {"model": args.model, "command": command, "configs": {}}
        for name, options in STEP_SIZES.items():
            edits, _ = evaluate_edits(engine, steps=edit_steps, log=print, **options)
            report["configs"][name] = {
                c["edit"]: {k: c[k] for k in ("iou_edited_view", "iou_30deg", "psnr_outside_roi")}
                for c in edits["cases"]
            }
            (out / "results" / "edit_eval_step_size.json").write_text(json.dumps(report, indent=1) + "\n")
    if args.part == "limits":
        _limits(engine, out, 2 * edit_steps, {"model": args.model, "command": command})


def _limits(engine, out: Path, edit_steps: int, report: dict) -> None:
    r = engine.cfg.rendering.neural_rendering_resolution
    edits, cases = evaluate_edits(engine, steps=edit_steps, log=print)
    report["neural_resolution"], report["steps"] = r, edit_steps
    report["edits"] = {
        c.edit: {
            "fraction_grid_iou": fraction_grid_iou(c.target, label_index(c.label), r),
            "fraction_grid_iou_twice": fraction_grid_iou(c.target, label_index(c.label), 2 * r),
            **{k: c.figures[k] for k in ("iou_edited_view", "iou_30deg", "psnr_outside_roi")},
        }
        for c in cases
    }
    (out / "results" / "edit_eval_limits.json").write_text(json.dumps(report, indent=1) + "\n")
    print(json.dumps(report["edits"], indent=1))


def _edits(engine, out: Path, edit_steps: int, inv: dict, report: dict) -> None:
    edits, cases = evaluate_edits(engine, steps=edit_steps, log=print)
    report["edits"] = edits
    write_png(
        out / "docs" / "img" / "edits.png",
        _stack(
            [_row([c.source_rgb, _mask(c.source_mask), _mask(c.target), _mask(c.result_mask), *c.views]) for c in cases]
        ),
    )

    report["inversion_synthetic"] = evaluate_inversion(engine, seeds=(900_150, 900_151), log=print, **inv)
    (out / "results" / "edit_eval.json").write_text(json.dumps(report, indent=1) + "\n")
    print(json.dumps({"edits": edits["mean"], "inversion": report["inversion_synthetic"]["mean"]}, indent=1))


def _photos(engine, out: Path, inv: dict, report: dict) -> None:
    rows, report["photos"] = [], {}
    for name in ("astronaut", "grace_hopper"):
        photo = sample_photo(name)
        t0 = time.time()
        face, info = engine.invert(photo, **inv)
        seconds = time.time() - t0
        views = [
            engine.render(face, Camera.orbit(info["yaw"] + d, info["pitch"]), None, ("rgb",), jitter=False)["rgb"]
            for d in (0.0, -30.0, 30.0)
        ]
        crop = info["aligned"]
        psnr = image_psnr(views[0], crop)
        report["photos"][name] = {
            "seconds": round(seconds, 1),
            "yaw": round(info["yaw"], 1),
            "pitch": round(info["pitch"], 1),
            "psnr_input_view": round(psnr, 2),
            "losses": info["losses"],
        }
        print(name, report["photos"][name])
        rows.append(_row([crop, *views]))
    write_png(out / "docs" / "img" / "inversion.png", _stack(rows))
    (out / "results" / "photo_inversion.json").write_text(json.dumps(report, indent=1) + "\n")


if __name__ == "__main__":
    main()
