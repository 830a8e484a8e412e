import numpy as np
import pytest
import torch
import trimesh

from nfe_engine.errors import NFEError
from nfe_engine.mesh import bake, grid, surface, uv
from nfe_engine.mesh.export import export
from nfe_engine.mesh.extract import HeadMesh


def blob(points: torch.Tensor) -> torch.Tensor:
    """A sphere of radius 0.25 and a thin slab (a 'glasses' bar), as raw density: 10 on their surfaces."""
    r = points.norm(dim=-1)
    sphere = 10 + 200 * (0.25 - r)
    slab = 10 + 400 * (0.02 - torch.maximum((points[:, 1] - 0.05).abs(), (points[:, 0].abs() - 0.3).clamp(min=0)))
    slab = torch.where(
        points[:, 2] > 0.26,
        torch.minimum(slab, 10 + 400 * (0.02 - (points[:, 2] - 0.3).abs())),
        torch.full_like(slab, -50),
    )
    return torch.maximum(sphere, slab)


def test_coarse_to_fine_gives_the_dense_surface_with_fewer_evaluations():
    dense = grid.dense_grid(blob, 97)
    fast, counts = grid.coarse_to_fine_grid(blob, 97, level=10.0, coarse=25)
    v1, f1 = surface.marching_cubes(dense, 10.0)
    v2, f2 = surface.marching_cubes(fast, 10.0)
    assert v1.shape == v2.shape and np.abs(np.sort(v1, 0) - np.sort(v2, 0)).max() < 1e-5
    assert counts["fine_evaluated"] + counts["coarse_evaluated"] < 0.4 * counts["dense"]


def test_trim_box_and_empty_grids():
    g = np.full((20, 20, 20), 50.0, np.float32)
    grid.trim_box(g, 0.1)
    assert (g[:2] == grid.PAD_VALUE).all() and (g[-2:] == grid.PAD_VALUE).all() and g[10, 10, 10] == 50
    with pytest.raises(NFEError, match="no surface"):
        surface.marching_cubes(np.zeros((8, 8, 8), np.float32), 10.0)


def _sphere_mesh(res=48):
    g = grid.dense_grid(blob, res)
    v, f = surface.marching_cubes(g, 10.0)
    return v, f


def test_clean_keeps_parts_drops_floaters_and_faces_out():
    v, f = _sphere_mesh()
    floater_v = np.array([[0.4, 0.4, 0.4], [0.401, 0.4, 0.4], [0.4, 0.401, 0.4]], np.float32)
    mesh = surface.clean(np.concatenate([v, floater_v]), np.concatenate([f, [[len(v), len(v) + 1, len(v) + 2]]]))
    assert len(mesh.split(only_watertight=False)) == 2  # sphere and slab; the floater is gone
    centre_dir = mesh.triangles_center - mesh.vertices.mean(0)
    assert np.sum(np.einsum("ij,ij->i", mesh.face_normals, centre_dir) > 0) > 0.9 * len(mesh.faces)
    small = surface.decimate(mesh, 500)
    assert len(small.faces) <= 500


def test_clean_drops_pieces_far_away_or_cut_by_the_trim():
    """A sizeable piece far from the head goes (gap above max_gap), and so does one made mostly of
    the trim's cut (fog above the head sliced by the box border), however close; the 'glasses' slab
    0.03 in front of the sphere stays."""
    v, f = _sphere_mesh()
    far = trimesh.creation.box(extents=(0.1, 0.1, 0.1))
    far.apply_translation((0.0, 0.0, -0.42))  # 0.12 behind the sphere
    cut = trimesh.creation.box(extents=(0.2, 0.04, 0.2))
    cut.apply_translation((0.0, 0.40, 0.0))  # its top face on the plane y = 0.42, 0.13 above the sphere's top
    near_cut = trimesh.creation.box(extents=(0.2, 0.02, 0.2))
    near_cut.apply_translation((0.0, 0.27, 0.0))  # touching distance, but half its area on y = 0.28
    pieces = [(v, f), (far.vertices, far.faces), (cut.vertices, cut.faces)]
    verts, faces, offset = [], [], 0
    for pv, pf in pieces:
        verts.append(np.asarray(pv, np.float32))
        faces.append(np.asarray(pf) + offset)
        offset += len(pv)
    kept = surface.clean(np.concatenate(verts), np.concatenate(faces), border=(0.42, 0.005))
    assert len(kept.split(only_watertight=False)) == 2 and kept.vertices[:, 1].max() < 0.3  # sphere and slab
    top = surface.clean(
        np.concatenate([v, near_cut.vertices]).astype(np.float32),
        np.concatenate([f, near_cut.faces + len(v)]),
        border=(0.28, 0.005),
    )
    assert top.vertices[:, 1].max() < 0.26
    assert (
        len(
            surface.clean(
                np.concatenate([v, near_cut.vertices]).astype(np.float32), np.concatenate([f, near_cut.faces + len(v)])
            ).split(only_watertight=False)
        )
        == 3
    )  # no border: kept


