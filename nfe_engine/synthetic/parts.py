"""Procedural parts of a synthetic head: hair, hat, glasses, earrings, cloth and necklace.

They are built around the placed Anny head (engine units; lengths in the code are metres of the real
head times `scale`): hair and hat are sheets over the skull's radial function, glasses, earrings and
necklaces are tubes and ellipsoids placed from the eyes, ear lobes and neck, the cloth is an elliptic
tube widening from the neck to the shoulders.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from ..labels import label_index
from .shapes import ellipse_path, ellipsoid, grid_faces, tube, vertex_normals

L = {
    name: label_index(name)
    for name in (
        "skin",
        "brow",
        "eye",
        "glasses",
        "ear",
        "earring",
        "nose",
        "mouth",
        "lip",
        "neck",
        "necklace",
        "cloth",
        "hair",
        "hat",
    )
}


def _smoothstep(a, b, x):
    t = ((x - a) / (b - a)).clamp(0, 1) if torch.is_tensor(x) else min(max((x - a) / (b - a), 0.0), 1.0)
    return t * t * (3 - 2 * t)


@dataclass
class HeadContext:
    verts: torch.Tensor
    faces: torch.Tensor
    labels: torch.Tensor
    eyes: torch.Tensor
    scale: float  # engine units per metre

    def __post_init__(self):
        head = self.labels != L["ear"]
        idx = torch.unique(self.faces[head])
        self.skull = self.verts[idx]
        eye_y = self.eyes[:, 1].mean()
        upper = self.skull[self.skull[:, 1] > eye_y]
        self.centre = torch.tensor([0.0, float(eye_y), float((upper[:, 2].min() + upper[:, 2].max()) / 2)])
        self.radial = _radial_function(self.skull, self.centre)


def _directions(theta: torch.Tensor, phi: torch.Tensor) -> torch.Tensor:
    """theta from +y (top), phi about y with 0 toward +z (the face) and +pi/2 toward +x."""
    return torch.stack([torch.sin(theta) * torch.sin(phi), torch.cos(theta), torch.sin(theta) * torch.cos(phi)], dim=-1)


class _Radial:
    """The skull's radius about a centre as a function of direction (binned max, filled, smoothed)."""

    def __init__(self, grid: torch.Tensor):
        self.grid = grid  # (T, P)

    def __call__(self, theta: torch.Tensor, phi: torch.Tensor) -> torch.Tensor:
        t, p = self.grid.shape
        ti = (theta / math.pi * (t - 1)).clamp(0, t - 1)
        pi_ = ((phi + math.pi) / (2 * math.pi) * p) % p
        t0 = ti.floor().long().clamp(max=t - 2)
        p0 = pi_.floor().long() % p
        ft, fp = ti - t0, pi_ - pi_.floor()
        g = self.grid
        a = g[t0, p0] * (1 - fp) + g[t0, (p0 + 1) % p] * fp
        b = g[t0 + 1, p0] * (1 - fp) + g[t0 + 1, (p0 + 1) % p] * fp
        return a * (1 - ft) + b * ft


def _radial_function(points: torch.Tensor, centre: torch.Tensor, rows: int = 25, cols: int = 48) -> _Radial:
    d = points - centre
    r = d.norm(dim=-1)
    theta = torch.acos((d[:, 1] / r).clamp(-1, 1))
    phi = torch.atan2(d[:, 0], d[:, 2])
    ti = (theta / math.pi * (rows - 1)).round().long()
    pi_ = (((phi + math.pi) / (2 * math.pi)) * cols).long() % cols
    grid = torch.zeros(rows * cols).scatter_reduce_(0, ti * cols + pi_, r, reduce="amax").reshape(rows, cols)
    for _ in range(6):  # fill empty bins from their neighbours
        padded = torch.cat([grid[:, -1:], grid, grid[:, :1]], dim=1)[None, None]
        dil = torch.nn.functional.max_pool2d(torch.nn.functional.pad(padded, (0, 0, 1, 1), mode="replicate"), 3, 1)[
            0, 0
        ]
        grid = torch.where(grid > 0, grid, dil)
    padded = torch.cat([grid[:, -1:], grid, grid[:, :1]], dim=1)[None, None]
    smooth = torch.nn.functional.avg_pool2d(torch.nn.functional.pad(padded, (0, 0, 1, 1), mode="replicate"), 3, 1)[0, 0]
    return _Radial(torch.maximum(grid, smooth))


def _part(verts, faces, label: int, colour: torch.Tensor, normals=None):
    normals = normals if normals is not None else vertex_normals(verts, faces)
    return (
        verts,
        faces,
        torch.full((len(faces),), label, dtype=torch.long),
        colour.expand(len(faces), 3).clone(),
        normals,
    )


def _outward(verts, faces, centre):
    n = vertex_normals(verts, faces)
    return -n if (n * (verts - centre)).sum(-1).mean() < 0 else n


