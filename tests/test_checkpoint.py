import pytest
import torch

from nfe_engine.errors import CheckpointError
from nfe_engine.formats.model_file import load_model, save_model
from nfe_engine.model.config import GeneratorConfig, preset
from nfe_engine.model.generator import TriPlaneGenerator


def test_model_file_round_trip_is_bit_exact(tmp_path, tiny_generator):
    path = tmp_path / "m.safetensors"
    save_model(path, tiny_generator, source="test")
    loaded, meta = load_model(path)
    assert meta["source"] == "test"
    assert loaded.cfg == tiny_generator.cfg
    for k, v in tiny_generator.state_dict().items():
        assert torch.equal(loaded.state_dict()[k], v), k
    assert not any(p.name.startswith(".m.") for p in tmp_path.iterdir())  # no temp file left


def test_config_json_round_trip_for_every_preset():
    for name in ("tiny", "ffhq512", "ffhq512_nfe", "nfe_ffhq64"):
        cfg = preset(name)
        assert GeneratorConfig.from_json(cfg.to_json()) == cfg


def test_strict_loading_names_the_offending_keys(tmp_path, tiny_generator):
    from safetensors.torch import save_file

    state = {k: v.contiguous() for k, v in tiny_generator.state_dict().items()}
    state.pop("decoder.geo_net.0.weight")
    state["superresolution.block0.conv0.bias"] = torch.zeros(3)
    state["extra.thing"] = torch.zeros(1)
    path = tmp_path / "bad.safetensors"
    save_file(
        state,
        str(path),
        metadata={"format": "nfe-model", "format_version": "1", "config": tiny_generator.cfg.to_json()},
    )
    with pytest.raises(CheckpointError) as err:
        load_model(path)
    msg = str(err.value)
    assert "1 missing: decoder.geo_net.0.weight" in msg
    assert "1 unexpected: extra.thing" in msg
    assert "superresolution.block0.conv0.bias (3,) (expected (64,))" in msg


def test_foreign_files_are_refused_clearly(tmp_path):
    junk = tmp_path / "junk.safetensors"
    junk.write_bytes(b"\x00" * 20)
    with pytest.raises(CheckpointError, match="not a safetensors file"):
        load_model(junk)
    with pytest.raises(CheckpointError, match="does not exist"):
        load_model(tmp_path / "missing.safetensors")


def test_ffhq512_matches_the_official_key_list():
    import pathlib

    tsv = pathlib.Path(__file__).parent / "data" / "eg3d_ffhq512_G_ema_keys.tsv"
    rows = [line.split("\t") for line in tsv.read_text().splitlines() if line and not line.startswith("#")]
    g = TriPlaneGenerator(preset("ffhq512"))
    params = dict(g.named_parameters())
    state = g.state_dict()
    assert [r[0] for r in rows] == list(state)
    for key, shape, _, _, kind in rows:
        assert list(state[key].shape) == eval(shape), key
        assert (key in params) == (kind.strip() == "param"), key
