"""The template head (issue 25): Anny fitted to a face, its mesh and files."""

from __future__ import annotations

import json
import struct

import numpy as np
import pytest
import torch

from nfe_engine.errors import NFEError
from nfe_engine.labels import label_index
from nfe_engine.mesh.template_fit import FitConfig, LabelledSurface, Template, fit_surface, surface_figures, umeyama


@pytest.fixture(scope="module")
def template() -> Template:
    return Template()


@pytest.fixture(scope="module")
def world_head():
    from nfe_engine.synthetic.world import SyntheticWorld

    world = SyntheticWorld()
    return world, world.scenes([world.params(seed=900_003)])[0]


def test_rest_vertices_are_annys_output_up_to_a_translation(template):
    """The fit's fast path (blendshapes only) is Anny's skinned head shifted: no bone is posed."""
    from nfe_engine.synthetic.anny_head import ANNY_TO_ENGINE

    g = torch.Generator().manual_seed(0)
    pheno = torch.rand(6, generator=g)
    local = 0.5 * torch.randn(len(template.head.local_change_labels), generator=g)
    actions = torch.zeros(52)
    actions[template.head.facial_action_labels.index("jawOpen")] = 0.7
    with torch.no_grad():
        full = template.head.model(
            phenotype_kwargs=pheno[None], local_changes_kwargs=local[None], facial_actions=actions[None]
        )
        full = full["vertices"][0] @ ANNY_TO_ENGINE.T
        fast = template.rest(pheno, local, actions)
    shift = (full - fast).mean(0)
    torch.testing.assert_close(fast + shift, full, atol=2e-6, rtol=0)


