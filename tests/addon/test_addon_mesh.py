"""Import Mesh in headless Blender with EG3D weights: the panel's Level travels through the worker to the engine,
and a density-only mesh comes in without vertex groups."""

import numpy as np
import torch

from .test_addon import _session, addon_zip  # noqa: F401  (addon_zip: the built extension, a fixture)


def test_import_mesh_of_an_eg3d_model_with_the_panel_s_level(addon_zip, tmp_path):  # noqa: F811
    from nfe_engine.engine import Engine
    from nfe_engine.mesh import grid

    from ..eg3d_tiny import eg3d_tiny, eg3d_tiny_file

    model = eg3d_tiny_file(tmp_path / "eg3d_fog.safetensors", surface=False)  # renders see-through: no level 10
    engine = Engine.load(model, precision="fp32")
    face = engine.generate(seed=1)
    field = engine.generator.field(engine._synthesise(face.ws)[0], face.appearance)
    with torch.no_grad():
        level = float(np.percentile(grid.dense_grid(lambda p: field.density(p[None])[0, :, 0], 32), 90))
    assert eg3d_tiny(surface=False).cfg.disentangled is False
    r = _session(addon_zip, tmp_path, model, str(level), script="mesh_session.py")
    mesh_row = r["panel"][r["panel"].index("mesh_resolution") :]
    assert mesh_row[:4] == ["mesh_resolution", "texture_size", "mesh_auto_level", "mesh_level"]
    assert r["auto_level_default"] is True
    assert "never reaches the surface level 10" in r["auto"] and "Auto Level" in r["auto"]  # told what to set
    assert r["mesh"]["vertices"] > 100 and r["mesh"]["groups"] == [] and r["mesh"]["material"]
    assert "Warning: model tiny_eg3d:test has no geometry decoder" in r["stdout"]  # the result's warning, reported
