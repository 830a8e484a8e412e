"""The synthetic world's renderer and public face: heads from seeds, oracle edits and combinations,
rendered in the engine's camera convention with RGB, labels, depth and opacity.

Pixels are supersampled (2 x 2 by default): RGB and opacity are box-filtered, depth is the mean ray
depth over covered sub-samples (0 where nothing is hit), labels are the most frequent sub-sample
label (background = 0 counts). Shading is fixed Lambertian lighting attached to the head, so colours
do not depend on the viewpoint; a small 3-D texture noise modulates albedo.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from ..camera import Camera
from ..labels import NUM_LABELS, label_index
from ..rendering.raster import downsample_mean, downsample_mode, interpolate, rasterize
from .params import HeadParams, apply_edit, combine, params_from_latent
from .scene import AMBIENT, LIGHT, HeadAssembler, Scene

_EYE = label_index("eye")
_NOISE_DIRS = torch.tensor([[0.8, 0.5, 0.3], [-0.3, 0.9, 0.4], [0.2, -0.4, 0.9]]) / torch.tensor([[1.0], [1.03], [1.0]])


def world_latent(seed: int, z_dim: int = 128) -> np.ndarray:
    """The latent of seed S: the same as the generator's seed S (EG3D's RandomState(S).randn(1, z_dim))."""
    return np.random.RandomState(seed).randn(1, z_dim)


def shade(
    scene: Scene, tri: torch.Tensor, covered: torch.Tensor, normals: torch.Tensor, pos: torch.Tensor
) -> torch.Tensor:
    t = tri.clamp(min=0)
    albedo = scene.albedo[t]
    eye = covered & scene.eye_front[t]
    if eye.any():
        p = pos[eye]
        d = torch.stack([p - scene.eyes[0], p - scene.eyes[1]])
        near = d.norm(dim=-1).argmin(dim=0)
        v = d[near, torch.arange(len(p))]
        cos = v[:, 2] / v.norm(dim=-1).clamp(min=1e-9)
        c = albedo[eye]
        c = torch.where((cos > math.cos(math.radians(38)))[:, None], scene.iris.expand_as(c), c)
        c = torch.where((cos > math.cos(math.radians(16)))[:, None], torch.full_like(c, 0.03), c)
        albedo[eye] = c
    n = normals / normals.norm(dim=-1, keepdim=True).clamp(min=1e-9)
    light = AMBIENT + (1 - AMBIENT) * (n @ LIGHT).clamp(min=0)
    phase = scene.texture_phase * 2 * math.pi
    noise = torch.sin(pos @ _NOISE_DIRS.T * torch.tensor([61.0, 97.0, 149.0]) + phase).mean(dim=-1)
    colour = albedo * (light * (1 + scene.texture * noise))[..., None]
    return torch.where(covered[..., None], colour.clamp(0, 1), scene.background.expand_as(colour))


def render_scene(scene: Scene, camera: Camera, size: int, supersample: int = 2) -> dict[str, torch.Tensor]:
    """One head from one camera -> rgb (H, W, 3), labels (H, W), depth (H, W), opacity (H, W)."""
    s = supersample
    frag = rasterize(
        scene.vertices, scene.faces, torch.from_numpy(camera.cam2world), torch.from_numpy(camera.intrinsics), size * s
    )
    covered = frag.triangle >= 0
    normals = interpolate(frag, scene.faces, scene.normals)
    pos = interpolate(frag, scene.faces, scene.vertices)
    rgb = downsample_mean(shade(scene, frag.triangle, covered, normals, pos), s)
    cov = downsample_mean(covered.float()[..., None], s)[..., 0]
    depth_sum = downsample_mean(frag.depth[..., None], s)[..., 0]
    depth = torch.where(cov > 0, depth_sum / cov.clamp(min=1e-9), torch.zeros_like(cov))
    labels_sub = torch.where(covered, scene.labels[frag.triangle.clamp(min=0)], torch.zeros_like(frag.triangle))
    labels = downsample_mode(labels_sub, s, NUM_LABELS)
    return {"rgb": rgb, "labels": labels.to(torch.uint8), "depth": depth, "opacity": cov}


class SyntheticWorld:
    """Heads from latents or seeds, oracle edits and combinations, rendered in batches."""

    def __init__(self):
        self.assembler = HeadAssembler()

    @staticmethod
    def params(
        seed: int | None = None, z=None, edits: tuple[str, ...] = (), appearance_of: int | HeadParams | None = None
    ) -> HeadParams:
        if z is None:
            if seed is None:
                raise ValueError("give a seed or a latent")
            z = world_latent(seed)
        p = params_from_latent(z)
        if appearance_of is not None:
            other = (
                appearance_of
                if isinstance(appearance_of, HeadParams)
                else params_from_latent(world_latent(appearance_of))
            )
            p = combine(geometry_of=p, appearance_of=other)
        for name in edits:
            p = apply_edit(p, name)
        return p

    def scenes(self, params: list[HeadParams]) -> list[Scene]:
        return self.assembler.build(params)

    @torch.no_grad()
    def render(
        self, params: list[HeadParams], cameras: list[Camera], size: int = 128, supersample: int = 2
    ) -> dict[str, np.ndarray]:
        """B heads, B cameras -> rgb (B, H, W, 3) float32 in [0, 1], labels (B, H, W) uint8,
        depth (B, H, W) float32 (ray distance in engine units, 0 = nothing hit), opacity (B, H, W)."""
        if len(params) != len(cameras):
            raise ValueError(f"{len(params)} heads but {len(cameras)} cameras")
        outs = [render_scene(sc, cam, size, supersample) for sc, cam in zip(self.scenes(params), cameras)]
        return {k: torch.stack([o[k] for o in outs]).numpy() for k in outs[0]}
