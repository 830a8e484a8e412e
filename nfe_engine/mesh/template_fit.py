"""`Engine.fit_template`: Anny's head (the template: MakeHuman topology, UVs, eyes, tongue, 52 ARKit
expressions) fitted to a face's own geometry.

The target is the face's surface from its density grid (the sculpt's marching cubes, `extract.build_mesh`
without a texture) with a label at every point: the geometry decoder's, or for a model without one (EG3D
weights) the face parser's reading of renders from several views, projected onto the points the views see
(`surface_labels`). Anny's shape (phenotypes in 0..1, the local changes that move the head in -1..1, and the
expression if asked) and a similarity transform are fitted by Adam through Anny's own blendshapes:
- surface: each template point (samples on its triangles) to the nearest target point along the target's
  normal, and each target point of the face region to the nearest template point; template points whose
  nearest target point is hair, hat, glasses, cloth or jewellery are ignored (those cover the head: the
  template does not model them), and pairs farther apart than `trim` (in units of the template head's height);
- soft landmarks: the same two-way distance per label (nose, lips, eyes, ears, brows, left and right apart),
  so that parts land on parts; the fit starts from a similarity aligning the labels' centroids (Umeyama);
- a prior pulling the local changes toward Anny's mean shape.
Anny's vertices in rest pose are its blendshapes' sum (equal to its skinned output up to a translation when
no bone is posed: checked in tests), which makes a step ~10x cheaper than Anny's full forward.
"""

from __future__ import annotations

import functools
import math
import time
from dataclasses import dataclass, field

import numpy as np
import torch

from ..errors import NFEError
from ..labels import label_index

# what the template models, and what covers it (ignored by the fit)
TEMPLATE_LABELS = ("skin", "brow", "eye", "nose", "mouth", "lip", "ear", "neck")
FACE_LABELS = ("skin", "brow", "eye", "nose", "lip", "ear")  # the region the fit is measured on
LANDMARK_LABELS = ("nose", "lip", "eye", "ear", "brow")
COVERING_LABELS = ("glasses", "earring", "necklace", "cloth", "hair", "hat")
SIDED = ("eye", "ear", "brow")  # landmarks taken left and right apart
MIN_LANDMARK_POINTS = 20
MAX_CHAMFER = 0.06  # a fit farther than this (of the head's height) from the surface found no head there


@dataclass
class FitConfig:
    steps: int = 150
    align_steps: int = 40  # the first steps fit the similarity transform only
    lr: float = 0.03
    resolution: int = 128  # density grid of the target surface
    target_points: int = 24000  # target points kept (a random subset of the surface's vertices)
    trim: float = 0.08  # pairs farther apart than this fraction of the head's height are ignored
    landmark_weight: float = 0.1
    shape_prior: float = 1e-5
    expression: bool = False  # also fit the 52 expressions (else neutral)
    visibility_every: int = 50  # steps between tests of which template points the views see
    match_every: int = 5  # steps between updates of the nearest-point correspondences
    seed: int = 0


@dataclass
class TemplateFit:
    """The fitted template: Anny's parameters, the similarity placing it in the engine's world, the fitted
    vertices (V, 3) in world units, and figures."""

    phenotype: dict[str, float]
    local_changes: dict[str, float]
    facial_actions: dict[str, float]
    scale: float
    rotation: np.ndarray  # (3, 3)
    translation: np.ndarray  # (3,)
    vertices: np.ndarray  # (V, 3) float32
    stats: dict = field(default_factory=dict)
    sculpt: object = field(default=None, repr=False, compare=False)  # the target's HeadMesh (fit_template)


