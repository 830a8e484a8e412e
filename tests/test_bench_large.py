"""`nfe bench large` on the tiny preset: every part's report, fast and reference paths both timed."""

import json

from nfe_engine.cli import main
from nfe_engine.evaluation.bench import LARGE_PARTS, LARGE_TARGETS


def test_bench_large_reports_every_part_with_fast_and_reference_paths(capsys):
    code = main(
        [
            "bench",
            "large",
            "--model",
            "init:tiny",
            "--preset",
            "tiny",
            "--steps",
            "2",
            "--resolution",
            "32",
            "--texture-size",
            "128",
            "--json",
        ]
    )
    assert code in (0, None)
    out = json.loads(capsys.readouterr().out)
    assert out["benchmark"] == "large" and out["model"] == "init:tiny" and out["steps"] == 2
    machine = out["machine"]
    assert machine["cpu_count"] >= 1 and machine["torch_threads"] >= 1 and isinstance(machine["native_bf16"], bool)
    assert set(LARGE_PARTS) <= set(out) and set(out["targets"]) == set(LARGE_TARGETS)
    for name, t in out["targets"].items():
        assert t["target"] == LARGE_TARGETS[name] and isinstance(t["met"], bool) and t["measured"] > 0

    render = out["render"]
    fast = "fast_bf16_sparse" if machine["native_bf16"] else "fast_fp32_sparse"
    for variant in ("reference", "fast_fp32", "fast_fp32_sparse", fast):
        assert render[variant]["full_frame_s"] > 0 and render[variant]["cached_frame_s"] > 0
    bf16 = {"fast_bf16", "fast_bf16_sparse"} if machine["native_bf16"] else set()
    assert set(render["x_reference"]) == {"fast_fp32", "fast_fp32_sparse"} | bf16
    assert out["targets"]["render_full_x_reference"]["path"] == fast
    assert 0 < render["fast_fp32_sparse"]["grid_share"] < 0.6  # the level set leaves most of the box empty
    assert render["sparse_psnr_vs_dense_db"] > 40
    assert ("fast_bf16" in render) == machine["native_bf16"]

    for part, key in (("edit", "per_step_s"), ("invert", "w_step_s")):
        paths = out[part]["paths"]
        assert {"reference", "default"} <= set(paths) and all(p[key] > 0 for p in paths.values())
    assert out["edit"]["paths"]["default"]["100_steps_min"] > 0
    assert out["invert"]["paths"]["default"]["all_steps_min"] > 0

    mesh = out["mesh"]
    for path in ("reference", "chunked"):
        assert mesh[path]["seconds"] > 0 and mesh[path]["peak_rss_mb"] > 0 and mesh[path]["faces"] > 0
    assert (mesh["resolution"], mesh["texture_size"]) == (32, 128)


def test_bench_large_runs_the_parts_asked_and_refuses_unknown_ones(capsys):
    assert main(["bench", "large", "--preset", "tiny", "--parts", "render", "--json"]) in (0, None)
    out = json.loads(capsys.readouterr().out)
    assert "render" in out and not {"edit", "invert", "mesh"} & set(out)
    assert set(out["targets"]) == {"render_full_x_reference", "render_cached_x_reference"}
    assert main(["bench", "large", "--model", "init:tiny", "--parts", "render,paint"]) == 2
    assert "paint" in capsys.readouterr().err
