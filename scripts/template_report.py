"""Template-head figures for docs/mesh.md (results/template_report.json), with the default model.

For held-out heads (seeds 900000 ..; truncation 1, so the world's head of the same seed is the truth):
- Chamfer of the fitted template to the field's own surface over the face region (`mesh.template_fit`:
  both ways, the parts the bake views see, as a fraction of the template face's height);
- Chamfer of the same fit to the world's own head s (its Anny head and parts, the same measure), beside that of
  the field's own surface to the world's head (what the model gets right: the floor under the fit's), and the
  parameter error against the world's: mean |fitted - true| over the phenotypes and over the world's local
  changes, beside the same error of Anny's mean shape (phenotypes 0.5, no local change) for scale;
- the time of the fit (target surface + fit) and, for the first --bake heads, of the full template mesh at the
  defaults (2048² bake), with the process's peak memory.
Run: .venv/bin/python scripts/template_report.py [--heads 20] [--bake 3] [--prior P]
    [--json results/template_report.json]
"""

from __future__ import annotations

import argparse
import json
import resource
import time
from pathlib import Path

import numpy as np

from nfe_engine.engine import Engine
from nfe_engine.labels import label_index
from nfe_engine.mesh.template_fit import FACE_LABELS, LabelledSurface, default_template, head_height, surface_figures
from nfe_engine.synthetic.world import SyntheticWorld

FIRST_SEED = 900_000


def field_to_world(fit, truth: LabelledSurface) -> float:
    """The same Chamfer between the field's own surface (the fit's target) and the world's head: what the model
    itself gets right, the floor under the template's figure against the world."""
    sculpt = LabelledSurface.of_mesh(fit.sculpt.vertices, fit.sculpt.faces, fit.sculpt.vertex_labels, 24000)
    face = [label_index(n) for n in FACE_LABELS]
    a = sculpt.points[np.isin(sculpt.labels, face)]
    b = truth.points[np.isin(truth.labels, face)]
    return float((truth.nearest(a)[0].mean() + sculpt.nearest(b)[0].mean()) / 2 / head_height(b))


def parameter_errors(fit, truth: dict) -> dict:
    pheno = truth["phenotype"]
    local = truth["local_changes"]
    fitted = {
        "phenotype": float(np.mean([abs(fit.phenotype[k] - v) for k, v in pheno.items()])),
        "local_changes": float(np.mean([abs(fit.local_changes.get(k, 0.0) - v) for k, v in local.items()])),
    }
    mean_shape = {
        "phenotype": float(np.mean([abs(0.5 - v) for v in pheno.values()])),
        "local_changes": float(np.mean([abs(v) for v in local.values()])),
    }
    return {"fit": fitted, "anny_mean_shape": mean_shape}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", default="default")
    ap.add_argument("--heads", type=int, default=20)
    ap.add_argument("--bake", type=int, default=3, help="heads also meshed in full at the defaults (timed)")
    ap.add_argument("--json", default=None)
    ap.add_argument("--prior", type=float, default=None, help="the fit's shape prior (default: FitConfig's)")
    args = ap.parse_args()
    options = {} if args.prior is None else {"shape_prior": args.prior}
    engine = Engine.load(args.model)
    world = SyntheticWorld()
    template = default_template()
    rows = []
    for i in range(args.heads):
        seed = FIRST_SEED + i
        face = engine.generate(seed=seed, truncation=1.0)
        start = time.perf_counter()
        fit = engine.fit_template(face, **options)
        seconds = time.perf_counter() - start
        params = world.params(seed=seed)
        scene = world.scenes([params])[0]
        truth = LabelledSurface(scene.vertices.numpy(), scene.faces.numpy(), scene.labels.numpy(), 24000)
        row = {
            "seed": seed,
            "chamfer_field": fit.stats["chamfer_face"],
            "chamfer_world": surface_figures(template, fit.vertices, truth)["chamfer_face"],
            "chamfer_field_world": field_to_world(fit, truth),
            "parameters": parameter_errors(fit, params.geometry),
            "fit_seconds": round(seconds, 1),
        }
        if i < args.bake:
            start = time.perf_counter()
            mesh = engine.mesh(face, topology="template")
            row["mesh_seconds"] = round(time.perf_counter() - start, 1)
            row["mesh_stage_seconds"] = mesh.stats["seconds"]
        rows.append(row)
        print(json.dumps(row), flush=True)

    def summary(key):
        values = np.array([r[key] for r in rows])
        return {"mean": float(values.mean()), "median": float(np.median(values)), "max": float(values.max())}

    report = {
        "model": args.model,
        "fit_options": options,
        "heads": len(rows),
        "chamfer_field": summary("chamfer_field"),
        "chamfer_world": summary("chamfer_world"),
        "chamfer_field_world": summary("chamfer_field_world"),
        "fit_seconds": summary("fit_seconds"),
        "parameter_error": {
            who: {k: float(np.mean([r["parameters"][who][k] for r in rows])) for k in ("phenotype", "local_changes")}
            for who in ("fit", "anny_mean_shape")
        },
        "peak_memory_gb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20,
        "rows": rows,
    }
    text = json.dumps(report, indent=1)
    if args.json:
        Path(args.json).write_text(text)
    print(text)


if __name__ == "__main__":
    main()
