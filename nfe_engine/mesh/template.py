"""`Engine.mesh(topology="template")`: the fitted Anny head as a rig-ready mesh set.

- the head: Anny's MakeHuman topology (its quads kept), its MakeHuman UVs (one layer, per corner), a texture baked
  from the face onto those UVs (the bake views of `bake.BAKE_VIEWS`, which see every side of a head; points no
  view sees take the field's own colour; seams dilated), a label per vertex (Anny's parts, the brows where the
  face's geometry decoder puts them), and the 52 ARKit expressions as shape keys, each Anny's blendshape at the
  fitted shape;
- the eyes (eye.L, eye.R), their own parts with the same texture and the expressions that move them;
- the parts the template does not model (hair, hat, glasses, cloth, earrings, necklace) as the sculpt's
  marching-cubes pieces of those labels, each its own part with the sculpt's texture (`parts=False`: left out).
All in world units (y up, the face toward +z), times `scale`.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field

import numpy as np
import torch
import trimesh

from ..errors import NFEError
from ..labels import label_index
from .extract import MeshConfig, bake_surface, build_mesh, face_field
from .template_fit import (
    COVERING_LABELS,
    FACE_LABELS,
    FitConfig,
    Template,
    default_template,
    fit_template,
    surface_labels,
)

MIN_PART_FACES = 50  # a covering label with fewer sculpt faces than this is noise, not a part
TRANSFER_DISTANCE = 0.05  # the bake takes the colour of the field's surface within this share of the head's height


@dataclass
class MeshPart:
    """One object of a template mesh. Faces are quads (F, 4) or triangles (F, 3); `uvs` are per face corner
    (F, k, 2) in [0, 1], v up; `shape_keys` are absolute positions (V, 3) by ARKit name."""

    name: str
    vertices: np.ndarray  # (V, 3) float32
    faces: np.ndarray  # (F, k) int64
    uvs: np.ndarray  # (F, k, 2) float32
    texture: str  # key into TemplateMesh.textures
    vertex_labels: np.ndarray | None = None  # (V,) uint8
    shape_keys: dict[str, np.ndarray] = field(default_factory=dict)

    def triangles(self) -> tuple[np.ndarray, np.ndarray]:
        """Faces as triangles (T, 3) and their corner UVs (T, 3, 2): a quad (a, b, c, d) is (a, b, c), (c, d, a)."""
        if self.faces.shape[1] == 3:
            return self.faces, self.uvs
        f, uv = self.faces, self.uvs
        tris = np.stack([f[:, [0, 1, 2]], f[:, [2, 3, 0]]], 1).reshape(-1, 3)
        tri_uvs = np.stack([uv[:, [0, 1, 2]], uv[:, [2, 3, 0]]], 1).reshape(-1, 3, 2)
        return tris, tri_uvs


@dataclass
class TemplateMesh:
    parts: list[MeshPart]  # parts[0] is the head; the others are its children
    textures: dict[str, np.ndarray]  # name -> (T, T, 3) float in [0, 1], sRGB, row 0 = v 1
    fit: object = None  # the TemplateFit
    stats: dict = field(default_factory=dict)


def split_corners(faces: np.ndarray, uvs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vertices split where their corners' UVs differ (as glTF and a UV bake need): faces (F, k) with corner UVs
    (F, k, 2) -> new faces (F, k), per-vertex UVs (V', 2), the original vertex of each new one (V',)."""
    k = faces.shape[1]
    corner_uv = np.round(uvs.reshape(-1, 2).astype(np.float64) * (1 << 20)).astype(np.int64)
    key = np.concatenate([faces.reshape(-1, 1), corner_uv], 1)
    unique, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    return inverse.reshape(-1, k), uvs.reshape(-1, 2)[first].astype(np.float32), unique[:, 0]


def _quads(template: Template) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Anny's quads (Q, 4), their corner UVs (Q, 4, 2) and labels (Q,): a quad takes the label of a triangle
    of Anny's triangulated head that it contains."""
    from ..synthetic.anny_head import anny_quads

    quads, uv_index, uv = anny_quads()
    tris = template.faces.numpy()
    index = {tuple(sorted(t)): i for i, t in enumerate(tris.tolist())}
    owner = np.full(len(quads), -1, np.int64)
    for q, (a, b, c, d) in enumerate(quads.tolist()):
        for tri in ((a, b, c), (a, b, d), (a, c, d), (b, c, d)):
            i = index.get(tuple(sorted(tri)))
            if i is not None:
                owner[q] = i
                break
    if (owner < 0).any() or quads.max() >= template.vertex_count:
        raise NFEError("Anny's quad and triangle heads do not match in this version of Anny: quads cannot be kept")
    return quads, uv[uv_index], template.face_labels.numpy()[owner]