class Template:
    """Anny's head for fitting: its triangles, per-triangle labels and fixed surface samples, and its
    rest-pose vertices as a differentiable function of its parameters (Anny's frame turned to the engine's)."""

    SAMPLE_BARYCENTRICS = torch.tensor(
        [[1 / 3, 1 / 3, 1 / 3], [2 / 3, 1 / 6, 1 / 6], [1 / 6, 2 / 3, 1 / 6], [1 / 6, 1 / 6, 2 / 3]]
    )

    def __init__(self, head=None):
        from ..synthetic.anny_head import ANNY_TO_ENGINE, anny_head

        self.head = head or anny_head()
        m = self.head.model
        self._to_engine = ANNY_TO_ENGINE
        self.faces = m.faces.long()
        self.face_labels = self.head.topology.labels.clone()
        brow = (self.head.topology.brow_strength > 0.65) & (self.face_labels == label_index("skin"))
        self.face_labels[brow] = label_index("brow")
        self.vertex_count = int(m.template_vertices.shape[0])
        neutral = self.rest(torch.full((6,), 0.5), torch.zeros(len(self.head.local_change_labels)), torch.zeros(52))
        moved = []
        for i in range(len(self.head.local_change_labels)):
            x = torch.zeros(len(self.head.local_change_labels))
            x[i] = 1.0
            moved.append(float((self.rest(torch.full((6,), 0.5), x, torch.zeros(52)) - neutral).norm(dim=-1).max()))
        self.shape_changes = [i for i, d in enumerate(moved) if d > 1e-3]  # those that move the head
        samples = self.face_labels.repeat_interleave(len(self.SAMPLE_BARYCENTRICS))
        self.sample_faces = torch.arange(len(self.faces)).repeat_interleave(len(self.SAMPLE_BARYCENTRICS))
        self.sample_bary = self.SAMPLE_BARYCENTRICS.repeat(len(self.faces), 1)
        interior = torch.zeros(len(self.faces), dtype=torch.bool)
        interior |= self.face_labels == label_index("mouth")  # mouth cavity, tongue
        interior |= (self.face_labels == label_index("eye")) & ~self.head.topology.eye_front
        keep = (~interior).repeat_interleave(len(self.SAMPLE_BARYCENTRICS))
        self.sample_faces, self.sample_bary, self.sample_labels = (
            self.sample_faces[keep],
            self.sample_bary[keep],
            samples[keep],
        )
        self.boundary_edges = neck_edges(self.faces.numpy())  # (B, 2): where the head stops

    def rest(self, phenotype: torch.Tensor, local_changes: torch.Tensor, facial_actions: torch.Tensor) -> torch.Tensor:
        """phenotype (6,) in 0..1, local_changes (256,), facial_actions (52,) -> vertices (V, 3), engine axes,
        metres, differentiable."""
        m = self.head.model
        _, p, lc, fa = m.get_tensor_inputs(None, phenotype[None], local_changes[None], facial_actions[None])
        coefficients = m._get_phenotype_blendshape_coefficients(p, lc, fa)
        return m.get_rest_vertices(coefficients)[0] @ self._to_engine.T

    def samples(self, vertices: torch.Tensor) -> torch.Tensor:
        """Surface samples (S, 3) of `vertices` (V, 3): fixed barycentric points on the outer triangles."""
        corners = vertices[self.faces[self.sample_faces]]  # (S, 3, 3)
        return (self.sample_bary[:, :, None] * corners).sum(1)


def neck_edges(faces: np.ndarray) -> np.ndarray:
    """The longest loop (B, 2) of the open edges (those only one face has) of `faces` (F, 3): the neck's cut
    (Anny's right eyeball has a small gap of its own, which no target point lies past)."""
    import trimesh

    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    edges = edges[trimesh.grouping.group_rows(edges, require_count=1)]
    if not len(edges):  # closed
        return edges.reshape(0, 2)
    loop = trimesh.graph.connected_component_labels(edges, node_count=int(faces.max()) + 1)[edges[:, 0]]
    return edges[loop == np.argmax(np.bincount(loop))]


