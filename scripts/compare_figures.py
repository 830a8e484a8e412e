"""Every measured figure the docs show, before and after a re-ship: the JSON files under results/ against
the same files at a git revision, one line per changed number (what the docs' prose must follow).

  python scripts/compare_figures.py [--rev HEAD] [--all] [FILE ...]   (default: the files the ship script redoes;
  paths relative to the repository)

List items are named by their `edit`, `seed` or `name` where they have one, so a case keeps its name when
the list is reordered. Timings (keys, or keys above them, ending in `seconds`, `minutes`, `_s`) are
left out unless --all.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = (
    "results/model_eval.json",
    "results/base_diagnostics.json",
    "results/edit_eval.json",
    "results/edit_eval_paper_loss.json",
    "results/photo_inversion.json",
    "results/mesh_report.json",
)
TIMINGS = ("seconds", "minutes", "_s")


def _name(item, index: int) -> str:
    if isinstance(item, dict):
        parts = [str(item[k]) for k in ("edit", "seed", "name") if k in item]
        if parts:
            return "[" + " ".join(parts) + "]"
    return f"[{index}]"


def flatten(value, prefix: str = "") -> dict[str, float | int]:
    """Numeric leaves of a JSON value by their path (`masks.iou.nose`, `edits.cases[bigger_nose 900100].iou_30deg`);
    integers stay integers (counts, seeds: compared exactly)."""
    if isinstance(value, bool):
        return {}
    if isinstance(value, (int, float)):
        return {prefix: value}
    if isinstance(value, dict):
        out = {}
        for k, v in value.items():
            out.update(flatten(v, f"{prefix}.{k}" if prefix else str(k)))
        return out
    if isinstance(value, list):
        names = [_name(v, i) for i, v in enumerate(value)]
        out = {}
        for i, (v, name) in enumerate(zip(value, names)):
            out.update(flatten(v, prefix + (name if names.count(name) == 1 else f"{name[:-1]} #{i}]")))
        return out
    return {}


def _show(x) -> str:
    return "-" if x is None else f"{x:,}" if isinstance(x, int) else f"{x:.4g}"


def changes(old: dict, new: dict, timings: bool = False) -> list[str]:
    """'path: old -> new' for each number that changed (floats: beyond 4 significant digits; integers:
    at all), appeared or went."""
    lines = []
    for key in sorted(set(old) | set(new)):
        if not timings and any(part.split("[")[0].endswith(TIMINGS) for part in key.split(".")):
            continue
        a, b = old.get(key), new.get(key)
        if a is not None and b is not None and _show(a) == _show(b):
            continue
        lines.append(f"  {key}: {_show(a)} -> {_show(b)}")
    return lines


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("files", nargs="*", default=list(SHIPPED))
    p.add_argument("--rev", default="HEAD", help="git revision to compare against (default HEAD)")
    p.add_argument("--all", action="store_true", help="timings too")
    args = p.parse_args(argv)
    if subprocess.run(
        ["git", "rev-parse", "--verify", "--quiet", args.rev + "^{commit}"], cwd=ROOT, capture_output=True
    ).returncode:
        sys.exit(f"compare_figures: {args.rev!r} is not a git revision of {ROOT}")
    for name in args.files:
        shown = subprocess.run(["git", "show", f"{args.rev}:{name}"], cwd=ROOT, capture_output=True, text=True)
        old = json.loads(shown.stdout) if shown.returncode == 0 else {}
        path = ROOT / name
        new = json.loads(path.read_text()) if path.is_file() else {}
        lines = changes(flatten(old), flatten(new), args.all)
        print(f"{name}: {len(lines)} changed" + (" (not at " + args.rev + ")" if shown.returncode else ""))
        if lines:
            print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
