"""The Blender extension, headless: built, validated, installed and driven by a script in Blender's
Python (the bpy module), in a process of its own with its user folder in a temporary place."""

import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def addon_zip():
    pytest.importorskip("bpy")
    proc = subprocess.run(
        ["bash", str(ROOT / "scripts" / "build_addon.sh")], capture_output=True, text=True, check=False
    )
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    return next((ROOT / "dist").glob("nerf_face_editing-*.zip"))


def _session(addon_zip, tmp_path, model, *flags, script="blender_session.py"):
    env = {**os.environ, "BLENDER_USER_RESOURCES": str(tmp_path / "blender_user")}
    work = tmp_path / "work"
    work.mkdir()
    proc = subprocess.run(
        [
            sys.executable,
            str(ROOT / "tests" / "addon" / script),
            str(addon_zip),
            model,
            str(work),
            *flags,
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=900,
        check=False,
    )
    line = next((x for x in proc.stdout.splitlines() if x.startswith("REPORT ")), None)
    assert proc.returncode == 0 and line, proc.stdout[-3000:] + proc.stderr[-3000:]
    return {**json.loads(line[len("REPORT ") :]), "stdout": proc.stdout}


def test_labels_travel_from_the_engine(addon_zip):
    import zipfile

    with zipfile.ZipFile(addon_zip) as z:
        for shared in ("labels.py", "conventions.py"):
            assert z.read(shared) == (ROOT / "nfe_engine" / shared).read_bytes()
        assert "blender_manifest.toml" in z.namelist()
        assert not any(
            "torch" in z.read(n).decode(errors="ignore") and n.endswith(".py") and "import torch" in z.read(n).decode()
            for n in z.namelist()
            if n.endswith(".py")
        )


def test_generate_preview_paint_edit_style_save_reopen(addon_zip, tmp_path):
    r = _session(addon_zip, tmp_path, "init:tiny")
    assert r["operators"] == [
        "apply_edit",
        "cancel",
        "generate",
        "import_mesh",
        "install_engine",
        "invert_photo",
        "orbit_camera",
        "paint_mask",
        "preview",
        "remove_face",
        "restart_engine",
        "style_transfer",
    ]
    assert r["orbit_camera"] == ["NFE Camera.001", True, True] and r["orbit_cameras"] == ["NFE Camera.001"]
    assert r["after_remove"] == [True, True, True, True]  # its file stays (Undo brings the face back)
    assert r["inverted"] == "grace_hopper"
    assert "no face" in r["failed_job"] and r["failed_job_unchanged"]  # a failed job changes nothing
    assert r["faces"] == ["Face 7"] and r["preview"] and r["background_fit"] == "FIT"
    # the engine's model and device first, a face's row (its name, renamed by double-click) last
    assert r["panel"][:3] == ["model", "device", "nfe.restart_engine"] and "History: generate 7" in r["panel"]
    assert r["panel"][-1] == "name"
    assert "engine renders perspective cameras" in r["ortho"]
    assert r["other_scene_face"] == [["Face 7"], True, True]  # its own file and thumbnail; the first scene's kept
    assert (
        r["edited"] and r["history"] == ["generate", "edit"] and r["history_line"] == "History: generate 7 > edit hair"
    )
    assert r["refreshed"] == ["thumbnail_Face_7@2", "preview_Face_7@2", "preview_Face_7@2"]
    assert r["copy_thumbnail_kept"] == [True, True]  # a copied scene's face keeps its own thumbnail
    assert "not label colours" in r["bad_mask"] and r["bad_mask_unchanged"]
    assert r["faces_after_style"] == ["Face 7", "grace_hopper", "Face 8", "Face 7 x Face 8"]
    assert r["after_kill"] == 5  # the killed worker came back for the next operation
    assert all(exists and beside for _, exists, beside in r["reopened"]) and len(r["reopened"]) == 5
    assert r["inverted_preview_after_reopen"] and not r["busy_after_reopen"]
    assert r["preview_after_reopen"] and r["preview_size_after_save"] == [48, 48]
    assert (
        r["taken_file_kept"] and r["face_9_path"] == "Face_9_2.nfe"
    )  # Save As never overwrites a file beside the .blend
    # the painted mask travels inside the .blend: the pixels the edit saved and a stroke painted after it
    assert r["mask_after_reopen"] == [True, r["first_pixel"], [round(v, 2) for v in (51 / 255, 204 / 255, 51 / 255)]]
    assert r["edit_after_reopen"]  # straight after reopening, Apply Edit edits to the packed strokes
    assert r["save_copy"] == [True, True] and r["unsaved_copy"] == [True, True]
    assert r["renamed_scene_found"]
    # each camera's background keeps the render it showed (a later render of that face writes the same file)
    assert r["first_camera_preview"] == r["first_camera_preview_after_reopen"] == [64, 64]
    assert r["preview_of_old_face"] and re.search(
        r"Warning: \S+ was made with model tiny:0123abcd", r["stdout"]
    )  # a warning report


def test_painted_strokes_reach_the_engine_as_their_labels(addon_zip, tmp_path):
    """Strokes of Blender's own paint operator (`paint.image_paint`, in an Image Editor in Paint mode) with the
    add-on's palette and brush, one per label, then Apply Edit: the mask the engine reads holds, at every pixel a
    stroke changed, the label whose swatch was picked, in its exact palette colour, and elsewhere the rendered
    mask's labels. Blender's default brush blends stroke edges (anti-aliasing), and Blender 5.0 converts an older
    file's palette to scene linear: either would put colours off the palette."""
    import numpy as np

    from nfe_engine.formats.image_io import read_image, read_label_mask
    from nfe_engine.labels import PALETTE

    r = _session(addon_zip, tmp_path, "init:tiny", script="paint_session.py")
    assert r["brush"] and r["brush_antialiasing_before"]  # Blender's default brush: what the add-on corrects
    assert not r["brush_antialiasing"] and r["brush_falloff"] == "CONSTANT"
    assert r["mask_colorspace"] == "Non-Color"
    # the stale palette (a 4.x file's, converted to linear by 5.0) is the add-on's one again, with exact values
    assert r["palette"] == ["NFE Labels", len(PALETTE), True]
    assert np.allclose(r["palette_values"], PALETTE, atol=1e-3)
    assert np.allclose(r["palette_values_after_reopen"], PALETTE, atol=1e-3)  # and in a file opened with such a one
    (x0, y0), (x1, y1) = r["mapped"]
    assert x1 > x0 and y1 > y0, r["mapped"]  # the editor's view maps the mask onto the region
    for label, result, changed, colours in r["strokes"]:  # each stroke painted its own colour only
        assert result == ["FINISHED"] and changed > 100 and colours == [list(PALETTE[label])], (label, changed)
    expected = np.load(tmp_path / "work" / "expected.npy")
    painted = expected >= 0
    assert set(np.unique(expected[painted])) == set(range(len(PALETTE)))  # every label's stroke left pixels
    raw = read_image(r["painted_file"], 4096, "painted mask")
    assert raw.dtype == np.uint8 and raw.shape[:2] == expected.shape
    assert (raw[..., :3][painted] == np.asarray(PALETTE)[expected[painted]]).all()  # not one value off the palette
    arrived, rendered = read_label_mask(r["painted_file"]), read_label_mask(r["mask_file"])  # the engine's reading
    assert (arrived[painted] == expected[painted]).all()
    assert (arrived[~painted] == rendered[~painted]).all()
    assert r["edited"] and r["history"]["op"] == "edit" and r["history"]["steps"] == 1


def test_import_mesh_with_the_default_model(addon_zip, tmp_path):
    from nfe_engine.engine import EMBEDDED_MODEL

    if not EMBEDDED_MODEL.is_file():
        pytest.skip("no embedded default model in this build")
    r = _session(addon_zip, tmp_path, "default", "--mesh")
    mesh = r["mesh"]
    assert mesh["name"] == "Face 7" and mesh["material"] and {"skin", "hair"} <= set(mesh["groups"])
    assert 0.15 < mesh["height_m"] < 0.4  # real-world scale (head, neck and collar: 0.34 m measured)
    assert r["mesh_objects_after_reimport"] == 1  # re-import replaced it in place
    # the engine's silhouette and Blender's render of the imported mesh, same cameras (three poses)
    assert min(r["silhouette_iou"]) > SILHOUETTE_IOU_FLOOR


# measured: lowest of the three views 0.836 with the default model. The mesh sits inside the neural
# render's soft silhouette by design (its level is where interior rays reach opacity 0.3, docs/mesh.md);
# it matched the silhouette (0.97-0.98) when the level was read off the silhouette's edge.
SILHOUETTE_IOU_FLOOR = 0.78


def test_install_engine_from_the_zip_alone_then_a_face_and_its_mesh(addon_zip, tmp_path):
    """The extension as a designer gets it: the zip alone, installed into a clean user folder, Install Engine
    pressed (a first press failing at the engine's step with pip's own words, a second resuming there), then a
    face generated and its mesh imported, then another build of the carried wheel updating the engine at the
    next operation. No path of this project in the session: its script is a copy run elsewhere, no NFE_*
    variable, no PATH entry of the project, and Python started without site processing so that the project's
    editable install (a finder in .venv's site-packages) cannot serve nfe_engine; only bpy's site-packages is
    on sys.path."""
    import shutil
    import sysconfig

    work = tmp_path / "work"
    work.mkdir()
    script = shutil.copy(ROOT / "tests" / "addon" / "install_session.py", work / "install_session.py")
    shutil.copy(ROOT / "tests" / "addon" / "session_common.py", work / "session_common.py")
    zip_copy = shutil.copy(addon_zip, work / addon_zip.name)
    env = {k: v for k, v in os.environ.items() if not k.startswith("NFE_") and k not in ("VIRTUAL_ENV", "PYTHONPATH")}
    env["PATH"] = os.pathsep.join(p for p in env.get("PATH", "").split(os.pathsep) if not p.startswith(str(ROOT)))
    env["BLENDER_USER_RESOURCES"] = str(tmp_path / "blender_user")
    env["XDG_DATA_HOME"] = str(tmp_path / "data")  # the LPIPS weights are fetched, not found from an earlier run
    site = sysconfig.get_paths()["purelib"]
    argv = [str(script), str(zip_copy), str(ROOT)]
    boot = f"import sys; sys.path.append({site!r}); sys.argv = {argv!r}; exec(open(sys.argv[0]).read())"
    t0 = time.time()
    proc = subprocess.run(
        [sys.executable, "-S", "-c", boot], capture_output=True, text=True, env=env, cwd=work, timeout=900, check=False
    )
    seconds = time.time() - t0
    line = next((x for x in proc.stdout.splitlines() if x.startswith("REPORT ")), None)
    assert proc.returncode == 0 and line, proc.stdout[-3000:] + proc.stderr[-3000:]
    r = json.loads(line[len("REPORT ") :])
    print(
        f"install {r['install_seconds']} s (both presses), face and mesh {r['face_seconds']} s, engine update "
        f"{r['update_seconds']} s, session {seconds:.0f} s"
    )
    assert r["sys_path_clean"]
    # first run: the one button, what it downloads and where, nothing else
    first = r["first_run_panel"]
    assert "nfe.install_engine" in first and "nfe.generate" not in first
    assert any(re.fullmatch(r"Downloads about \d+ MB", x) for x in first), first
    assert any(x.startswith("into ") for x in first) and "engine-venv" in "".join(first)  # the path, wrapped
    # the failed step's own words (pip's), in the report and the panel, and the second press resumes there
    assert "safetensors" in r["failed_press"] and "resume" in r["failed_press"], r["failed_press"]
    assert any("safetensors" in x for x in r["failed_panel"]) and "nfe.install_engine" in r["failed_panel"]
    assert r["pending_after_failure"] == ["engine", "no_deps", "weights", "check"]
    assert r["install"] == ["FINISHED"] and r["python_in_user_folder"] and r["install_seconds"] < 180
    assert "nfe.generate" in r["panel_after_install"] and "nfe.install_engine" not in r["panel_after_install"]
    assert r["imports"] and r["engine_in_venv"] and r["engine_path_outside_repo"] and r["venv_cfg_outside_repo"]
    assert r["faces"] == ["Face 3"] and r["mesh"][:2] == ["MESH", True]
    # an updated extension updates its engine at the next operation, saying so
    assert "The extension was updated: updating its engine" in proc.stdout
    assert r["faces_after_update"] == ["Face 3", "Face 4"] and r["pending_after_update"] == []
