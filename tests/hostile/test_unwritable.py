"""Outputs that cannot be written are refused before any work, in one line: a folder of the system
(/sys, /proc), a read-only filesystem, a file used as a folder, a missing folder, a folder where a file
is named, names and paths over the filesystem's limits (NAME_MAX, PATH_MAX), a companion file (a mesh's
textures, a face's tuning) whose name would be too long. "Before any work": loading a model, the
synthetic world, the face parser, a pickle or the evaluation fails the case."""

from __future__ import annotations

from pathlib import Path

import pytest

from .conftest import TINY, snapshot

FILE_OUTPUTS = {  # name -> (suffix, (target, inputs) -> CLI arguments)
    "generate": (".nfe", lambda t, i: ["generate", *TINY, "--out", t]),
    "render": (".png", lambda t, i: ["render", i.face, *TINY, "--out", t]),
    "render_labels": (".png", lambda t, i: ["render", i.face, *TINY, "--out", i.ok / "a.png", "--labels", t]),
    "render_raw": (".png", lambda t, i: ["render", i.face, *TINY, "--out", i.ok / "a.png", "--raw", t]),
    "render_depth": (".exr", lambda t, i: ["render", i.face, *TINY, "--out", i.ok / "a.png", "--depth", t]),
    "edit": (".nfe", lambda t, i: ["edit", i.face, "--mask", i.photo, *TINY, "--out", t]),
    "style": (".nfe", lambda t, i: ["style", i.face, "--appearance", i.face, *TINY, "--out", t]),
    "invert": (".nfe", lambda t, i: ["invert", i.photo, *TINY, "--out", t]),
    "invert_aligned": (".png", lambda t, i: ["invert", i.photo, *TINY, "--out", i.ok / "f.nfe", "--aligned", t]),
    "mesh_glb": (".glb", lambda t, i: ["mesh", i.face, *TINY, "--out", t]),
    "mesh_obj": (".obj", lambda t, i: ["mesh", i.face, *TINY, "--out", t]),
    "mesh_ply": (".ply", lambda t, i: ["mesh", i.face, *TINY, "--out", t]),
    "segment": (".png", lambda t, i: ["segment", i.photo, "--out", t]),
    "eval": (".json", lambda t, i: ["eval", "--out", t]),
}
FOLDER_OUTPUTS = {  # commands whose output is a folder they make
    "synth": lambda t, i: ["synth", "--out", t],
    "convert": lambda t, i: ["convert", i.photo, t],
}
DEEP = "/".join(["d" * 250] * 17)  # every name allowed, the whole path over PATH_MAX (4096)
FILE_TARGETS = {  # name -> (tmp, read-only folder, suffix) -> target
    "sys": lambda tmp, ro, s: Path("/sys") / f"x{s}",
    "proc": lambda tmp, ro, s: Path("/proc") / f"x{s}",
    "read_only": lambda tmp, ro, s: ro / f"x{s}",
    "file_as_folder": lambda tmp, ro, s: tmp / "plain.txt" / f"x{s}",
    "missing_folder": lambda tmp, ro, s: tmp / "none" / f"x{s}",
    "a_folder": lambda tmp, ro, s: tmp / f"folder{s}",
    "long_name": lambda tmp, ro, s: tmp / ("n" * 300 + s),
    "long_folder_name": lambda tmp, ro, s: tmp / ("d" * 300) / f"x{s}",
    "long_path": lambda tmp, ro, s: tmp / DEEP / f"x{s}",
}
FOLDER_TARGETS = {
    "sys": lambda tmp, ro: Path("/sys") / "x",
    "proc": lambda tmp, ro: Path("/proc") / "x",
    "read_only": lambda tmp, ro: ro / "sub",
    "a_file": lambda tmp, ro: tmp / "plain.txt",
    "under_a_file": lambda tmp, ro: tmp / "plain.txt" / "sub",
    "long_name": lambda tmp, ro: tmp / ("d" * 300),
    "long_path": lambda tmp, ro: tmp / DEEP,
    "output_is_a_folder": lambda tmp, ro: tmp / "taken",  # holds folders named rgb.png, photo.safetensors
}
# a name that fits, with companions that do not: 240 + "_vertex_labels.npz" or ".tuning.safetensors" > 255
COMPANIONS = ["mesh_glb", "mesh_obj", "edit", "style", "invert"]


