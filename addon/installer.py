"""Install Engine: the engine's own Python environment, made in the extension's user folder.

The extension carries the engine in `bundled_engine/`: its wheel (code and the default model's weights), a
copy of the project's pyproject.toml (the torch pin, the packages installed without their declared
dependencies, the Python it needs) and the download size `make addon` measured. The wheel is data here:
Blender never installs it into its own Python, since the add-on never imports torch. A developer may
install from a checkout instead (*Engine source*).

The steps run as processes of their own, so this module needs no bpy and is tested outside Blender too.
Each finished step is written to the environment's install record with what it installed (its stamp):
a second press runs only the steps not recorded, resuming after a failed or stopped one, and an updated
extension, whose wheel is another, re-runs the engine's steps only.
"""

from __future__ import annotations

import dataclasses
import glob
import hashlib
import json
import os
import re
import shutil
import subprocess
import sys
import tomllib

from .client import EngineError

BUNDLE_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), "bundled_engine")
RECORD = "nfe-install.json"  # in the environment: deleting the environment starts the install afresh
TAIL_LINES = 6  # lines of a failed step's output that its message quotes


@dataclasses.dataclass(frozen=True)
class Step:
    key: str
    title: str  # what the panel shows while it runs
    cmd: tuple[str, ...]
    stamp: str  # what it installs: a step whose stamp is in the record is done; "" always runs


@dataclasses.dataclass(frozen=True)
class Source:
    """What Install Engine installs: the wheel the extension carries, or a checkout of the project."""

    target: str  # what pip installs: the wheel file, or the checkout's folder
    pyproject: str
    version: str  # the engine release it holds
    stamp: str  # the wheel's sha256; "" for a checkout, whose code may change under the same version
    download_bytes: int | None = None  # what the install downloads, measured by `make addon`
    download_packages: int = 0
    measured_on: str = ""


def venv_python(folder: str) -> str:
    return (
        os.path.join(folder, "Scripts", "python.exe")
        if sys.platform == "win32"
        else os.path.join(folder, "bin", "python")
    )


_HASHES: dict[tuple[str, int, float], str] = {}  # a wheel is hashed once per session (it is looked at per job)