def test_unwrap_bake_and_dilate():
    v, f = _sphere_mesh(40)
    mesh = surface.decimate(surface.clean(v, f, keep_fraction=1.0), 1500)
    verts, faces, uvs, vmapping = uv.unwrap(mesh, 256)
    assert uvs.min() >= 0 and uvs.max() <= 1 and len(uvs) == len(verts) and np.allclose(verts, mesh.vertices[vmapping])
    rows, cols, fids, bary = bake.rasterize_uv(uvs, faces, 256)
    assert len(np.unique(rows * 256 + cols)) == len(rows)  # one face per texel
    np.testing.assert_allclose(bary.sum(1), 1, atol=1e-5)
    covered = np.zeros((256, 256), bool)
    covered[rows, cols] = True
    assert 0.3 < covered.mean() < 0.95
    tex = np.zeros((256, 256, 3), np.float32)
    tex[covered] = 1.0
    (grown,) = bake.dilate(covered, 4, tex)
    assert (grown > 0.99).all(-1).mean() > covered.mean()
    with pytest.raises(NFEError, match="did not finish"):
        uv.unwrap(mesh, 256, timeout=0.01)


def test_uv_rasteriser_covers_a_triangle_exactly():
    uvs = np.array([[0, 0], [1, 0], [0, 1]], np.float32)
    rows, cols, fids, bary = bake.rasterize_uv(uvs, np.array([[0, 1, 2]]), 16)
    assert len(rows) == 16 * 17 // 2 - 8 or 100 < len(rows) < 150  # about half of the texels
    # texel (row 15, col 0) is the corner at uv (0, 0)
    assert (15, 0) in set(zip(rows.tolist(), cols.tolist()))
    labels = np.zeros((16, 16), np.uint8)
    cov = np.zeros((16, 16), bool)
    labels[rows, cols] = 7
    cov[rows, cols] = True
    assert (bake.dilate(cov, 20, labels)[0] == 7).all()


def _head_mesh():
    v, f = _sphere_mesh(40)
    mesh = surface.decimate(surface.clean(v, f, keep_fraction=1.0), 1000)
    verts, faces, uvs, vmap = uv.unwrap(mesh, 128)
    n = len(verts)
    return HeadMesh(
        verts,
        faces,
        np.asarray(mesh.vertex_normals, np.float32)[vmap],
        uvs,
        np.full((128, 128, 3), 0.5, np.float32),
        np.full((128, 128), 2, np.uint8),
        np.full((n, 3), 0.25, np.float32),
        np.full(n, 3, np.uint8),
    )


def test_export_glb_obj_ply(tmp_path):
    m = _head_mesh()
    written = export(m, tmp_path / "head.glb")
    assert (tmp_path / "head_labels.png").exists()
    assert written == {
        name: str(tmp_path / file)
        for name, file in (
            ("mesh", "head.glb"),
            ("vertex_labels", "head_vertex_labels.npz"),
            ("label_texture", "head_labels.png"),
        )
    }
    sidecar = np.load(tmp_path / "head_vertex_labels.npz")
    assert sidecar["labels"].shape == (len(m.vertices),) and np.allclose(sidecar["vertices"], m.vertices)
    scene = trimesh.load(tmp_path / "head.glb")
    geom = next(iter(scene.geometry.values()))
    assert len(geom.faces) == len(m.faces) and geom.visual.uv is not None
    written = export(m, tmp_path / "head.obj")
    assert {name: p.split("/")[-1] for name, p in written.items()} == {
        "mesh": "head.obj",
        "material": "head.mtl",
        "texture": "head.png",
        "label_texture": "head_labels.png",
        "vertex_labels": "head_vertex_labels.npz",
    }
    export(m, tmp_path / "other head.obj")  # beside it: its own texture, not head.obj's overwritten
    export(m, tmp_path / "other_head.obj")  # nor the one of a name spelled alike
    assert "map_Kd head.png" in (tmp_path / "head.mtl").read_text()
    spaced = (tmp_path / "other head.obj").read_text()
    mtl = next(line.split()[1] for line in spaced.splitlines() if line.startswith("mtllib"))
    assert mtl != "other_head.mtl" and " " not in mtl  # OBJ readers split mtllib at spaces
    assert "map_Kd other_head.png" in (tmp_path / "other_head.mtl").read_text()
    png = next(line.split()[1] for line in (tmp_path / mtl).read_text().splitlines() if line.startswith("map_Kd"))
    assert png != "other_head.png" and (tmp_path / png).is_file()
    export(m, tmp_path / "head.ply")
    ply = (tmp_path / "head.ply").read_bytes()
    assert b"property uchar label" in ply.split(b"end_header")[0]
    with pytest.raises(NFEError, match="expected a .glb or .obj or .ply"):
        export(m, tmp_path / "head.stl")