def _subset(vertices: np.ndarray, faces: np.ndarray, keep: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The faces `keep` (bool (F,)) with their vertices renumbered -> faces, the vertices kept (indices)."""
    used = np.unique(faces[keep])
    remap = np.full(len(vertices), -1, np.int64)
    remap[used] = np.arange(len(used))
    return remap[faces[keep]], used, remap


def expression_keys(template: Template, fit, placed) -> dict[str, np.ndarray]:
    """The 52 ARKit expressions at the fitted shape: name -> vertices (V, 3), each expression at 1 over the
    fitted neutral (the fit's own expression, if one was fitted, stays in the basis)."""
    h = template.head
    pheno = torch.tensor([fit.phenotype[n] for n in h.phenotype_labels])
    local = torch.zeros(len(h.local_change_labels))
    for name, value in fit.local_changes.items():
        local[h.local_change_labels.index(name)] = value
    actions = torch.zeros(len(h.facial_action_labels))
    for name, value in fit.facial_actions.items():
        actions[h.facial_action_labels.index(name)] = value
    keys = {}
    with torch.no_grad():
        basis = template.rest(pheno, local, actions)
        for i, name in enumerate(h.facial_action_labels):
            a = torch.zeros_like(actions)
            a[i] = 1.0
            moved = template.rest(pheno, local, a) - template.rest(pheno, local, torch.zeros_like(actions))
            keys[name] = placed(basis + moved).numpy().astype(np.float32)
    return keys


def build_template_mesh(
    engine,
    face,
    cfg: MeshConfig | None = None,
    fit_cfg: FitConfig | None = None,
    parts: bool = True,
    template: Template | None = None,
    progress=None,
) -> TemplateMesh:
    """The fitted template head, its eyes and (with `parts`) the covering parts; see the module's docstring."""
    cfg = cfg or MeshConfig()
    report = progress or (lambda stage: None)
    if not 64 <= cfg.texture_size <= 8192:
        raise NFEError(f"texture size must be between 64 and 8192, got {cfg.texture_size}")
    template = template or default_template()
    t0 = time.perf_counter()
    report("fit")
    fit = fit_template(engine, face, fit_cfg, template)
    t_fit = time.perf_counter()
    if parts:  # the covering parts are pieces of the sculpt at the mesh settings; else the fit's occludes the bake
        report("sculpt")
        sculpt = build_mesh(engine, face, cfg)
        occluder = trimesh.Trimesh(sculpt.vertices / cfg.scale, sculpt.faces, process=False)
    else:
        sculpt = fit.sculpt
        occluder = trimesh.Trimesh(sculpt.vertices, sculpt.faces, process=False)
    t_sculpt = time.perf_counter()

    rotation = torch.from_numpy(fit.rotation).float()
    translation = torch.from_numpy(fit.translation).float()

    def placed(v: torch.Tensor) -> torch.Tensor:
        return fit.scale * (v @ rotation.T) + translation

    vertices = fit.vertices
    quads, quad_uvs, quad_labels = _quads(template)
    field_ = face_field(engine, face)
    vertex_labels = _vertex_labels(template, vertices, quads, quad_labels, field_)
    keys = expression_keys(template, fit, placed)

    report("bake")
    split_faces, split_uvs, origin = split_corners(quads, quad_uvs)
    tris = np.concatenate([split_faces[:, [0, 1, 2]], split_faces[:, [2, 3, 0]]])
    v_split = vertices[origin].astype(np.float64)
    head = trimesh.Trimesh(vertices, np.concatenate([quads[:, [0, 1, 2]], quads[:, [2, 3, 0]]]), process=False)
    normals = np.asarray(head.vertex_normals, np.float32)[origin]
    # the texels take the colour of the field's surface nearest them (the mouth's inside keeps its own)
    onto = (TRANSFER_DISTANCE * fit.stats["head_height"], np.tile(quad_labels != label_index("mouth"), 2))
    texture, _, _, _, coverage = bake_surface(
        engine, face, field_, v_split, tris, split_uvs, normals, cfg, occluder, onto
    )
    t_bake = time.perf_counter()

    eye = quad_labels == label_index("eye")
    left = vertices[quads].mean(1)[:, 0] > 0  # +x is the head's left
    out = []
    for name, keep in (("head", ~eye), ("eye.L", eye & left), ("eye.R", eye & ~left)):
        f, used, _ = _subset(vertices, quads, keep)
        moving = {
            k: v[used] * cfg.scale
            for k, v in keys.items()
            if name == "head" or np.abs(v[used] - vertices[used]).max() > 1e-6
        }
        out.append(
            MeshPart(name, vertices[used] * cfg.scale, f, quad_uvs[keep], "template", vertex_labels[used], moving)
        )
    textures = {"template": texture}
    if parts:
        labels = sculpt.vertex_labels
        if labels is None:  # a model without a geometry decoder: the parser's reading of its renders
            labels = surface_labels(engine, face, dataclasses.replace(sculpt, vertices=sculpt.vertices / cfg.scale))
        head_part = out[0]
        head_mesh = (head_part.vertices, head_part.triangles()[0])
        covering = _covering_parts(sculpt, labels, fit.stats["head_height"] * cfg.scale, head_mesh)
        out += covering
        if covering:
            textures["sculpt"] = sculpt.texture
    t_end = time.perf_counter()
    stats = {
        "fit": fit.stats,
        "sculpt": sculpt.stats if parts else None,
        "parts": [p.name for p in out],
        "quads": int(len(quads)),
        "shape_keys": len(keys),
        "uv_coverage": coverage,
        "seconds": {
            "fit": round(t_fit - t0, 2),
            "sculpt": round(t_sculpt - t_fit, 2),
            "bake": round(t_bake - t_sculpt, 2),
            "parts": round(t_end - t_bake, 2),
        },
    }
    return TemplateMesh(out, textures, fit, stats)


def _vertex_labels(template: Template, vertices, quads, quad_labels, field_) -> np.ndarray:
    """A label per template vertex: that of the first quad using it (Anny's parts), with the skin the face's
    geometry decoder calls brow made brow (where this face has its brows)."""
    labels = np.zeros(len(vertices), np.uint8)
    labels[quads[::-1].reshape(-1)] = np.repeat(quad_labels[::-1], 4)
    if field_.disentangled:
        with torch.no_grad():
            _, feats = field_(torch.from_numpy(vertices.astype(np.float32))[None])
        said = feats[0, :, 32:].argmax(-1).numpy()
        skin = labels == label_index("skin")
        labels[skin & (said == label_index("brow"))] = label_index("brow")
    return labels


def _covering_parts(sculpt, vertex_labels: np.ndarray, height: float, head=None) -> list[MeshPart]:
    """The sculpt's faces of each covering label (the label two or three of a face's vertices share) as parts,
    with the sculpt's UVs, made whole (`_pieces`), then `tidy_part` at the head's `height` over `head`."""
    if sculpt.uvs is None:
        return []
    lab = vertex_labels[sculpt.faces]
    face_labels = np.where(lab[:, 1] == lab[:, 2], lab[:, 1], lab[:, 0])
    first, weld = _weld(sculpt.vertices, 1e-6 * height)
    whole = trimesh.Trimesh(sculpt.vertices[first], weld[sculpt.faces], process=False)  # adjacent across seams
    face_part = np.isin(face_labels, [label_index(n) for n in FACE_LABELS if n != "skin"])
    out = []
    for name in COVERING_LABELS:
        keep = face_labels == label_index(name)
        if keep.sum() < MIN_PART_FACES:
            continue
        keep = _pieces(keep, whole.face_adjacency, face_part)
        if not keep.any():
            continue
        f, used, _ = _subset(sculpt.vertices, sculpt.faces, keep)
        labels = np.full(len(used), label_index(name), np.uint8)
        vertices = tidy_part(sculpt.vertices[used], f, height, head)
        out.append(MeshPart(name, vertices, f, sculpt.uvs[sculpt.faces[keep]], "sculpt", labels))
    return out


def _pieces(keep: np.ndarray, adjacency: np.ndarray, face_part: np.ndarray) -> np.ndarray:
    """A covering label's faces (F,) bool made whole: the holes in it (the other faces' pieces it surrounds,
    under HOLE_SHARE of its size, with no face part such as an ear in them: the label flickers along the
    sculpt's surface) filled, then its pieces under MIN_PART_FACES dropped. face_part (F,) bool."""

    def components(mask):
        labels = trimesh.graph.connected_component_labels(adjacency[mask[adjacency].all(axis=1)], node_count=len(mask))
        return labels, np.bincount(labels[mask], minlength=labels.max() + 1)

    holes, size = components(~keep)
    parts = np.bincount(holes[~keep & face_part], minlength=len(size)) > 0
    across = adjacency[keep[adjacency].sum(axis=1) == 1]  # face pairs across the label's edge
    outside = np.where(keep[across[:, 0]], across[:, 1], across[:, 0])
    touches = np.bincount(holes[outside], minlength=len(size)) > 0  # not a detached piece such as an earring
    fill = (size < HOLE_SHARE * keep.sum()) & ~parts & touches
    fill[np.argmax(size)] = False  # the rest of the head
    keep = keep | (~keep & fill[holes])
    pieces, size = components(keep)
    return keep & (size[pieces] >= MIN_PART_FACES)


HOLE_SHARE = 0.05
PART_OFFSET = 0.004  # covering parts stand this share of the head's height off the sculpt's surface
EDGE_SMOOTHING = 5  # passes of smoothing along a covering part's open edge
MAX_LIFT = 0.05  # a covering part is lifted over the head by at most this share of the head's height
LIFT_SMOOTHING = 4  # passes spreading a covering part's lift over the head to its neighbours


def _weld(vertices: np.ndarray, tolerance: float) -> tuple[np.ndarray, np.ndarray]:
    """The sculpt's vertices (V, 3) are split along its UV seams: one index per position, within `tolerance`.
    -> first (W,), a vertex of each position; weld (V,), each vertex's position."""
    _, first, weld = np.unique(np.round(vertices / tolerance), axis=0, return_index=True, return_inverse=True)
    return first, weld.reshape(-1)


def tidy_part(vertices: np.ndarray, faces: np.ndarray, height: float, head=None) -> np.ndarray:
    """A covering part's vertices (V, 3) of faces (F, 3) made fit to keep: its open edge, which cuts the sculpt
    along a label boundary in marching-cubes steps, smoothed along itself; then the whole piece moved out along
    its normals by PART_OFFSET of the head's `height`, and (with `head` = (vertices, triangles) of the template
    head) every vertex less than that above the head's surface set that far above it: the template's skin,
    fitted to the face and not to the hair, does not show through a hairline, a cap of hair or a collar."""
    first, weld = _weld(vertices, 1e-6 * height)  # the seams must neither count as open edges nor open
    v, faces = vertices[first].astype(np.float64), weld[faces]
    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    unique, counts = np.unique(edges, axis=0, return_counts=True)

    def neighbour_mean(x, pairs):
        total = np.zeros_like(x)
        np.add.at(total, pairs[:, 0], x[pairs[:, 1]])
        degree = np.bincount(pairs[:, 0], minlength=len(x))
        return total / np.maximum(degree, 1).reshape((-1,) + (1,) * (x.ndim - 1)), degree > 0

    rim = unique[counts == 1]
    if len(rim):
        rim = np.concatenate([rim, rim[:, ::-1]])
        for _ in range(EDGE_SMOOTHING):
            mean, on = neighbour_mean(v, rim)
            v[on] = 0.5 * v[on] + 0.5 * mean[on]
    gap = PART_OFFSET * height
    normals = trimesh.Trimesh(v, faces, process=False).vertex_normals
    v = v + gap * normals
    if head is not None:  # lift what lies in or on the head out over it, smoothly: under hair, Anny's skull
        import igl

        from .template_fit import beyond_edge, neck_edges

        head_v, head_f = (np.ascontiguousarray(x, t) for x, t in zip(head, (np.float64, np.int64)))
        open_edges = neck_edges(head_f)
        pairs = np.concatenate([unique, unique[:, ::-1]])
        lifted = np.zeros(len(v))
        for _ in range(2):
            signed, _, closest, head_normals = igl.signed_distance(
                v, head_v, head_f, sign_type=igl.SIGNED_DISTANCE_TYPE_PSEUDONORMAL
            )
            lift = np.clip(gap - signed, 0, None)
            lift[beyond_edge(closest, head_v, open_edges)] = 0  # past the neck's cut: nothing to clear
            for _ in range(LIFT_SMOOTHING):
                lift = np.maximum(lift, 0.5 * (lift + neighbour_mean(lift, pairs)[0]))
            lift = np.minimum(lift, MAX_LIFT * height - lifted)  # in all, at most MAX_LIFT
            lifted += lift
            v = v + lift[:, None] * head_normals
    return v[weld].astype(vertices.dtype)