def beyond_edge(closest: np.ndarray, vertices: np.ndarray, edges: np.ndarray, tolerance: float = 1e-6) -> np.ndarray:
    """Which points (P,) have their closest point on the template (`closest` (P, 3)) on one of its open
    `edges` (B, 2): target points past where the template stops (the body below the neck's cut), which no
    template shape can reach, so fit and figures leave them out (boundary rejection, as in range-scan ICP)."""
    if not len(edges):  # a closed surface stops nowhere
        return np.zeros(len(closest), bool)
    a, b = vertices[edges[:, 0]], vertices[edges[:, 1]]  # (B, 3)
    ab = b - a
    t = np.clip(((closest[:, None] - a) * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-18), 0, 1)
    gap = np.linalg.norm(closest[:, None] - (a + t[..., None] * ab), axis=-1).min(axis=1)
    return gap < tolerance * max(float(np.ptp(vertices, axis=0).max()), 1e-9)


@functools.lru_cache(maxsize=1)
def default_template() -> Template:
    """The process-wide template: building one evaluates Anny once per local change (to find those that move
    the head), a few seconds that every fit and mesh would otherwise pay again."""
    return Template()


def _rotation(rotvec: torch.Tensor) -> torch.Tensor:
    """Rodrigues: axis-angle (3,) -> rotation (3, 3), differentiable at 0."""
    theta = rotvec.norm().clamp(min=1e-12)
    k = rotvec / theta
    zero = torch.zeros((), dtype=rotvec.dtype)
    kx = torch.stack([zero, -k[2], k[1], k[2], zero, -k[0], -k[1], k[0], zero]).reshape(3, 3)
    return torch.eye(3) + torch.sin(theta) * kx + (1 - torch.cos(theta)) * (kx @ kx)