HAIR_THICKNESS = {
    "none": 0.0,
    "buzz": 0.003,
    "short": 0.012,
    "bob": 0.015,
    "long": 0.016,
    "bun": 0.008,
    "ponytail": 0.008,
}


def _cap(ctx: HeadContext, theta_line, thickness, rows: int = 20, cols: int = 48):
    """A sheet over the skull from the crown down to theta_line(phi), `thickness(t, phi)` (metres) above it."""
    phi = torch.linspace(-math.pi, math.pi, cols + 1)[:-1]
    t = torch.linspace(0, 1, rows)
    tt, pp = torch.meshgrid(t, phi, indexing="ij")
    theta = tt * theta_line(pp)
    r = ctx.radial(theta, pp) + thickness(tt, pp) * ctx.scale
    verts = ctx.centre + _directions(theta, pp) * r[..., None]
    return verts, pp, rows, cols


def hair_parts(hair: dict, ctx: HeadContext, col) -> list:
    style = hair["style"]
    if style == "none":
        return []
    pi = math.pi
    front = (0.27 + 0.08 * hair["hairline"] + 0.13 * hair["fringe"]) * pi
    side, back = 0.40 * pi, 0.60 * pi

    def theta_line(p):
        c = torch.cos(p)
        return front * c.clamp(min=0) ** 2 + back * (-c).clamp(min=0) ** 2 + side * torch.sin(p) ** 2

    base = HAIR_THICKNESS[style] * hair["volume"]

    def thickness(t, p):
        return base * (0.4 + 0.6 * (1 - _smoothstep(0.75, 1.0, t)))

    verts, pp, rows, cols = _cap(ctx, theta_line, thickness)
    grids = [verts]
    if style in ("bob", "long"):
        length = (0.06 + 0.04 * hair["length"]) if style == "bob" else (0.14 + 0.16 * hair["length"])
        w = _smoothstep(0.30 * pi, 0.55 * pi, pp[-1].abs())  # no curtain over the face
        edge = verts[-1]
        k = torch.linspace(0, 1, 10)[1:, None]
        axis = torch.tensor([ctx.centre[0], 0.0, ctx.centre[2]])
        out = edge - axis
        out[:, 1] = 0
        out = out / out.norm(dim=-1, keepdim=True).clamp(min=1e-9)
        drop = torch.tensor([0.0, -1.0, 0.0]) * (w * length * ctx.scale)[None, :, None] * k[..., None]
        flare = out[None] * (w * 0.012 * ctx.scale * hair["volume"])[None, :, None] * k[..., None]
        grids.append(edge[None] + drop + flare)
    grid = torch.cat([g.reshape(-1, cols, 3) for g in grids], dim=0)
    verts = grid.reshape(-1, 3)
    faces = grid_faces(grid.shape[0], cols, wrap_cols=True)
    parts = [_part(verts, faces, L["hair"], col["hair"], _outward(verts, faces, ctx.centre))]
    r_top = float(ctx.radial(torch.tensor(0.3 * pi), torch.tensor(pi)))
    if style == "bun":
        c = ctx.centre + _directions(torch.tensor(0.32 * pi), torch.tensor(pi)) * (r_top + 0.03 * ctx.scale)
        parts.append(_part(*ellipsoid(c, [0.034 * ctx.scale] * 3), L["hair"], col["hair"]))
    if style == "ponytail":
        c = (
            ctx.centre
            + _directions(torch.tensor(0.55 * pi), torch.tensor(pi)) * (r_top + 0.015 * ctx.scale)
            - torch.tensor([0, 0.07 * ctx.scale, 0])
        )
        parts.append(
            _part(*ellipsoid(c, [0.024 * ctx.scale, 0.09 * ctx.scale, 0.028 * ctx.scale]), L["hair"], col["hair"])
        )
    return parts


def hat_parts(g: dict, ctx: HeadContext, col) -> list:
    edge = (0.36 + 0.08 * g["hat"]["depth"]) * math.pi
    extra = HAIR_THICKNESS[g["hair"]["style"]] * g["hair"]["volume"] + 0.012
    verts, pp, rows, cols = _cap(
        ctx, lambda p: torch.full_like(p, edge), lambda t, p: torch.full_like(t, extra), rows=16
    )
    faces = grid_faces(rows, cols, wrap_cols=True)
    brim_path = verts.reshape(rows, cols, 3)[-1]
    parts = [
        _part(verts.reshape(-1, 3), faces, L["hat"], col["hat"], _outward(verts.reshape(-1, 3), faces, ctx.centre))
    ]
    bv, bf = tube(brim_path, 0.006 * ctx.scale, closed=True)
    parts.append(_part(bv, bf, L["hat"], col["hat"]))
    return parts


