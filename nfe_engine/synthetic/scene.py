"""Assembling a synthetic head: Anny's head placed in an FFHQ-like framing, procedural hair, cloth and
accessories, per-triangle labels and albedo colours.

Framing follows the FFHQ crop: the crop side is 2 * max(2 |eye_to_eye|, 1.8 |eye_to_mouth|) around
eye_avg + 0.1 * eye_to_mouth; that point is put at EG3D's pivot (0, 0, 0.2) and the crop side scaled
to what the frontal camera sees at that distance, so every head (child or adult) fills the view as
faces fill FFHQ crops. Its orientation is turned so that its eyes and mouth sit as the default
head's do. Lengths below are in metres of the real head before that scaling.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from ..camera import FFHQ_FOCAL, FRONTAL_PIVOT, FRONTAL_RADIUS
from .anny_head import AnnyHead, anny_head
from .colours import colours
from .params import HeadParams
from .parts import HeadContext, L, cloth_parts, earring_parts, glasses_parts, hair_parts, hat_parts
from .shapes import merge, vertex_normals

CROP_UNITS = (FRONTAL_RADIUS - FRONTAL_PIVOT[2]) / FFHQ_FOCAL  # what the frontal camera sees at the pivot
LIGHT = torch.tensor([0.3, 0.6, 1.0]) / math.sqrt(0.09 + 0.36 + 1.0)
AMBIENT = 0.5


@dataclass
class Scene:
    """One head ready to rasterise (engine units)."""

    vertices: torch.Tensor  # (V, 3)
    faces: torch.Tensor  # (F, 3)
    labels: torch.Tensor  # (F,)
    albedo: torch.Tensor  # (F, 3) in [0, 1]
    normals: torch.Tensor  # (V, 3) outward
    eye_front: torch.Tensor  # (F,) bool: faces coloured as iris / pupil / sclera by position
    eyes: torch.Tensor  # (2, 3) eyeball centres
    iris: torch.Tensor  # (3,)
    background: torch.Tensor  # (3,)
    texture: float
    texture_phase: torch.Tensor  # (3,)
    # faces of each part in order (Anny's head first): which triangles form one surface
    part_faces: tuple[int, ...] = ()


class HeadAssembler:
    """Builds Scenes from HeadParams (batched through Anny)."""

    def __init__(self, head: AnnyHead | None = None):
        self.head = head or anny_head()
        topo = self.head.topology
        self.ear_faces = topo.labels == L["ear"]
        neutral = self.head.neutral()
        self._ref_frame = self._frame(*self._landmarks(neutral["vertices"][0], neutral["eyes"][0]))

    # -- placement ---------------------------------------------------------------------------------
    def _landmarks(self, verts, eyes):
        mouth = verts[self.head.topology.lip_vertices].mean(dim=0)
        return eyes[0] - eyes[1], mouth - eyes.mean(dim=0)

    @staticmethod
    def _frame(e2e, e2m):
        x = e2e / e2e.norm()
        y = -(e2m - (e2m @ x) * x)
        y = y / y.norm()
        return torch.stack([x, y, torch.linalg.cross(x, y)], dim=1)  # columns

    def _placement(self, verts, eyes):
        e2e, e2m = self._landmarks(verts, eyes)
        rot = self._ref_frame @ self._frame(e2e, e2m).T
        centre = eyes.mean(dim=0) + 0.1 * e2m
        scale = CROP_UNITS / (2 * max(2 * e2e.norm(), 1.8 * e2m.norm()))
        return rot, centre, float(scale)

    # -- building ----------------------------------------------------------------------------------
    def _anny_inputs(self, params: list[HeadParams]):
        h = self.head
        pheno = torch.tensor(
            [[p.geometry["phenotype"][n] for n in h.phenotype_labels] for p in params], dtype=torch.float32
        )
        local = torch.zeros(len(params), len(h.local_change_labels))
        faces = torch.zeros(len(params), len(h.facial_action_labels))
        for i, p in enumerate(params):
            for name, v in p.geometry["local_changes"].items():
                local[i, h.local_change_labels.index(name)] = v
            for name, v in p.geometry["facial_actions"].items():
                faces[i, h.facial_action_labels.index(name)] = v
        return pheno, local, faces

    def build(self, params: list[HeadParams]) -> list[Scene]:
        """One Anny forward per head: batched matrix products round differently, and a head must not
        depend on which batch it is rendered in."""
        scenes = []
        for p in params:
            out = self.head.forward(*self._anny_inputs([p]))
            scenes.append(self._scene(p, out["vertices"][0], out["eyes"][0]))
        return scenes

    def _scene(self, p: HeadParams, verts: torch.Tensor, eyes: torch.Tensor) -> Scene:
        topo = self.head.topology
        rot, centre, s = self._placement(verts, eyes)
        pivot = torch.tensor(FRONTAL_PIVOT)
        place = lambda x: ((x - centre) @ rot.T) * s + pivot  # noqa: E731  metres (Anny) -> engine units
        v = place(verts)
        e = place(eyes)
        g, col = p.geometry, colours(p.appearance)
        labels = topo.labels.clone()
        brows = (topo.brow_strength > g["brow_threshold"]) & (labels == L["skin"])
        labels[brows] = L["brow"]
        albedo = col["skin"].expand(len(labels), 3).clone()
        albedo[labels == L["lip"]] = col["lip"]
        albedo[labels == L["brow"]] = col["brow"]
        albedo[labels == L["mouth"]] = col["mouth"]
        albedo[labels == L["neck"]] = col["skin"] * 0.95
        albedo[labels == L["eye"]] = torch.tensor([0.92, 0.90, 0.88])
        head_normals = vertex_normals(v, topo.faces)
        if ((head_normals * (v - v.mean(0))).sum(-1).mean()) < 0:  # outward
            head_normals = -head_normals
        parts = [(v, topo.faces, labels, albedo, head_normals)]
        ctx = HeadContext(v, topo.faces, labels, e, s)
        parts += hair_parts(g["hair"], ctx, col)
        if g["hat"]["present"]:
            parts += hat_parts(g, ctx, col)
        if g["glasses"]["present"]:
            parts += glasses_parts(g["glasses"], ctx, col)
        if g["earrings"]["present"]:
            parts += earring_parts(g["earrings"], ctx, col, self.ear_faces)
        parts += cloth_parts(g, ctx, col)
        vs, fs, _ = merge([(pv, pf) for pv, pf, *_ in parts])
        normals = torch.cat([pn for *_, pn in parts])
        face_labels = torch.cat([pl for _, _, pl, _, _ in parts])
        face_albedo = torch.cat([pa for _, _, _, pa, _ in parts])
        eye_front = torch.zeros(len(fs), dtype=torch.bool)
        eye_front[: len(topo.faces)] = topo.eye_front
        return Scene(
            vs,
            fs,
            face_labels,
            face_albedo,
            normals,
            eye_front,
            e,
            col["iris"],
            col["background"],
            float(p.appearance["texture"]),
            torch.tensor(p.appearance["texture_phase"]),
            tuple(len(pf) for _, pf, *_ in parts),
        )