def test_quads_are_annys_and_cover_its_triangles(template):
    from nfe_engine.mesh.template import _quads

    quads, uvs, labels = _quads(template)
    assert quads.shape == (len(template.faces) // 2, 4) and uvs.shape == (len(quads), 4, 2)
    assert (uvs >= 0).all() and (uvs <= 1).all()
    assert len(np.unique(quads)) == template.vertex_count  # every vertex is in a quad
    # the two triangles of each quad hold its four vertices
    tri_sets = {frozenset(t) for t in template.faces.numpy().tolist()}
    covered = sum(
        any(frozenset(c) in tri_sets for c in ((a, b, c_), (a, b, d), (a, c_, d), (b, c_, d)))
        for a, b, c_, d in quads.tolist()
    )
    assert covered == len(quads)
    assert set(np.unique(labels)) >= {label_index(n) for n in ("skin", "eye", "nose", "lip", "ear", "mouth")}


def test_umeyama_recovers_a_similarity():
    rng = np.random.default_rng(1)
    src = rng.normal(size=(8, 3))
    angle = 0.4
    rot = np.array([[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]])
    dst = 1.7 * src @ rot.T + np.array([0.1, -0.2, 0.3])
    scale, rotation, translation = umeyama(src, dst)
    assert scale == pytest.approx(1.7)
    np.testing.assert_allclose(rotation, rot, atol=1e-9)
    np.testing.assert_allclose(translation, [0.1, -0.2, 0.3], atol=1e-9)


def test_fit_finds_the_world_head_it_is(template, world_head):
    """A world head is an Anny head: the figure of its own vertices is 0, and a short fit from Anny's mean
    shape gets within 1.5 % of its height (the default fit, 190 steps: 0.4 %)."""
    world, scene = world_head
    surface = LabelledSurface(scene.vertices.numpy(), scene.faces.numpy(), scene.labels.numpy(), 12000)
    exact = surface_figures(template, scene.vertices.numpy()[: template.vertex_count].astype(np.float32), surface)
    assert exact["chamfer_face"] < 1e-6
    fit = fit_surface(surface, FitConfig(steps=60, align_steps=20, target_points=12000), template)
    assert fit.stats["chamfer_face"] < 0.015
    assert set(fit.phenotype) == set(template.head.phenotype_labels)
    assert all(0 <= v <= 1 for v in fit.phenotype.values()) and all(-1 <= v <= 1 for v in fit.local_changes.values())
    assert fit.facial_actions == {}  # neutral unless asked


def test_points_past_the_neck_cut_are_left_out(template):
    """Skin below the template's open neck edge (the body) is past where any template shape reaches: the
    figure leaves it out, and a point beside the face still counts."""
    from nfe_engine.mesh.template_fit import beyond_edge

    v = template.rest(torch.full((6,), 0.5), torch.zeros(len(template.head.local_change_labels)), torch.zeros(52))
    v = v.numpy().astype(np.float64)
    edges = template.boundary_edges
    assert len(edges) == 42  # the neck's loop, not the right eyeball's gap
    neck = v[np.unique(edges)]
    below = neck[neck[:, 1] < np.median(neck[:, 1])] - np.array([0, 0.05, 0])  # 5 cm under the cut
    nose = v[template.faces.numpy()[template.face_labels.numpy() == label_index("nose")].reshape(-1)]
    beside = nose + np.array([0, 0, 0.02])  # 2 cm in front of the nose
    import igl

    points = np.concatenate([below, beside])
    _, _, closest = igl.point_mesh_squared_distance(points, v, template.faces.numpy())
    past = beyond_edge(closest, v, edges)
    assert past[: len(below)].all() and not past[len(below) :].any()


def test_covering_parts_are_tidied():
    """A covering part's stepped open edge is smoothed (shorter), and the piece stands PART_OFFSET of the head's
    height out along its normals, over the template's skin."""
    import trimesh

    from nfe_engine.mesh.template import PART_OFFSET, tidy_part

    sphere = trimesh.creation.icosphere(4)
    keep = sphere.triangles_center[:, 2] > 0.3  # a cap cut along triangle edges: a stepped rim
    used = np.unique(sphere.faces[keep])
    remap = np.full(len(sphere.vertices), -1)
    remap[used] = np.arange(len(used))
    faces, v = remap[sphere.faces[keep]], sphere.vertices[used].astype(np.float32)
    tidy = tidy_part(v, faces, height=2.0)
    cap = trimesh.Trimesh(v, faces, process=False)
    rim = np.unique(
        np.sort(cap.edges_sorted[trimesh.grouping.group_rows(cap.edges_sorted, require_count=1)], 1), axis=0
    )
    length = lambda x: np.linalg.norm(x[rim[:, 0]] - x[rim[:, 1]], axis=1).sum()
    assert length(tidy) < 0.95 * length(v)
    inner = np.setdiff1d(np.arange(len(v)), rim.reshape(-1))
    np.testing.assert_allclose(np.linalg.norm(tidy[inner] - v[inner], axis=1), PART_OFFSET * 2.0, rtol=1e-3)
    assert tidy.dtype == v.dtype
    # over a head that bulges through it (a sphere 2 % larger), the piece is lifted clear of the head
    head = trimesh.creation.icosphere(4, radius=1.02)
    over = tidy_part(v, faces, height=2.0, head=(head.vertices, head.faces))
    assert np.linalg.norm(over, axis=1).min() > 1.02 + 0.5 * PART_OFFSET * 2.0


def test_a_covering_part_is_made_whole():
    """A hole in a covering label (the label flickering on the sculpt) is filled, not one holding an ear, nor a
    detached piece such as an earring; the label's own specks are dropped."""
    import trimesh

    from nfe_engine.mesh.template import MIN_PART_FACES, _pieces

    head = trimesh.creation.icosphere(4)
    earring = trimesh.creation.icosphere(1, radius=0.1)  # 80 faces: under the fill share of the cap
    earring.apply_translation([2.0, 0, 0])
    both = trimesh.util.concatenate([head, earring])
    centres = both.triangles_center
    n_head = len(head.faces)
    cap = (centres[:, 2] > 0.2) & (np.arange(len(centres)) < n_head)
    hole = cap & (np.linalg.norm(centres - [0, 0, 1], axis=1) < 0.15)
    ear = cap & (np.linalg.norm(centres - [0.6, 0, 0.8], axis=1) < 0.15)
    speck = np.zeros(len(centres), bool)
    speck[np.flatnonzero((centres[:, 2] < -0.9) & (np.arange(len(centres)) < n_head))[:3]] = True
    keep = (cap & ~hole & ~ear) | speck
    face_part = ear.copy()
    whole = _pieces(keep, both.face_adjacency, face_part)
    assert whole[hole].all() and not whole[ear].any()  # filled; the ear left as it is
    assert not whole[n_head:].any()  # the detached piece is not taken in
    assert not whole[speck].any() and speck.sum() < MIN_PART_FACES


def test_texels_take_the_nearest_surface_colour_point():
    """The template's bake looks up each texel at the field surface's closest point (within the distance,
    faces asked to move only), with that surface's normal."""
    import trimesh

    from nfe_engine.mesh.extract import _closest_on

    sphere = trimesh.creation.icosphere(5)
    rng = np.random.default_rng(0)
    d = rng.normal(size=(30, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    points = np.concatenate([0.97 * d[:10], 0.5 * d[10:20], 0.97 * d[20:]])  # near, far, near but kept
    normals = np.tile([0.0, 0.0, 1.0], (30, 1))
    moves = np.arange(30) < 20
    moved, n = _closest_on(sphere, points, normals, moves, max_distance=0.1)
    np.testing.assert_allclose(np.linalg.norm(moved[:10], axis=1), 1.0, atol=2e-3)
    assert (np.einsum("kd,kd->k", n[:10], d[:10]) > 0.99).all()
    np.testing.assert_array_equal(moved[10:], points[10:])
    np.testing.assert_array_equal(n[10:], normals[10:])


def test_expressions_deform_only_the_face(template):
    """Every ARKit key moves nothing behind the ears (the back of the head stays put when a rig drives them)."""
    from nfe_engine.mesh.template import expression_keys
    from nfe_engine.mesh.template_fit import TemplateFit

    h = template.head
    fit = TemplateFit(
        {n: 0.5 for n in h.phenotype_labels}, {}, {}, 1.0, np.eye(3), np.zeros(3), np.zeros((0, 3), np.float32)
    )
    with torch.no_grad():
        neutral = template.rest(torch.full((6,), 0.5), torch.zeros(len(h.local_change_labels)), torch.zeros(52))
    keys = expression_keys(template, fit, lambda v: v)
    assert list(keys) == h.facial_action_labels and len(keys) == 52
    ears = neutral.numpy()[template.faces.numpy()[template.face_labels.numpy() == label_index("ear")]].reshape(-1, 3)
    behind = neutral.numpy()[:, 2] < ears[:, 2].min()
    moved = np.zeros(len(neutral), bool)
    for key in keys.values():
        moved |= np.linalg.norm(key - neutral.numpy(), axis=1) > 1e-5
    assert moved.any() and not (moved & behind).any()
    jaw = np.linalg.norm(keys["jawOpen"] - neutral.numpy(), axis=1)
    lips = np.unique(template.faces.numpy()[template.face_labels.numpy() == label_index("lip")])
    assert jaw[lips].max() > 0.01  # metres: the mouth opens


def _glb_json(data: bytes) -> dict:
    magic, version, total = struct.unpack("<III", data[:12])
    assert (magic, version, total) == (0x46546C67, 2, len(data))
    length, kind = struct.unpack("<II", data[12:20])
    assert kind == 0x4E4F534A and length % 4 == 0
    return json.loads(data[20 : 20 + length])


def _ply_faces(data: bytes) -> tuple[int, list[int]]:
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode()
    nv = int(header.split("element vertex ")[1].split()[0])
    nf = int(header.split("element face ")[1].split()[0])
    offset, sizes = end + nv * 15, []
    for _ in range(nf):
        sizes.append(data[offset])
        offset += 1 + 4 * data[offset]
    assert offset == len(data)
    return nv, sizes


@pytest.fixture(scope="module")
def default_template(tmp_path_factory):
    """The default model's face 900003 as a template mesh, written as GLB, OBJ and PLY (small settings)."""
    from nfe_engine.engine import Engine
    from nfe_engine.mesh.extract import MeshConfig
    from nfe_engine.mesh.template import build_template_mesh
    from nfe_engine.mesh.template_export import export_template

    engine = Engine.load("default")
    face = engine.generate(seed=900_003)
    mesh = build_template_mesh(
        engine,
        face,
        MeshConfig(resolution=96, texture_size=256, uv_faces=4000),
        FitConfig(steps=40, align_steps=20, resolution=64, target_points=8000),
    )
    folder = tmp_path_factory.mktemp("template")
    written = {ext: export_template(mesh, folder / f"head.{ext}") for ext in ("glb", "obj", "ply")}
    return mesh, written


def test_template_mesh_parts(default_template):
    mesh, _ = default_template
    names = [p.name for p in mesh.parts]
    assert names[:3] == ["head", "eye.L", "eye.R"]
    assert set(names[3:]) <= {"glasses", "earring", "necklace", "cloth", "hair", "hat"} and "hair" in names
    head = mesh.parts[0]
    assert head.faces.shape[1] == 4 and len(head.shape_keys) == 52
    assert head.uvs.shape == (*head.faces.shape, 2)
    assert set(np.unique(head.vertex_labels)) >= {label_index(n) for n in ("skin", "nose", "lip", "ear", "neck")}
    assert mesh.parts[1].vertices[:, 0].mean() > 0 > mesh.parts[2].vertices[:, 0].mean()  # +x: the head's left
    assert set(mesh.parts[1].shape_keys) >= {"eyeLookUpLeft", "eyeLookInLeft"}
    assert mesh.textures["template"].shape == (256, 256, 3) and mesh.stats["uv_coverage"] > 0.1
    # the texture is the face's: texels of the face region are not black
    assert mesh.textures["template"].mean() > 0.05


def test_template_files(default_template):
    mesh, written = default_template
    head = mesh.parts[0]
    doc = _glb_json(open(written["glb"]["mesh"], "rb").read())
    assert [n["name"] for n in doc["nodes"]] == [p.name for p in mesh.parts]
    assert doc["nodes"][0]["children"] == list(range(1, len(mesh.parts)))
    assert doc["meshes"][0]["extras"]["targetNames"] == list(head.shape_keys)
    assert len(doc["meshes"][0]["primitives"][0]["targets"]) == 52
    assert len(doc["images"]) == len(mesh.textures)
    obj = open(written["obj"]["mesh"]).read().splitlines()
    quads = sum(1 for line in obj if line.startswith("f ") and len(line.split()) == 5)
    assert quads == sum(len(p.faces) for p in mesh.parts if p.faces.shape[1] == 4)
    assert [line[2:] for line in obj if line.startswith("o ")] == [p.name for p in mesh.parts]
    nv, sizes = _ply_faces(open(written["ply"]["mesh"], "rb").read())
    assert nv == sum(len(p.vertices) for p in mesh.parts) and sizes.count(4) == quads
    bundle = np.load(written["glb"]["bundle"])
    assert list(bundle["part_names"]) == [p.name for p in mesh.parts]
    np.testing.assert_array_equal(bundle["part0_faces"], head.faces)
    assert list(bundle["part0_shape_key_names"]) == list(head.shape_keys)
    np.testing.assert_array_equal(bundle["part0_shape_keys"][0], head.shape_keys[next(iter(head.shape_keys))])


def test_a_surface_with_no_head_is_refused(tiny_engine):
    """Random weights: a clear error, no mesh."""
    face = tiny_engine.generate(seed=3)
    with pytest.raises(NFEError, match="head|surface|level"):
        tiny_engine.fit_template(face, steps=5, align_steps=5, resolution=48)


def test_eg3d_faces_are_labelled_by_the_parser():
    """A model without a geometry decoder: the sculpt's labels are the parser's reading of the bake views."""
    from nfe_engine.engine import Engine
    from nfe_engine.labels import NUM_LABELS
    from nfe_engine.mesh.extract import MeshConfig, build_mesh
    from nfe_engine.mesh.template_fit import surface_labels

    from ..eg3d_tiny import SEED, eg3d_tiny

    engine = Engine(eg3d_tiny(), "eg3d_tiny", torch.device("cpu"), precision="fp32")
    face = engine.generate(seed=SEED)
    sculpt = build_mesh(engine, face, MeshConfig(resolution=48, texture_size=0, bake="decoder"))
    assert sculpt.vertex_labels is None
    labels = surface_labels(engine, face, sculpt)
    assert labels.shape == (len(sculpt.vertices),) and labels.max() < NUM_LABELS