def glasses_parts(glasses: dict, ctx: HeadContext, col) -> list:
    s = ctx.scale
    a = (0.024 + 0.006 * glasses["width"]) * s
    b = (0.016 + 0.006 * glasses["height"]) * s
    r = 0.0014 * s
    parts = []
    rims = []
    for eye in ctx.eyes:
        q = eye + torch.tensor([0.0, 0.0, 0.026 * s])
        rims.append(q)
        parts.append(tube(ellipse_path(q, [a, 0.0, 0.0], [0.0, b, 0.0]), r, closed=True))
    left, right = rims  # +x is the head's left
    y = float(left[1]) + 0.3 * b
    parts.append(
        tube(
            torch.stack(
                [
                    torch.tensor([float(right[0]) + a * 0.95, y, float(right[2])]),
                    torch.tensor([0.0, y + 0.15 * b, float(right[2]) + 0.004 * s]),
                    torch.tensor([float(left[0]) - a * 0.95, y, float(left[2])]),
                ]
            ),
            r,
        )
    )
    near_eyes = ctx.skull[(ctx.skull[:, 1] - y).abs() < 0.015 * s]
    side_x = float(near_eyes[:, 0].abs().max()) + 0.004 * s
    for q, sign in ((left, 1.0), (right, -1.0)):
        start = torch.tensor([float(q[0]) + sign * a, y, float(q[2])])
        mid = torch.tensor([sign * side_x, y, float(q[2]) - 0.03 * s])
        end = torch.tensor([sign * side_x, y - 0.01 * s, float(ctx.centre[2]) - 0.01 * s])
        parts.append(tube(torch.stack([start, mid, end]), r))
    return [_part(v, f, L["glasses"], col["glasses"]) for v, f in parts]


def earring_parts(earrings: dict, ctx: HeadContext, col, ear_faces: torch.Tensor) -> list:
    ear_verts = ctx.verts[torch.unique(ctx.faces[ear_faces])]
    parts = []
    for sign in (1.0, -1.0):
        side = ear_verts[ear_verts[:, 0] * sign > 0]
        low = side[side[:, 1].argmin()]
        radius = (0.004 + 0.004 * earrings["size"]) * ctx.scale
        centre = low - torch.tensor([0.0, radius + 0.004 * ctx.scale, 0.0])
        parts.append(_part(*ellipsoid(centre, [radius] * 3, rows=8, cols=10), L["earring"], col["metal"]))
    return parts


def _slice(verts: torch.Tensor, y: float, half: float) -> torch.Tensor:
    return verts[(verts[:, 1] - y).abs() < half]


def cloth_parts(g: dict, ctx: HeadContext, col) -> list:
    """Shoulders and collar: an elliptic tube from just above the neck's cut, widening to the shoulders;
    an optional necklace just above the collar."""
    s = ctx.scale
    y_min = float(ctx.verts[:, 1].min())
    top = y_min + (0.015 + 0.03 * g["cloth"]["collar"]) * s
    ring = _slice(ctx.verts, top, 0.006 * s)
    cx, cz = float(ring[:, 0].mean()), float((ring[:, 2].min() + ring[:, 2].max()) / 2)
    rx = float((ring[:, 0] - cx).abs().max()) + 0.004 * s
    rz = float((ring[:, 2] - cz).abs().max()) + 0.004 * s
    half_w = (0.16 + 0.05 * g["cloth"]["shoulders"]) * s
    half_d = 0.10 * s
    rows, cols = 16, 48
    drop = torch.linspace(0, 0.32, rows) * s
    phi = torch.linspace(-math.pi, math.pi, cols + 1)[:-1]
    widen = _smoothstep(0.012 * s, 0.09 * s, drop)[:, None]
    ax = rx + (half_w - rx) * widen
    az = rz + (half_d - rz) * widen
    x = cx + ax * torch.sin(phi)[None]
    z = cz - 0.02 * s * widen + az * torch.cos(phi)[None]
    y = (top - drop)[:, None].expand(rows, cols)
    verts = torch.stack([x, y, z], dim=-1).reshape(-1, 3)
    faces = grid_faces(rows, cols, wrap_cols=True)
    centre = torch.tensor([cx, top - 0.1 * s, cz])
    parts = [_part(verts, faces, L["cloth"], col["cloth"], _outward(verts, faces, centre))]
    if g["necklace"]["present"]:
        y_n = top + 0.006 * s
        band = _slice(ctx.verts, y_n, 0.005 * s)
        bx, bz = float(band[:, 0].mean()), float((band[:, 2].min() + band[:, 2].max()) / 2)
        nrx = float((band[:, 0] - bx).abs().max()) + 0.003 * s
        nrz = float((band[:, 2] - bz).abs().max()) + 0.003 * s
        path = ellipse_path([bx, y_n, bz], [nrx, 0.0, 0.0], [0.0, -0.008 * s, nrz], count=32)
        parts.append(_part(*tube(path, 0.002 * s, closed=True), L["necklace"], col["metal"]))
    return parts
