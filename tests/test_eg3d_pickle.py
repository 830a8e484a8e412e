"""Import of EG3D network pickles: official key layout loads exactly; malicious pickles run nothing."""

import os
import pickle
import subprocess

import pytest
import torch

from nfe_engine.errors import CheckpointError
from nfe_engine.formats.eg3d_pickle import import_generator
from nfe_engine.model.config import preset
from nfe_engine.model.generator import TriPlaneGenerator

from .eg3d_pickle_writer import write_network_pickle


@pytest.fixture(scope="module")
def eg3d_source():
    torch.manual_seed(7)
    g = TriPlaneGenerator(preset("ffhq512"))
    with torch.no_grad():
        for p in g.parameters():  # distinct non-trivial values everywhere
            p.add_(torch.rand_like(p) * 0.01)
    return g


def test_official_layout_loads_into_ffhq512_with_equal_tensors(tmp_path, eg3d_source):
    path = tmp_path / "ffhq512-128.pkl"
    write_network_pickle(path, eg3d_source)
    imported, source = import_generator(path)
    assert imported.cfg.name == "ffhq512" and not imported.disentangled
    assert imported.cfg.rendering.neural_rendering_resolution == 128
    expected = eg3d_source.state_dict()
    got = imported.state_dict()
    assert list(got) == list(expected) and len(got) == 177
    for k in expected:
        assert torch.equal(got[k], expected[k]), k
    assert "TriPlaneGenerator" in source


def test_nerffaceediting_layout_loads_into_its_preset(tmp_path):
    torch.manual_seed(3)
    g = TriPlaneGenerator(preset("nfe_ffhq64"))
    path = tmp_path / "NeRFFaceEditing-ffhq-64.pkl"
    write_network_pickle(path, g, neural_rendering_resolution=64)
    imported, _ = import_generator(path)
    assert imported.cfg.name == "nfe_ffhq64" and imported.disentangled
    assert not imported.cfg.rendering.background_vote  # labelled as the authors' code does: the plain argmax
    assert imported.cfg.rendering.neural_rendering_resolution == 64
    assert "decoder.geo_net.2.weight" in imported.state_dict()
    assert torch.equal(imported.state_dict()["decoder.app_net.2.weight"], g.state_dict()["decoder.app_net.2.weight"])


def test_class_source_inside_the_pickle_is_never_executed(tmp_path, eg3d_source):
    sentinel = tmp_path / "sentinel"
    src = f"open({str(sentinel)!r}, 'w').write('pwned')\n"
    path = tmp_path / "model.pkl"
    write_network_pickle(path, eg3d_source, module_src=src)
    import_generator(path)
    assert not sentinel.exists()


class _Evil:
    def __init__(self, fn, args):
        self.fn, self.args = fn, args

    def __reduce__(self):
        return (self.fn, self.args)


@pytest.mark.parametrize(
    "make",
    [
        lambda s: _Evil(os.system, (f"touch {s}",)),
        lambda s: _Evil(eval, (f"open({str(s)!r}, 'w')",)),
        lambda s: _Evil(subprocess.Popen, (["touch", str(s)],)),
    ],
)
def test_malicious_pickles_are_refused_and_run_nothing(tmp_path, make):
    sentinel = tmp_path / "sentinel"
    path = tmp_path / "evil.pkl"
    with open(path, "wb") as f:
        pickle.dump({"G_ema": make(sentinel)}, f)
    with pytest.raises(CheckpointError, match="refusing to load: the pickle references (posix|builtins|subprocess)"):
        import_generator(path)
    assert not sentinel.exists()


def test_malicious_object_hidden_inside_a_network_is_refused(tmp_path, eg3d_source):
    sentinel = tmp_path / "sentinel"
    path = tmp_path / "evil.pkl"
    write_network_pickle(
        path,
        TriPlaneGenerator(preset("tiny")),
        extra_entries={"augment_pipe": _Evil(os.system, (f"touch {sentinel}",))},
    )
    with pytest.raises(CheckpointError, match="system"):
        import_generator(path)
    assert not sentinel.exists()


def test_unknown_class_is_refused_by_name(tmp_path):
    path = tmp_path / "odd.pkl"
    with open(path, "wb") as f:
        f.write(b"\x80\x04\x95\x00\x00\x00\x00\x00\x00\x00\x00\x8c\x08training\x94\x8c\x04Evil\x94\x93\x94.")
    with pytest.raises(CheckpointError, match=r"training\.Evil"):
        import_generator(path)


def test_wrong_shapes_and_missing_network_are_reported(tmp_path):
    path = tmp_path / "tiny.pkl"
    write_network_pickle(path, TriPlaneGenerator(preset("tiny")))
    with pytest.raises(CheckpointError, match="wrong shape"):
        import_generator(path)
    with pytest.raises(CheckpointError, match="no network 'G'"):
        import_generator(path, key="G")
    (tmp_path / "junk.pkl").write_bytes(b"not a pickle")
    with pytest.raises(CheckpointError, match="not a readable network pickle"):
        import_generator(tmp_path / "junk.pkl")


def test_pickle_cannot_alter_functions_of_the_process(tmp_path):
    # BUILD on an allowed global would set attributes of the real torch function for every later load
    evil = b"\x80\x04\x8c\x0ctorch._utils\x8c\x12_rebuild_tensor_v2\x93N}\x8c\x0c__defaults__\x8c\x05POWND\x85s\x86b0}."
    path = tmp_path / "build.pkl"
    path.write_bytes(evil)
    defaults = torch._utils._rebuild_tensor_v2.__defaults__
    with pytest.raises(CheckpointError, match="set the state of a function"):
        import_generator(path)
    assert torch._utils._rebuild_tensor_v2.__defaults__ == defaults


def test_pickle_settings_follow_the_official_code(tmp_path):
    g = TriPlaneGenerator(preset("ffhq512"))
    path = tmp_path / "m.pkl"
    write_network_pickle(path, g, neural_rendering_resolution=64)
    cfg = import_generator(path)[0].cfg
    assert cfg.superresolution.conv_clamp == 256.0  # sr_num_fp16_res > 0 enables EG3D's clamp
    assert cfg.mapping.c_scale == 1.0 and cfg.rendering.camera_pivot == (0.0, 0.0, 0.2)
    assert cfg.rendering.neural_rendering_resolution == 64