def umeyama(source: np.ndarray, target: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """The similarity (scale, rotation (3, 3), translation (3,)) taking points `source` (N, 3) nearest to
    `target` (N, 3) in least squares (Umeyama 1991): target ~ scale * rotation @ source + translation."""
    mu_s, mu_t = source.mean(0), target.mean(0)
    a, b = source - mu_s, target - mu_t
    u, d, vt = np.linalg.svd(b.T @ a / len(source))
    sign = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        sign[2, 2] = -1
    rotation = u @ sign @ vt
    scale = float(np.trace(np.diag(d) @ sign) / max((a**2).sum() / len(source), 1e-18))
    return scale, rotation, mu_t - scale * rotation @ mu_s


def _landmark_groups(points: np.ndarray, labels: np.ndarray) -> dict[str, np.ndarray]:
    """Indices of each landmark group in `points`: 'nose', 'lip', 'eye.L', 'eye.R', ... (+x is the head's left)."""
    groups = {}
    for name in LANDMARK_LABELS:
        idx = np.flatnonzero(labels == label_index(name))
        if name in SIDED:
            groups[f"{name}.L"] = idx[points[idx, 0] > 0]
            groups[f"{name}.R"] = idx[points[idx, 0] <= 0]
        else:
            groups[name] = idx
    return groups


def head_height(points: np.ndarray) -> float:
    """The unit of the figures: the vertical extent of a head's skin and face parts that the views see, `points`
    (N, 3) (the 1st to the 99th percentile: a stray point does not change it)."""
    lo, hi = np.percentile(points[:, 1], [1, 99]) if len(points) else (0.0, 0.0)
    return float(hi - lo)


class LabelledSurface:
    """A target surface: a mesh (vertices (V, 3), faces (F, 3), a label per face) with its distance queries
    (libigl's AABB tree) and area-weighted samples of the part the bake views see (`points`, `normals`, `labels`),
    so that what is inside (the mouth, eye sockets, a cut neck's inside) takes no part in a fit or a figure."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, face_labels: np.ndarray, samples: int, seed: int = 0):
        import igl

        self.vertices = np.ascontiguousarray(vertices, np.float64)
        self.faces = np.ascontiguousarray(faces, np.int64)
        self.face_labels = np.asarray(face_labels)
        self.tree = igl.AABB()
        self.tree.init(self.vertices, self.faces)
        rng = np.random.default_rng(seed)
        v, f = self.vertices, self.faces
        cross = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
        area = 0.5 * np.linalg.norm(cross, axis=1)
        count = 4 * samples  # about a third to a half of a head's surface is seen
        tri = rng.choice(len(f), size=count, p=area / area.sum())
        r1, r2 = np.sqrt(rng.random(count)), rng.random(count)
        bary = np.stack([1 - r1, r1 * (1 - r2), r1 * r2], axis=1)
        points = np.einsum("kj,kjd->kd", bary, v[f[tri]])
        seen = visible(torch.from_numpy(v).float(), torch.from_numpy(f), torch.from_numpy(points).float()).numpy()
        tri, points = tri[seen][:samples], points[seen][:samples]
        normals = cross[tri] / np.linalg.norm(cross[tri], axis=1, keepdims=True).clip(1e-12)
        self.points, self.normals, self.labels = points, normals, self.face_labels[tri]

    @classmethod
    def of_mesh(cls, vertices, faces, vertex_labels, samples: int, seed: int = 0) -> LabelledSurface:
        """From a mesh labelled at its vertices (the sculpt): a face takes the label two or three of its
        vertices share, else its first vertex's."""
        lab = np.asarray(vertex_labels)[np.asarray(faces)]
        face_labels = np.where(lab[:, 1] == lab[:, 2], lab[:, 1], lab[:, 0])
        return cls(vertices, faces, face_labels, samples, seed)

    def nearest(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Distance (P,) from each of `points` (P, 3) to the surface, and the label where it is nearest (P,)."""
        d2, tri, _ = self.tree.squared_distance(self.vertices, self.faces, np.ascontiguousarray(points, np.float64))
        return np.sqrt(d2), self.face_labels[tri]


def fit_template(engine, face, cfg: FitConfig | None = None, template: Template | None = None, progress=None):
    """Anny's head fitted to `face` (see the module's docstring) -> TemplateFit."""
    from .extract import MeshConfig, build_mesh

    cfg = cfg or FitConfig()
    if cfg.steps < 0 or cfg.align_steps < 0:
        raise NFEError(f"fit steps must be 0 or more, got {cfg.steps} and {cfg.align_steps}")
    report = progress or (lambda stage: None)
    t0 = time.perf_counter()
    report("target surface")
    sculpt = build_mesh(engine, face, MeshConfig(resolution=cfg.resolution, texture_size=0, bake="decoder"))
    labels = sculpt.vertex_labels
    if labels is None:
        labels = surface_labels(engine, face, sculpt)
    surface = LabelledSurface.of_mesh(sculpt.vertices, sculpt.faces, labels, cfg.target_points, cfg.seed)
    t_target = time.perf_counter()
    report("fit")
    fit = fit_surface(surface, cfg, template)
    fit.stats["seconds"] = {"target": round(t_target - t0, 2), **fit.stats["seconds"]}
    if not fit.stats["chamfer_face"] <= MAX_CHAMFER:
        raise NFEError(
            f"the face's surface has no head-like shape: Anny's head fits it no nearer than "
            f"{100 * fit.stats['chamfer_face']:.1f}% of the head's height (a head fits within a few %); a model with "
            "random weights gives such surfaces"
        )
    fit.sculpt = sculpt
    return fit


def fit_surface(surface: LabelledSurface, cfg: FitConfig | None = None, template=None) -> TemplateFit:
    """The template fitted to a labelled surface (world units) -> TemplateFit."""
    from scipy.spatial import cKDTree

    cfg = cfg or FitConfig()
    t0 = time.perf_counter()
    target, target_normals, target_labels = surface.points, surface.normals, surface.labels
    template = template or default_template()

    covering = np.isin(target_labels, [label_index(n) for n in COVERING_LABELS])
    face_region = np.isin(target_labels, [label_index(n) for n in TEMPLATE_LABELS])
    if face_region.sum() < 500:
        raise NFEError(
            f"the face's surface has no head-like shape to fit the template to ({int(face_region.sum())} of "
            f"{len(target)} surface points are skin or face parts); a model with random weights gives none"
        )
    tree = cKDTree(target)
    groups_t = _landmark_groups(target, target_labels)
    sample_labels = template.sample_labels.numpy()
    template_faces, neck = template.faces.numpy(), template.boundary_edges

    n_local = len(template.head.local_change_labels)
    shape_idx = torch.tensor(template.shape_changes)
    raw_pheno = torch.zeros(6, requires_grad=True)
    raw_local = torch.zeros(len(shape_idx), requires_grad=True)
    raw_actions = torch.full((52,), -4.0, requires_grad=cfg.expression)

    def anny_vertices():
        local = torch.zeros(n_local).index_put((shape_idx,), torch.tanh(raw_local))
        actions = torch.sigmoid(raw_actions) if cfg.expression else torch.zeros(52)
        return template.rest(torch.sigmoid(raw_pheno), local, actions)

    # initial similarity: the landmark groups' centroids, template to target (where both have enough points)
    with torch.no_grad():
        base = anny_vertices()
        base_samples = template.samples(base).numpy().astype(np.float64)
    groups_s = _landmark_groups(base_samples, sample_labels)
    pairs = [
        (base_samples[groups_s[k]].mean(0), target[groups_t[k]].mean(0))
        for k in groups_s
        if len(groups_s[k]) >= MIN_LANDMARK_POINTS and len(groups_t.get(k, ())) >= MIN_LANDMARK_POINTS
    ]
    if len(pairs) >= 3:
        src, dst = (np.stack(x) for x in zip(*pairs))
        s0, r0, t_init = umeyama(src, dst)
    else:  # too few parts to align on: the template's face region onto the target's, scale by extent
        src = base_samples[np.isin(sample_labels, [label_index(n) for n in FACE_LABELS])]
        dst = target[face_region]
        s0 = float(np.ptp(dst[:, 1]) / max(np.ptp(src[:, 1]), 1e-9))
        r0, t_init = np.eye(3), dst.mean(0) - s0 * src.mean(0)
    if not (math.isfinite(s0) and s0 > 0):
        raise NFEError("the face's surface has no head-like shape to fit the template to (its parts do not align)")
    r0 = torch.from_numpy(r0).float()
    log_scale = torch.tensor(math.log(s0), requires_grad=True)
    rotvec = torch.zeros(3, requires_grad=True)
    translation = torch.tensor(t_init, dtype=torch.float32, requires_grad=True)

    def placed(v):
        return torch.exp(log_scale) * (v @ (_rotation(rotvec) @ r0).T) + translation

    face_points = target[np.isin(target_labels, [label_index(n) for n in FACE_LABELS])]
    height = head_height(face_points)  # of the target here: the template's is not yet its own shape
    trim = cfg.trim * height
    target_t = torch.from_numpy(target).float()
    normals_t = torch.from_numpy(target_normals).float()
    shape_params = [raw_pheno, raw_local] + ([raw_actions] if cfg.expression else [])
    pose_opt = torch.optim.Adam([log_scale, rotvec, translation], lr=cfg.lr * 0.3)
    shape_opt = torch.optim.Adam(shape_params, lr=cfg.lr)
    face_targets = np.flatnonzero(face_region)
    sample_groups = {k: g for k, g in groups_s.items() if len(g) >= MIN_LANDMARK_POINTS}
    mark_groups = [k for k, g in groups_t.items() if len(g) >= MIN_LANDMARK_POINTS and k in sample_groups]

    def match(v_np, s_np, seen):
        """Correspondences, kept for `match_every` steps: template point -> nearest target point (where it is
        seen, near, and not under a covering part); target face point -> nearest template point (unless the
        template's closest point is on its neck's cut: past it, nothing to fit); the same two ways within each
        landmark group."""
        import igl

        dist, idx = tree.query(s_np, workers=-1)
        ok = torch.from_numpy((dist < trim) & ~covering[idx]) & seen
        dist_b, idx_b = cKDTree(s_np).query(target[face_targets], workers=-1)
        v64 = v_np.astype(np.float64)
        closest = igl.point_mesh_squared_distance(target[face_targets].astype(np.float64), v64, template_faces)[2]
        dist_b[beyond_edge(closest, v64, neck)] = np.inf
        marks = []
        for k in mark_groups:
            si, ti = sample_groups[k], groups_t[k]
            marks.append((si, ti, cKDTree(target[ti]).query(s_np[si])[1], cKDTree(s_np[si]).query(target[ti])[1]))
        return idx, ok, idx_b, torch.from_numpy(dist_b < trim), marks

    history = []
    with torch.no_grad():
        mean_shape = anny_vertices()  # the shape the alignment steps place
    for step in range(cfg.align_steps + cfg.steps):
        shaping = step >= cfg.align_steps
        v = placed(anny_vertices() if shaping else mean_shape)
        s = template.samples(v)
        if step % cfg.visibility_every == 0:
            seen = visible(v.detach(), template.faces, s.detach())
        if step % cfg.match_every == 0:
            idx, ok, idx_b, ok_b, marks = match(v.detach().numpy(), s.detach().numpy(), seen)
        # template -> target, along the target's normal; target face region -> template
        diff = s - target_t[idx]
        along = (diff * normals_t[idx]).sum(-1)
        forward = ((along**2 + 0.1 * (diff**2).sum(-1)) * ok).sum() / ok.sum().clamp(min=1)
        diff_b = target_t[face_targets] - s[idx_b]
        backward = ((diff_b**2).sum(-1) * ok_b).sum() / ok_b.sum().clamp(min=1)
        loss = forward + backward
        # landmarks: two-way distance per label group
        terms = []
        for si, ti, ia, ib in marks:
            a_, b_ = s[si], target_t[ti]
            terms.append(((a_ - b_[ia]) ** 2).sum(-1).mean() + ((b_ - a_[ib]) ** 2).sum(-1).mean())
        if terms:
            loss = loss + cfg.landmark_weight * torch.stack(terms).mean()
        loss = loss / height**2
        if shaping:
            loss = loss + cfg.shape_prior * (torch.tanh(raw_local) ** 2).sum()
        pose_opt.zero_grad()
        shape_opt.zero_grad()
        loss.backward()
        pose_opt.step()
        if shaping:
            shape_opt.step()
        history.append(float(loss.detach()))
    t_fit = time.perf_counter()
    with torch.no_grad():
        v = placed(anny_vertices())
        rotation = (_rotation(rotvec) @ r0).numpy()
        scale = float(torch.exp(log_scale))
        local = torch.tanh(raw_local).numpy()
        actions = torch.sigmoid(raw_actions).numpy() if cfg.expression else np.zeros(52)
    verts = v.numpy().astype(np.float32)
    figures = surface_figures(template, verts, surface)
    stats = {
        **figures,
        "target_points": int(len(target)),
        "loss": [history[0], history[-1]] if history else [],
        "seconds": {"fit": round(t_fit - t0, 2)},
    }
    h = template.head
    return TemplateFit(
        phenotype={n: float(x) for n, x in zip(h.phenotype_labels, torch.sigmoid(raw_pheno).detach().numpy())},
        local_changes={h.local_change_labels[i]: float(x) for i, x in zip(template.shape_changes, local)},
        facial_actions={n: float(x) for n, x in zip(h.facial_action_labels, actions) if x > 1e-3},
        scale=scale,
        rotation=rotation.astype(np.float64),
        translation=translation.detach().numpy().astype(np.float64),
        vertices=verts,
        stats=stats,
    )


def surface_figures(template: Template, vertices: np.ndarray, surface: LabelledSurface) -> dict:
    """Chamfer between the template's face region and the target's, both as the views see them (symmetric mean
    of point-to-surface distances), as a fraction of the height of the template's face region as the views see
    it; template points under a covering part, and target points past the template's open edge, are left
    out, as in the fit."""
    import igl

    v = torch.from_numpy(vertices)
    samples = template.samples(v)
    face = [label_index(n) for n in FACE_LABELS]
    seen = visible(v, template.faces, samples).numpy()
    s = samples.numpy()[np.isin(template.sample_labels.numpy(), face) & seen]
    height = head_height(s)
    there, under = surface.nearest(s)
    there = there[~np.isin(under, [label_index(n) for n in COVERING_LABELS])]
    t = surface.points[np.isin(surface.labels, face)]
    v64, faces = vertices.astype(np.float64), template.faces.numpy()
    squared, _, closest = igl.point_mesh_squared_distance(t, v64, faces)
    back = np.sqrt(squared[~beyond_edge(closest, v64, template.boundary_edges)])
    return {
        "head_height": height,
        "chamfer_face": float((there.mean() + back.mean()) / 2 / height),
        "template_to_surface": float(there.mean() / height),
        "surface_to_template": float(back.mean() / height),
    }


VISIBILITY_SIZE = 256


def visible(vertices: torch.Tensor, faces: torch.Tensor, points: torch.Tensor, tolerance: float = 0.01) -> torch.Tensor:
    """Which of `points` (P, 3) on the mesh (vertices (V, 3), faces (F, 3)) some bake view sees (P,) bool: not
    inside it (eye sockets, the mouth) nor behind another part of it."""
    import torch.nn.functional as F

    from ..camera import Camera
    from ..rendering.raster import project, rasterize
    from .bake import BAKE_VIEWS

    seen = torch.zeros(len(points), dtype=torch.bool)
    for yaw, pitch in BAKE_VIEWS:
        cam = Camera.orbit(yaw, pitch)
        c2w, k = torch.from_numpy(cam.cam2world).float(), torch.from_numpy(cam.intrinsics).float()
        frag = rasterize(vertices, faces, c2w, k, VISIBILITY_SIZE)
        zbuf = torch.where(frag.triangle >= 0, frag.depth, torch.full_like(frag.depth, 1e9))
        xy, _ = project(points, c2w, k, VISIBILITY_SIZE)
        inside = (xy >= 0).all(-1) & (xy < VISIBILITY_SIZE).all(-1)
        grid = (xy / VISIBILITY_SIZE * 2 - 1)[None, None]
        depth = F.grid_sample(zbuf[None, None], grid, mode="nearest", align_corners=False)[0, 0, 0]
        seen |= inside & (((c2w[:3, 3] - points).norm(dim=-1) - depth).abs() < tolerance)
    return seen


PARSER_SIZE = 256  # the bake views are parsed at this size


def surface_labels(engine, face, sculpt, parser=None) -> np.ndarray:
    """Labels (V,) of a sculpt's vertices for a model without a geometry decoder (EG3D weights): the face
    parser's reading of the face's renders from the bake views, voted at the vertices each view sees (weighted
    as the texture bake weighs colours); vertices no view sees are background."""
    import dataclasses

    import torch.nn.functional as F

    from ..labels import NUM_LABELS
    from ..training.parser import load_parser
    from .bake import project_views, render_views

    parser = parser or load_parser()
    views = render_views(engine, face, PARSER_SIZE, True, sculpt.vertices, sculpt.faces)
    voting = []
    for view in views:
        labels = parser.labels(view.image[None])[0]
        onehot = F.one_hot(labels.long(), NUM_LABELS).permute(2, 0, 1).float()
        voting.append(dataclasses.replace(view, image=onehot))
    votes, weight = project_views(
        engine, face, sculpt.vertices, sculpt.normals, None, sculpt.vertices, sculpt.faces, rendered=voting
    )
    out = votes.argmax(1).astype(np.uint8)
    out[weight <= 0] = label_index("background")
    return out