def test_engine_mesh_on_tiny(tiny_engine):
    face = tiny_engine.generate(seed=1)
    with pytest.raises(NFEError, match=r"no opaque pixel.*--level L.*Auto Level.*runs from -?[\d.]+ to"):
        tiny_engine.mesh(face, resolution=64, texture_size=128)  # untrained weights: a transparent fog
    normalised, _ = tiny_engine._synthesise(face.ws)
    field = tiny_engine.generator.field(normalised, face.appearance)
    with torch.no_grad():
        values = grid.dense_grid(lambda p: field(p[None])[0][0, :, 0], 32)
    level = float(np.percentile(values, 90))  # some surface inside the fog
    m = tiny_engine.mesh(face, resolution=64, texture_size=128, uv_faces=2000, level=level)
    assert m.vertices.shape[1] == 3 and m.faces.max() < len(m.vertices)
    assert m.texture.shape == (128, 128, 3) and m.label_texture.shape == (128, 128)
    assert m.vertex_labels.shape == (len(m.vertices),) and m.vertex_labels.max() < 15
    assert m.stats["fine_evaluated"] < m.stats["dense"]


def test_dilation_grows_charts_by_their_nearest_texel():
    covered = np.zeros((9, 9), bool)
    covered[4, 2] = covered[4, 6] = True
    tex = np.zeros((9, 9, 3), np.float32)
    tex[4, 2], tex[4, 6] = (1, 0, 0), (0, 0, 1)
    labels = np.zeros((9, 9), np.uint8)
    labels[4, 2], labels[4, 6] = 3, 7
    grown, grown_labels = bake.dilate(covered, 1, tex, labels)
    np.testing.assert_array_equal(grown[3, 1], (1, 0, 0))  # diagonal neighbour: chessboard distance 1
    np.testing.assert_array_equal(grown[5, 7], (0, 0, 1))
    assert not grown[4, 4].any() and not grown[0, 0].any()  # two texels away from both: stays empty
    assert grown_labels[3, 3] == 3 and grown_labels[5, 5] == 7 and grown_labels[4, 4] == 0


def test_an_eg3d_model_gives_a_density_only_mesh_at_eg3d_s_level(tmp_path):
    """No geometry decoder: the one decoder's density at level 10 (EG3D's shape extraction), colour, no labels."""
    from nfe_engine.engine import Engine

    from ..eg3d_tiny import SEED, eg3d_tiny

    engine = Engine(eg3d_tiny(), "tiny_eg3d:test", torch.device("cpu"), precision="fp32")
    face = engine.generate(seed=SEED)
    m = engine.mesh(face, resolution=64, texture_size=128, uv_faces=2000)
    assert m.stats["level"] == grid.EG3D_LEVEL and m.stats["labels"] is False
    assert len(m.faces) >= 1000 and m.stats["watertight"]
    extent = m.vertices.max(0) - m.vertices.min(0)
    assert (extent > 0.2).all() and (np.abs(m.vertices) < 0.5).all()  # a solid inside the box, not a speck
    assert m.texture.shape == (128, 128, 3) and m.uvs is not None and m.texture.std() > 0
    assert m.label_texture is None and m.vertex_labels is None
    assert export(m, tmp_path / "head.glb") == {"mesh": str(tmp_path / "head.glb")}
    geom = next(iter(trimesh.load(tmp_path / "head.glb").geometry.values()))
    assert len(geom.faces) == len(m.faces) and "_LABEL" not in geom.vertex_attributes
    assert set(export(m, tmp_path / "head.obj")) == {"mesh", "material", "texture"}
    export(m, tmp_path / "head.ply")
    assert b"label" not in (tmp_path / "head.ply").read_bytes().split(b"end_header")[0]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["head.glb", "head.mtl", "head.obj", "head.ply", "head.png"]
    lower = engine.mesh(face, resolution=64, texture_size=0, level=5.0)  # a lower level grows the mesh
    assert lower.stats["level"] == 5.0 and np.ptp(lower.vertices, 0).sum() > extent.sum()