@pytest.fixture
def no_work(monkeypatch):
    def started(*args, **kwargs):
        raise AssertionError("the work started before the outputs were checked")

    import nfe_engine.engine
    import nfe_engine.evaluation.model_eval
    import nfe_engine.formats.eg3d_pickle
    import nfe_engine.synthetic.world
    import nfe_engine.training.parser

    monkeypatch.setattr(nfe_engine.engine.Engine, "load", started)
    monkeypatch.setattr(nfe_engine.synthetic.world.SyntheticWorld, "__init__", started)
    monkeypatch.setattr(nfe_engine.training.parser, "load_parser", started)
    monkeypatch.setattr(nfe_engine.formats.eg3d_pickle, "import_generator", started)
    monkeypatch.setattr(nfe_engine.evaluation.model_eval, "evaluate", started)


@pytest.fixture
def place(tmp_path, face_file, photo_file, request):
    """A folder with a plain file, folders named like outputs, and the inputs; the read-only folder only
    for the cases that name it (it needs a mount)."""
    (tmp_path / "plain.txt").write_text("a file, not a folder")
    for suffix in {s for s, _ in FILE_OUTPUTS.values()}:
        (tmp_path / f"folder{suffix}").mkdir()
    for name in ("rgb.png", "photo.safetensors"):
        (tmp_path / "taken" / name).mkdir(parents=True)
    ok = tmp_path / "ok"
    ok.mkdir()
    read_only = request.getfixturevalue("read_only_folder") if "read_only" in request.node.name else None
    return tmp_path, read_only, type("Inputs", (), {"face": face_file, "photo": photo_file, "ok": ok})


def _refused_untouched(nfe, args, tmp) -> str:
    before = snapshot(tmp)
    line = nfe(*args).assert_one_line("nfe: error:")
    assert snapshot(tmp) == before  # nothing made, nothing left
    return line


@pytest.mark.parametrize("target", list(FILE_TARGETS))
@pytest.mark.parametrize("output", list(FILE_OUTPUTS))
def test_an_unwritable_file_is_refused_before_the_work(nfe, no_work, place, output, target):
    tmp, read_only, inputs = place
    suffix, command = FILE_OUTPUTS[output]
    path = FILE_TARGETS[target](tmp, read_only, suffix)
    line = _refused_untouched(nfe, command(path, inputs), tmp)
    assert len(line) < 600  # a 4 KB path is shortened in the message


@pytest.mark.parametrize("target", list(FOLDER_TARGETS))
@pytest.mark.parametrize("output", list(FOLDER_OUTPUTS))
def test_an_unwritable_folder_is_refused_before_the_work(nfe, no_work, place, output, target):
    tmp, read_only, inputs = place
    _refused_untouched(nfe, FOLDER_OUTPUTS[output](FOLDER_TARGETS[target](tmp, read_only), inputs), tmp)


@pytest.mark.parametrize("output", COMPANIONS)
def test_a_companion_name_over_the_limit_is_refused_before_the_work(nfe, no_work, place, output):
    tmp, _, inputs = place
    suffix, command = FILE_OUTPUTS[output]
    line = _refused_untouched(nfe, command(tmp / ("n" * 240 + suffix), inputs), tmp)
    assert "bytes long; this filesystem allows at most 255" in line


def test_the_messages_say_why(nfe, no_work, place):
    tmp, _, inputs = place
    for path, needle in (
        (Path("/sys/x.nfe"), "permission denied"),
        (tmp / ("n" * 300 + ".nfe"), "is 304 bytes long; this filesystem allows at most 255"),
        (tmp / DEEP / "x.nfe", "this filesystem allows at most 4095"),
        (tmp / "plain.txt" / "x.nfe", "is not a folder"),
        (tmp / "folder.nfe", "it is a folder; name a file"),
    ):
        nfe("generate", *TINY, "--out", path).assert_one_line(needle)
