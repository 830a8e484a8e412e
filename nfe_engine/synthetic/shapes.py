"""Procedural triangle meshes for the synthetic world's hair and accessories (torch, CPU).

Every builder returns (vertices (V, 3), faces (F, 3) long). Surfaces are parametric grids, so their
size is fixed by their resolution and every head of a style has the same topology.
"""

from __future__ import annotations

import math

import torch


def grid_faces(rows: int, cols: int, wrap_cols: bool = False) -> torch.Tensor:
    """Two triangles per cell of a rows x cols vertex grid (row-major), optionally closed around the columns."""
    r = torch.arange(rows - 1)
    c = torch.arange(cols if wrap_cols else cols - 1)
    rr, cc = torch.meshgrid(r, c, indexing="ij")
    c1 = (cc + 1) % cols
    v00, v01 = rr * cols + cc, rr * cols + c1
    v10, v11 = (rr + 1) * cols + cc, (rr + 1) * cols + c1
    quads = torch.stack([v00, v10, v11, v00, v11, v01], dim=-1).reshape(-1, 3)
    return quads


def tube(
    path: torch.Tensor, radius: float | torch.Tensor, segments: int = 8, closed: bool = False
) -> tuple[torch.Tensor, torch.Tensor]:
    """A tube of `radius` swept along a polyline path (P, 3): rings of `segments` vertices."""
    p = path
    tangent = torch.zeros_like(p)
    if closed:
        tangent = torch.roll(p, -1, 0) - torch.roll(p, 1, 0)
    else:
        tangent[1:-1] = p[2:] - p[:-2]
        tangent[0], tangent[-1] = p[1] - p[0], p[-1] - p[-2]
    tangent = tangent / tangent.norm(dim=-1, keepdim=True).clamp(min=1e-9)
    ref = torch.tensor([0.0, 1.0, 0.0]).expand_as(tangent)
    alt = torch.tensor([1.0, 0.0, 0.0]).expand_as(tangent)
    ref = torch.where((tangent * ref).sum(-1, keepdim=True).abs() > 0.9, alt, ref)
    n1 = torch.linalg.cross(tangent, ref)
    n1 = n1 / n1.norm(dim=-1, keepdim=True)
    n2 = torch.linalg.cross(tangent, n1)
    ang = torch.linspace(0, 2 * math.pi, segments + 1)[:-1]
    rad = torch.as_tensor(radius, dtype=p.dtype).reshape(-1, 1, 1) if torch.is_tensor(radius) else radius
    ring = torch.cos(ang)[None, :, None] * n1[:, None] + torch.sin(ang)[None, :, None] * n2[:, None]
    verts = (p[:, None] + rad * ring).reshape(-1, 3)
    faces = grid_faces(len(p) + (1 if closed else 0), segments, wrap_cols=True)
    if closed:
        faces = faces % len(verts)
    return verts, faces


def ellipse_path(centre, axis_u, axis_v, count: int = 24) -> torch.Tensor:
    """Points of the ellipse centre + cos(t) axis_u + sin(t) axis_v, t in [0, 2 pi)."""
    t = torch.linspace(0, 2 * math.pi, count + 1)[:-1, None]
    return torch.as_tensor(centre) + torch.cos(t) * torch.as_tensor(axis_u) + torch.sin(t) * torch.as_tensor(axis_v)


def ellipsoid(centre, radii, rows: int = 12, cols: int = 16) -> tuple[torch.Tensor, torch.Tensor]:
    """A closed UV ellipsoid with semi-axes `radii` (3,)."""
    theta = torch.linspace(0, math.pi, rows)
    phi = torch.linspace(0, 2 * math.pi, cols + 1)[:-1]
    th, ph = torch.meshgrid(theta, phi, indexing="ij")
    unit = torch.stack([torch.sin(th) * torch.cos(ph), torch.cos(th), torch.sin(th) * torch.sin(ph)], dim=-1)
    verts = (unit * torch.as_tensor(radii, dtype=torch.float32) + torch.as_tensor(centre, dtype=torch.float32)).reshape(
        -1, 3
    )
    return verts, grid_faces(rows, cols, wrap_cols=True)


def merge(parts: list[tuple[torch.Tensor, torch.Tensor]]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Concatenate meshes; returns vertices, faces and the part index of each face."""
    verts, faces, part = [], [], []
    offset = 0
    for i, (v, f) in enumerate(parts):
        verts.append(v)
        faces.append(f + offset)
        part.append(torch.full((len(f),), i, dtype=torch.long))
        offset += len(v)
    return torch.cat(verts), torch.cat(faces), torch.cat(part)


def vertex_normals(vertices: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """Area-weighted vertex normals (V, 3), unit length (orientation as the faces wind)."""
    a, b, c = vertices[faces[:, 0]], vertices[faces[:, 1]], vertices[faces[:, 2]]
    fn = torch.linalg.cross(b - a, c - a)
    n = torch.zeros_like(vertices).index_add_(0, faces.reshape(-1), fn.repeat_interleave(3, dim=0))
    return n / n.norm(dim=-1, keepdim=True).clamp(min=1e-12)