def test_a_face_without_a_surface_at_the_level_asks_for_one():
    from nfe_engine.engine import Engine

    from ..eg3d_tiny import eg3d_tiny

    engine = Engine(eg3d_tiny(surface=False), "tiny_eg3d:fog", torch.device("cpu"), precision="fp32")
    face = engine.generate(seed=1)
    with pytest.raises(NFEError, match=r"never reaches the surface level 10 .*--level L.*Auto Level.*runs from"):
        engine.mesh(face, resolution=32, texture_size=0)


def _tiny_surface(tiny_engine, seed=1):
    face = tiny_engine.generate(seed=seed)
    normalised, _ = tiny_engine._synthesise(face.ws)
    field = tiny_engine.generator.field(normalised, face.appearance)
    with torch.no_grad():
        values = grid.dense_grid(lambda p: field(p[None])[0][0, :, 0], 32)
    return face, float(np.percentile(values, 90))  # untrained weights: some surface inside the fog


def test_chunked_bake_equals_the_reference(tiny_engine, monkeypatch):
    """The bake that renders each view once and projects the points in chunks (only those facing a view)
    gives the mesh of the all-at-once reference: same vertices and faces, texture and vertex colours
    equal to float rounding, same labels; and the planned renders are the model's super-resolved output."""
    face, level = _tiny_surface(tiny_engine)
    options = dict(resolution=64, texture_size=256, uv_faces=2000, level=level)
    calls = []
    chunked = bake.project_views

    def small_chunks(*args, **kwargs):
        calls.append(args[4])
        return chunked(*args, **kwargs, chunk=5000)  # many chunks: the texels and vertices are ~40k points

    monkeypatch.setattr(bake, "project_views", small_chunks)
    fast = tiny_engine.mesh(face, **options)
    monkeypatch.setattr(
        bake,
        "project_views",
        lambda *a, **k: bake.project_views_reference(*a[:4], tiny_engine.cfg.image_resolution, *a[5:], **k),
    )
    ref = tiny_engine.mesh(face, **options)
    assert calls == [None]  # the size is planned inside the bake
    np.testing.assert_array_equal(fast.vertices, ref.vertices)
    np.testing.assert_array_equal(fast.faces, ref.faces)
    np.testing.assert_allclose(fast.texture, ref.texture, atol=1e-5)
    np.testing.assert_allclose(fast.vertex_colours, ref.vertex_colours, atol=1e-5)
    np.testing.assert_array_equal(fast.label_texture, ref.label_texture)
    assert fast.texture.std() > 0.01


def test_render_size_is_what_the_points_need_up_to_the_output(tiny_engine):
    r = tiny_engine.cfg.rendering
    assert bake.render_size(tiny_engine, 1.0, 2_000_000) == tiny_engine.cfg.image_resolution  # a 2048^2 texture
    points = int((r.focal * 100 / r.camera_radius) ** 2)  # spaced as 100-pixel renders' pixels
    assert bake.render_size(tiny_engine, 1.0, points) in (100, 101)
    assert bake.render_size(tiny_engine, 4.0, 4 * points) in (100, 101)  # density, not count


def test_raw_views_and_a_smaller_raster_bake_close_to_the_reference(tiny_engine):
    """Chunks leave the projection as the reference's; a coarser visibility raster moves little of the view
    weight; the neural image instead of the super-resolved one keeps the weights and changes the colours."""
    face, level = _tiny_surface(tiny_engine)
    m = tiny_engine.mesh(face, resolution=64, texture_size=0, level=level)
    args = (m.vertices, m.normals)
    mesh = (m.vertices, m.faces)
    ref, w_ref = bake.project_views_reference(tiny_engine, face, *args, 128, *mesh)
    fast, w = bake.project_views(tiny_engine, face, *args, 128, *mesh, superresolved=True, chunk=777)
    np.testing.assert_allclose(fast, ref, atol=1e-5)
    np.testing.assert_allclose(w, w_ref, rtol=1e-5, atol=1e-6)
    small, w_small = bake.project_views(tiny_engine, face, *args, 128, *mesh, raster_size=256)
    assert np.abs(w_small - w_ref).sum() < 0.02 * w_ref.sum()  # measured 0.6 %: views at grazing angles
    raw, w_raw = bake.project_views(tiny_engine, face, *args, 128, *mesh, superresolved=False)
    np.testing.assert_allclose(w_raw, w_ref, rtol=1e-5, atol=1e-6)  # visibility does not depend on the image
    assert raw.shape == ref.shape and np.isfinite(raw).all() and not np.allclose(raw, ref, atol=0.01)


def test_grid_chunks_do_not_change_the_grid():
    a, _ = grid.coarse_to_fine_grid(blob, 65, level=10.0, coarse=17)
    b, _ = grid.coarse_to_fine_grid(blob, 65, level=10.0, coarse=17, chunk=999)
    np.testing.assert_array_equal(a, b)
