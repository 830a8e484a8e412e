"""scripts/compare_figures.py: the numbers a re-ship changed, by stable names."""

import importlib.util
from pathlib import Path

_spec = importlib.util.spec_from_file_location(
    "compare_figures", Path(__file__).resolve().parents[1] / "scripts" / "compare_figures.py"
)
cf = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(cf)


def test_cases_keep_their_names_when_reordered_and_only_changes_are_listed():
    old = {
        "masks": {"miou": 0.2306, "iou": {"nose": 0.1185}},
        "ok": True,
        "model": "default",
        "cases": [{"edit": "nose", "seed": 1, "iou": 0.9, "seconds": 10.0}, {"edit": "hair", "seed": 1, "iou": 0.8}],
    }
    new = {
        "masks": {"miou": 0.23061, "iou": {"nose": 0.2936, "lip": 0.27}},
        "ok": False,
        "model": "x",
        "cases": [{"edit": "hair", "seed": 1, "iou": 0.8}, {"edit": "nose", "seed": 1, "iou": 0.91, "seconds": 20.0}],
    }
    flat = cf.flatten(new)
    assert flat["cases[nose 1].iou"] == 0.91 and "ok" not in flat and "model" not in flat
    assert cf.changes(cf.flatten(old), flat) == [
        "  cases[nose 1].iou: 0.9 -> 0.91",
        "  masks.iou.lip: - -> 0.27",
        "  masks.iou.nose: 0.1185 -> 0.2936",
    ]
    assert "  cases[nose 1].seconds: 10 -> 20" in cf.changes(cf.flatten(old), flat, timings=True)


def test_integers_compare_exactly_and_same_named_cases_stay_apart():
    assert cf.changes({"faces": 19998}, {"faces": 20000}) == ["  faces: 19,998 -> 20,000"]
    assert (
        cf.changes(cf.flatten({"t": {"seconds": {"bake": 1.0}}}), cf.flatten({"t": {"seconds": {"bake": 2.0}}})) == []
    )  # nested timing
    flat = cf.flatten([{"seed": 5, "iou": 0.5}, {"seed": 5, "iou": 0.7}, {"seed": 6, "iou": 0.1}])
    assert flat == {
        "[5 #0].seed": 5,
        "[5 #0].iou": 0.5,
        "[5 #1].seed": 5,
        "[5 #1].iou": 0.7,
        "[6].seed": 6,
        "[6].iou": 0.1,
    }
