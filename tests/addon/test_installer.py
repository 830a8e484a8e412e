"""The add-on's engine client version check and Install Engine's plan, record and steps: plain Python (no Blender),
staged as `make addon` packs them (addon/client.py and installer.py beside the engine's conventions.py)."""

import importlib
import os
import shutil
import sys
import tempfile
from pathlib import Path

import pytest

from nfe_engine.conventions import ENGINE_VERSION, WORKER_PROTOCOL

ROOT = Path(__file__).resolve().parents[2]


def _staged():
    stage = Path(tempfile.mkdtemp()) / "nfe_addon_install_stage"
    stage.mkdir()
    (stage / "__init__.py").write_text("")
    for name in ("client.py", "installer.py"):
        shutil.copy(ROOT / "addon" / name, stage / name)
    shutil.copy(ROOT / "nfe_engine" / "conventions.py", stage / "conventions.py")
    sys.path.insert(0, str(stage.parent))
    try:
        return importlib.import_module(f"{stage.name}.client"), importlib.import_module(f"{stage.name}.installer")
    finally:
        sys.path.remove(str(stage.parent))


client, installer = _staged()


def test_an_engine_of_another_release_is_refused_with_install_engine_offered():
    c = client.EngineClient(sys.executable, expect=("9.9.9", WORKER_PROTOCOL))  # this project's engine: 0.1.0
    with pytest.raises(client.EngineError) as exc:
        c.submit("generate", seed=1, out="never.nfe")
    message = str(exc.value)
    assert f"is engine {ENGINE_VERSION}" in message and "needs engine 9.9.9" in message
    assert "press Install Engine" in message
    assert not c.alive  # stopped before it got the job


def test_the_engine_of_this_release_starts_and_answers():
    c = client.EngineClient(sys.executable, expect=(ENGINE_VERSION, WORKER_PROTOCOL))
    try:
        assert c.call("ping", timeout=60)["version"] == ENGINE_VERSION
    finally:
        c.stop()


def test_a_worker_older_than_the_version_field_is_another_release():
    assert "of a release before" in client.mismatch({"protocol": 2}, ENGINE_VERSION, 2)
    assert client.mismatch({"protocol": 2, "version": ENGINE_VERSION}, ENGINE_VERSION, 2) is None
    assert "protocol 1" in client.mismatch({"protocol": 1, "version": ENGINE_VERSION}, ENGINE_VERSION, 2)


def _bundle(folder: Path, content: bytes = b"wheel") -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / f"nfe_engine-{ENGINE_VERSION}-py3-none-any.whl").write_bytes(content)
    shutil.copy(ROOT / "pyproject.toml", folder / "pyproject.toml")
    (folder / "download.json").write_text('{"bytes": 524000000, "packages": 39, "platform": "linux-x86_64"}')
    return folder


def _installed_venv(venv: Path) -> None:
    """An environment's files as far as the plan looks at them: its Python and the engine's package metadata."""
    python = Path(installer.venv_python(str(venv)))
    python.parent.mkdir(parents=True)
    python.write_text("")
    meta = venv / "lib" / "python3.11" / "site-packages" / f"nfe_engine-{ENGINE_VERSION}.dist-info"
    meta.mkdir(parents=True)


def test_the_plan_installs_the_pins_of_pyproject_and_resumes_after_the_steps_done(tmp_path):
    source = installer.bundled(str(_bundle(tmp_path / "bundle")))
    assert (source.version, source.download_bytes) == (ENGINE_VERSION, 524000000)
    venv = tmp_path / "venv"
    steps = installer.plan(source, str(venv), str(tmp_path))
    assert [s.key for s in steps] == ["venv", "torch", "engine", "no_deps", "weights", "check"]
    import tomllib

    project = tomllib.loads((ROOT / "pyproject.toml").read_text())
    torch = next(d for d in project["project"]["dependencies"] if d.startswith("torch=="))
    assert steps[1].cmd[-1] == torch and steps[2].cmd[-1] == source.target
    assert list(steps[3].cmd[-len(project["tool"]["nfe"]["no_deps"]) :]) == project["tool"]["nfe"]["no_deps"]
    assert "--no-deps" in steps[3].cmd and steps[4].cmd[-2:] == ("weights", "fetch")

    _installed_venv(venv)
    steps = installer.plan(source, str(venv), str(tmp_path))
    assert [s.key for s in steps][:2] == ["torch", "uninstall"]  # an engine of unknown build is replaced
    for step in steps[:3]:  # torch, uninstall, engine done; then the no-deps step failed
        installer._record_done(str(venv), step, source.version)
    steps = installer.plan(source, str(venv), str(tmp_path))
    assert [s.key for s in installer.pending(steps, str(venv))] == ["no_deps", "weights", "check"]
    for step in installer.pending(steps, str(venv)):
        installer._record_done(str(venv), step, source.version)
    assert installer.installed(str(venv)) and not installer.pending(installer.plan(source, str(venv), "w"), str(venv))

    # an updated extension carries another wheel: only the engine's steps run again
    newer = installer.bundled(str(_bundle(tmp_path / "bundle2", b"another build")))
    todo = installer.pending(installer.plan(newer, str(venv), str(tmp_path)), str(venv))
    assert [s.key for s in todo] == ["uninstall", "engine", "check"]


def test_a_failed_step_says_its_last_lines_and_is_run_again_at_the_next_press(tmp_path):
    venv = tmp_path / "venv"
    _installed_venv(venv)
    source = installer.Source("x", str(ROOT / "pyproject.toml"), ENGINE_VERSION, "stamp")
    say = "import sys; print('\\n'.join('line %d' % i for i in range(20))); sys.exit(CODE)"
    steps = [
        installer.Step("first", "a step", (sys.executable, "-c", say.replace("CODE", "0")), "one"),
        installer.Step("second", "a failing step", (sys.executable, "-c", say.replace("CODE", "3")), "two"),
    ]
    run = installer.Installer(steps, source, str(venv), str(tmp_path))
    with pytest.raises(client.EngineError) as exc:
        run.run()
    message = str(exc.value)
    assert "a failing step failed (exit code 3)" in message and "line 19" in message and "line 13" not in message
    assert "resume" in message
    assert [s.key for s in installer.pending(steps, str(venv))] == ["second"]


def test_the_environment_is_made_by_a_python_the_engine_runs_on():
    spec = ">=3.11,<3.12"
    assert installer._satisfies((3, 11, 7), spec) and not installer._satisfies((3, 13, 0), spec)
    if installer._satisfies(sys.version_info[:3], spec):
        assert os.path.basename(installer.base_python(spec)).startswith("python")
    with pytest.raises(client.EngineError, match="needs a Python >=2.0,<2.1"):
        installer.base_python(">=2.0,<2.1")