def _sha256(path: str) -> str:
    st = os.stat(path)
    key = (path, st.st_size, st.st_mtime)
    if key not in _HASHES:
        h = hashlib.sha256()
        with open(path, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
        _HASHES[key] = h.hexdigest()
    return _HASHES[key]


def bundled(folder: str = BUNDLE_DIR) -> Source:
    """The engine the extension carries; an error naming what is missing when it was built without it."""
    wheels = sorted(glob.glob(os.path.join(folder, "nfe_engine-*.whl")))
    pyproject = os.path.join(folder, "pyproject.toml")
    if len(wheels) != 1 or not os.path.isfile(pyproject):
        raise EngineError(
            f"this extension carries no engine ({folder} holds {len(wheels)} engine wheels, "
            f"pyproject.toml {'present' if os.path.isfile(pyproject) else 'missing'}): install an extension "
            "built by `make addon`, or set Engine source to a checkout of the project"
        )
    version = os.path.basename(wheels[0]).split("-")[1]
    try:
        with open(os.path.join(folder, "download.json")) as f:
            download = json.load(f)
    except (OSError, ValueError):
        download = {}
    return Source(
        wheels[0],
        pyproject,
        version,
        _sha256(wheels[0]),
        download.get("bytes"),
        download.get("packages", 0),
        download.get("platform", ""),
    )


def checkout(folder: str) -> Source:
    """A checkout of the project as the source (developers): pip builds the engine from it, every time."""
    pyproject = os.path.join(folder, "pyproject.toml")
    conventions = os.path.join(folder, "nfe_engine", "conventions.py")
    try:
        with open(conventions) as f:
            found = re.search(r'^ENGINE_VERSION = "([^"]+)"', f.read(), re.M)
    except OSError:
        found = None
    if not os.path.isfile(pyproject) or not found:
        raise EngineError(
            f"Engine source {folder} is not a checkout of the project (it needs pyproject.toml and "
            "nfe_engine/conventions.py); clear Engine source to install the engine this extension carries"
        )
    return Source(folder, pyproject, found.group(1), "")


def _project(pyproject: str) -> dict:
    try:
        with open(pyproject, "rb") as f:
            return tomllib.load(f)
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise EngineError(f"cannot read the engine's {pyproject}: {exc}") from None


def _satisfies(version: tuple[int, ...], spec: str) -> bool:
    """Whether a Python version meets a requires-python spec of plain clauses (">=3.11,<3.12")."""
    compare = {
        ">=": lambda a, b: a >= b,
        "<=": lambda a, b: a <= b,
        ">": lambda a, b: a > b,
        "<": lambda a, b: a < b,
        "==": lambda a, b: a[: len(b)] == b,
        "!=": lambda a, b: a[: len(b)] != b,
    }
    for clause in filter(None, (c.strip() for c in spec.split(","))):
        m = re.fullmatch(r"(>=|<=|==|!=|>|<)\s*(\d+(?:\.\d+)*)", clause)
        if m and not compare[m.group(1)](version, tuple(int(x) for x in m.group(2).split("."))):
            return False
    return True


def base_python(requires: str) -> str:
    """The Python that makes the environment: Blender's own where it is one the engine runs on (so nothing else
    need be installed), else a pythonX.Y on PATH that is."""
    own = getattr(sys, "_base_executable", "") or sys.executable
    if own and "python" in os.path.basename(own).lower() and _satisfies(sys.version_info[:3], requires):
        return own
    for minor in range(8, 20):
        if _satisfies((3, minor, 0), requires) and (found := shutil.which(f"python3.{minor}")):
            return found
    raise EngineError(
        f"Install Engine needs a Python {requires} to make the engine's environment: Blender's own is "
        f"{'.'.join(map(str, sys.version_info[:3]))} and none on PATH is; install one (python.org), or set Engine "
        "Python to an environment where the engine is installed"
    )


def plan(source: Source, venv: str, work_dir: str) -> list[Step]:
    """Every step of an install into `venv`, done or not: the environment, torch (the project's pin: on
    machines with a local CPU wheel that exact spec takes it), the engine with its dependencies from the
    package index, the packages installed without their declared dependencies ([tool.nfe] no_deps, as
    scripts/setup_env.sh does), the LPIPS weights, and a first face as the check that it all runs."""
    project = _project(source.pyproject)
    torch = [d for d in project.get("project", {}).get("dependencies", []) if d.replace(" ", "").startswith("torch==")]
    if not torch:
        raise EngineError(f"the engine's {source.pyproject} pins no torch version (expected a 'torch==...' dependency)")
    no_deps = project.get("tool", {}).get("nfe", {}).get("no_deps", [])
    python = venv_python(venv)
    steps = []
    if not os.path.exists(python):
        requires = project.get("project", {}).get("requires-python", "")
        steps.append(Step("venv", "Python environment", (base_python(requires), "-m", "venv", venv), ""))
    # no bytecode compiled at install (a fourth of torch's install time): the first start compiles what it imports
    pip = (python, "-m", "pip", "install", "--no-compile", "--progress-bar", "off", "--disable-pip-version-check")
    steps.append(Step("torch", f"PyTorch ({torch[0]})", (*pip, torch[0]), torch[0]))
    old = installed_version(venv)
    if old and (not source.stamp or record(venv).get("engine") != source.stamp):
        # pip keeps an installed engine of the same version as the wheel: another build of it goes in afresh
        uninstall = (python, "-m", "pip", "uninstall", "--yes", "nfe-engine")
        steps.append(Step("uninstall", f"removing engine {old}", uninstall, ""))
    steps.append(
        Step("engine", f"the engine {source.version} and its dependencies", (*pip, source.target), source.stamp)
    )
    if no_deps:
        steps.append(Step("no_deps", ", ".join(no_deps), (*pip, "--no-deps", *no_deps), " ".join(no_deps)))
    steps.append(Step("weights", "LPIPS weights", (python, "-m", "nfe_engine", "weights", "fetch"), "lpips"))
    stamps = [s.stamp for s in steps if s.key not in ("venv", "uninstall")]
    check = (python, "-m", "nfe_engine", "generate", "--seed", "0", "--out", os.path.join(work_dir, "check.nfe"))
    steps.append(Step("check", "a first face (the engine runs)", check, "|".join(stamps) if all(stamps) else ""))
    return steps


def record(venv: str) -> dict:
    """The install record of `venv`: step key -> stamp of what it installed; empty without the environment."""
    if not os.path.exists(venv_python(venv)):
        return {}
    try:
        with open(os.path.join(venv, RECORD)) as f:
            return json.load(f)
    except (OSError, ValueError):
        return {}


def _record_done(venv: str, step: Step, version: str) -> None:
    done = {**record(venv), step.key: step.stamp, **({"version": version} if step.key == "engine" else {})}
    path = os.path.join(venv, RECORD)
    with open(path + ".tmp", "w") as f:
        json.dump(done, f, indent=1)
    os.replace(path + ".tmp", path)


def pending(steps: list[Step], venv: str) -> list[Step]:
    done = record(venv)
    return [s for s in steps if not (s.stamp and done.get(s.key) == s.stamp)]


def installed(venv: str) -> bool:
    """Whether an install into `venv` finished once (its engine may be older than the extension's)."""
    return "check" in record(venv)


def installed_version(venv: str) -> str | None:
    """The engine release installed in `venv`, from its package metadata (no process started)."""
    for pattern in ("lib/python*/site-packages", "Lib/site-packages"):
        for meta in glob.glob(os.path.join(venv, pattern, "nfe_engine-*.dist-info")):
            return os.path.basename(meta)[len("nfe_engine-") : -len(".dist-info")]
    return None


def size_text(n: int | None) -> str:
    if n is None:
        return "an unmeasured amount"
    return f"{n / 1e9:.1f} GB" if n >= 1e9 else f"{n / 1e6:.0f} MB"


class Installer:
    """Runs the steps one after another, each in its own process with its output in a log file (a pipe that
    nobody read until the step ended would fill, and pip would wait on it for ever): `poll()` from a modal
    operator's timer, `run()` to block (background mode and scripts)."""

    def __init__(self, steps: list[Step], source: Source, venv: str, work_dir: str, total: int | None = None):
        self.steps, self.source, self.venv, self.work_dir = list(steps), source, venv, work_dir
        self.total = total or len(self.steps)  # the whole install's steps: those done before count as done
        self.index = 0
        self.proc: subprocess.Popen | None = None
        self._log = None

    @property
    def step(self) -> Step | None:
        return self.steps[self.index] if self.index < len(self.steps) else None

    def log_path(self, step: Step) -> str:
        return os.path.join(self.work_dir, f"{step.key}.log")

    @property
    def fraction(self) -> float:
        return (self.total - len(self.steps) + self.index) / max(self.total, 1)

    @property
    def status(self) -> str:
        """The step running and its output's last line ("Collecting opencv-contrib-python ...")."""
        step = self.step
        if step is None:
            return "done"
        number = self.total - len(self.steps) + self.index + 1
        last = _tail(self.log_path(step), 1)
        return f"{number}/{self.total} {step.title}" + (f": {last[0][:80]}" if last else "")

    def poll(self) -> bool:
        """Start the next step once the running one has ended; True when all are done. A failed step raises
        EngineError with the last lines of its output."""
        if self.proc is not None:
            if self.proc.poll() is None:
                return False
            code, step = self.proc.returncode, self.step
            self._close()
            if code:
                raise EngineError(self._failure(step, code))
            _record_done(self.venv, step, self.source.version)
            self.index += 1
        if self.step is None:
            found = installed_version(self.venv)
            if found != self.source.version:
                raise EngineError(
                    f"the engine's environment {self.venv} holds engine {found} after installing "
                    f"{self.source.version}: delete that folder and press Install Engine again"
                )
            return True
        env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV")}
        self._log = open(self.log_path(self.step), "w")  # closed when the step ends
        try:
            self.proc = subprocess.Popen(
                self.step.cmd, stdout=self._log, stderr=subprocess.STDOUT, cwd=self.work_dir, env=env
            )
        except OSError as exc:
            self._close()
            raise EngineError(f"could not start {self.step.title} ({self.step.cmd[0]}): {exc}") from None
        return False

    def run(self, on_step=None) -> None:
        while not self.poll():
            if on_step is not None:
                on_step(self.fraction, self.status)
            self.proc.wait()

    def cancel(self) -> None:
        """Stop the running step; it is not recorded, so the next press runs it again."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
        self._close()

    def _close(self) -> None:
        self.proc = None
        if self._log is not None:
            self._log.close()
            self._log = None

    def _failure(self, step: Step, code: int) -> str:
        lines = "\n".join(_tail(self.log_path(step), TAIL_LINES)) or "(no output)"
        return (
            f"Install Engine: {step.title} failed (exit code {code}):\n{lines}\n"
            f"Press Install Engine again to resume from this step (its whole output: {self.log_path(step)})"
        )


def _tail(path: str, n: int) -> list[str]:
    """The last `n` non-empty lines of a log (its last 64 KB)."""
    try:
        with open(path, "rb") as f:
            f.seek(max(0, os.path.getsize(path) - 65536))
            text = f.read().decode(errors="replace")
    except OSError:
        return []
    return [line.strip() for line in text.splitlines() if line.strip()][-n:]
