"""A read-only home folder and third-party logs: the cache moves to a temporary folder with one warning,
and a command's stderr holds only its own line (no TF-Lite, absl or matplotlib output)."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np

from nfe_engine.formats.image_io import write_png

from .conftest import TINY

UNWRITABLE_HOME = "/proc/nfe-no-home"  # not even root can make it


def test_cache_falls_back_to_a_temporary_folder_with_one_warning(monkeypatch, capsys):
    from nfe_engine.synthetic import anny_head

    monkeypatch.setenv("HOME", UNWRITABLE_HOME)
    monkeypatch.delenv("NFE_CACHE_DIR", raising=False)
    anny_head.cache_dir.cache_clear()
    try:
        folder = anny_head.cache_dir()
        assert anny_head.cache_dir() == folder  # asked again: the same folder, no second warning
    finally:
        anny_head.cache_dir.cache_clear()
    lines = capsys.readouterr().err.strip().splitlines()
    assert not str(folder).startswith(UNWRITABLE_HOME) and os.access(folder, os.W_OK)
    assert len(lines) == 1 and "warning" in lines[0] and str(folder) in lines[0], lines


def test_invert_of_a_photo_without_a_face_prints_one_line(tmp_path):
    """As a user runs it, with a read-only home: mediapipe's native logs and matplotlib's warnings stay off."""
    photo = tmp_path / "noface.png"
    write_png(photo, np.random.default_rng(0).random((128, 128, 3)).astype(np.float32))
    env = {**os.environ, "HOME": UNWRITABLE_HOME, "OMP_NUM_THREADS": "1"}
    env.pop("MPLCONFIGDIR", None)
    done = subprocess.run(
        [sys.executable, "-m", "nfe_engine", "invert", *TINY, str(photo), "--out", str(tmp_path / "face.nfe")],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
    )
    lines = done.stderr.strip().splitlines()
    assert done.returncode == 2 and len(lines) == 1 and "no face found" in lines[0], done.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["noface.png"]


def test_eval_writes_its_parser_views_under_its_cache(monkeypatch, tmp_path):
    """`nfe eval` hands its own folders on (`--parser-cache`, else None: `evaluate` derives CACHE/parser_data)."""
    from nfe_engine import cli
    from nfe_engine.evaluation import model_eval

    seen = []
    monkeypatch.setattr(model_eval, "evaluate", lambda *args, **kwargs: seen.append((args, kwargs)) or {})
    assert cli.main(["eval", "--cache", str(tmp_path / "c"), "--realism", "off"]) == 0
    assert cli.main(["eval", "--cache", str(tmp_path / "c"), "--parser-cache", str(tmp_path / "p")]) == 0
    assert seen[0][0][2] == str(tmp_path / "c") and seen[0][1]["parser_cache"] is None
    assert seen[1][1]["parser_cache"] == str(tmp_path / "p")
