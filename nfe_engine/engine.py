"""The engine's public API: an `Engine` holding one loaded model, and `Face` values.

Used alike by the CLI, the worker and tests. Planes are cached per face (keyed by its W+ latent), so
rendering a new view, or the same geometry with another face's appearance, never reruns the synthesis.
"""

from __future__ import annotations

import collections
import copy
import hashlib
import os
from collections.abc import Iterable
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from . import weights
from .camera import Camera
from .errors import NFEError
from .face import Face
from .formats.model_file import file_digest, load_model
from .model.config import PLANE_CHANNELS, preset
from .model.disentangle import AppearanceStats, denormalise
from .model.generator import TriPlaneGenerator
from .model.precision import resolve_precision
from .rendering.occupancy import GRID_RESOLUTION, OccupancyGrid, SparseField

EMBEDDED_MODEL = weights.DEFAULT_MODEL
RENDER_OUTPUTS = ("rgb", "rgb_raw", "labels", "logits", "depth", "opacity")
_PLANE_CACHE_SIZE = 8


def _cache_key(g: TriPlaneGenerator, *tensors: torch.Tensor) -> bytes:
    """What a cache of a face's planes or grid is keyed on: the generator and the tensors' values."""
    data = b"".join(t.detach().cpu().numpy().tobytes() for t in tensors)
    return hashlib.sha1(data + str(id(g)).encode()).digest()


def resolve_device(device: str) -> torch.device:
    if device == "cpu":
        return torch.device("cpu")
    if device == "cuda":
        if not torch.cuda.is_available():
            raise NFEError("--device cuda was asked for, but this PyTorch sees no CUDA GPU; use --device cpu")
        return torch.device("cuda")
    raise NFEError(f"unknown device {device!r}; accepted: cpu, cuda")


def seed_latent(seed: int, z_dim: int) -> np.ndarray:
    """The latent EG3D's scripts make from a seed: RandomState(seed).randn(1, z_dim)."""
    if not 0 <= seed < 2**32:
        raise NFEError(f"seed must be in 0 .. 2**32-1, got {seed}")
    return np.random.RandomState(seed).randn(1, z_dim)


def model_file_id(generator: TriPlaneGenerator, path: str | os.PathLike) -> str:
    """The id a model file's faces record: preset and file digest ("tiny:1a2b..."), see `Engine.foreign_face`."""
    return f"{generator.cfg.name}:{file_digest(path)}"


class Engine:
    def __init__(
        self,
        generator: TriPlaneGenerator,
        model_id: str,
        device: torch.device,
        source: str = "",
        precision: str = "auto",
    ):
        self.precision = resolve_precision(precision, device)
        self.generator = generator.to(device).eval().requires_grad_(False).set_precision(self.precision)
        self.model_id = model_id
        self.device = device
        self.source = source
        self._planes: collections.OrderedDict[bytes, tuple[torch.Tensor, AppearanceStats]] = collections.OrderedDict()
        self._grids: collections.OrderedDict[bytes, OccupancyGrid] = collections.OrderedDict()  # per face
        self.synthesis_runs = 0  # how often the synthesis network ran (the cache keeps this low)
        self._lpips = None
        self._tuned: dict[str, TriPlaneGenerator] = {}

    # ----------------------------------------------------------------------------------------------
    @classmethod
    def load(
        cls, model: str | os.PathLike = "default", device: str = "cpu", init_seed: int = 0, precision: str = "auto"
    ) -> Engine:
        """Load a model: "default" (the embedded model), "init:<preset>" (untrained weights drawn from
        `init_seed`, for pipelines and benchmarks), a model file (.safetensors) or an EG3D /
        NeRFFaceEditing network pickle (.pkl, imported without executing it). `precision`: see
        `resolve_precision`."""
        dev = resolve_device(device)
        resolve_precision(precision, dev)  # a wrong name is refused before the model is read
        model = str(model)
        if model.startswith("init:"):
            cfg = preset(model[5:])
            with torch.random.fork_rng(devices=[]):  # the caller's RNG state is left as it was
                torch.manual_seed(init_seed)
                generator = TriPlaneGenerator(cfg)
            return cls(generator, f"init:{cfg.name}:seed{init_seed}", dev, "untrained initial weights", precision)
        if model == "default":
            if not EMBEDDED_MODEL.is_file():
                raise NFEError(
                    "the embedded default model is not in this build yet (it is trained by `nfe train`); "
                    "use --model init:tiny for untrained weights, or --model PATH for a model file"
                )
            path = EMBEDDED_MODEL
        else:
            path = Path(model)
        if path.suffix == ".pkl":
            from .formats.eg3d_pickle import import_generator

            generator, source = import_generator(path)
            meta = {}
        else:
            generator, meta = load_model(path)
            source = meta.get("source", "")
        return cls(generator, meta.get("model_id") or model_file_id(generator, path), dev, source, precision)

    @property
    def cfg(self):
        return self.generator.cfg

    # ----------------------------------------------------------------------------------------------
    def _label(self, camera: Camera) -> torch.Tensor:
        return torch.from_numpy(camera.label()).to(self.device)[None]

    def mapping(
        self,
        z: torch.Tensor,
        camera: Camera | None = None,
        truncation: float = 1.0,
        truncation_cutoff: int | None = None,
    ) -> torch.Tensor:
        """z (N, z_dim) -> ws (N, num_ws, w_dim), conditioned on `camera` (default: frontal)."""
        c = self._label(camera or Camera.frontal()).expand(z.shape[0], -1)
        with torch.no_grad():
            return self.generator.mapping(z.to(self.device, torch.float32), c, truncation, truncation_cutoff)

    def check_face(self, face: Face, what: str = "face") -> Face:
        """`face` if its latent fits this model, else an error naming the model it was made with."""
        if tuple(face.ws.shape[1:]) != (self.cfg.num_ws, self.cfg.mapping.w_dim):
            raise NFEError(
                f"{what}: face latent has shape {tuple(face.ws.shape)}, but model {self.model_id} expects "
                f"(1, {self.cfg.num_ws}, {self.cfg.mapping.w_dim}); use the model it was made with ({face.model_id})"
            )
        if face.appearance.mean.shape[-1] != PLANE_CHANNELS:
            raise NFEError(
                f"{what}: face appearance has {face.appearance.mean.shape[-1]} channels per plane, but model "
                f"{self.model_id} has {PLANE_CHANNELS}; use the model it was made with ({face.model_id})"
            )
        return face

    def foreign_face(self, face: Face, what: str = "face") -> str | None:
        """A warning when `face` was made by another model of the same shapes (another file, e.g. an earlier
        default model): it renders, but not as it looked when it was made. None for this model's faces."""
        if not self.provenance(face):
            return None
        return (
            f"{what} was made with model {face.model_id}, not this model ({self.model_id}): it renders, but not as "
            f"it looked when it was made; load the model it was made with to see it as it was"
        )

    def set_precision(self, precision: str) -> None:
        """Compute in `precision` from now on (`resolve_precision`'s names); the cached planes and grids, made in
        the old one, are dropped."""
        self.precision = resolve_precision(precision, self.device)
        self.generator.set_precision(self.precision)
        self._planes.clear()
        self._grids.clear()

    def generator_for(self, face: Face | None) -> TriPlaneGenerator:
        """The generator that renders `face`: the model's, or a copy with the face's pivotal tuning added."""
        if face is None or not face.tuning:
            return self.generator
        key = face.tuning_digest()
        if key not in self._tuned:
            tuned = copy.deepcopy(self.generator)
            state = tuned.state_dict()
            unknown = set(face.tuning) - set(state)
            if unknown:
                raise NFEError(
                    f"the face's generator tuning names weights this model lacks ({', '.join(sorted(unknown)[:3])}); "
                    f"use the model it was made with ({face.model_id})"
                )
            wrong = [n for n, d in face.tuning.items() if d.shape != state[n].shape]
            if wrong:
                raise NFEError(
                    f"the face's generator tuning does not fit this model: {wrong[0]} is "
                    f"{tuple(face.tuning[wrong[0]].shape)}, "
                    f"the model's {tuple(state[wrong[0]].shape)}; use the model it was made with ({face.model_id})"
                )
            with torch.no_grad():
                for name, delta in face.tuning.items():
                    state[name].add_(delta.to(state[name]))
            self._tuned[key] = tuned
            while len(self._tuned) > 2:
                self._tuned.pop(next(iter(self._tuned)))
        return self._tuned[key]

    def _synthesise(
        self, ws: torch.Tensor, generator: TriPlaneGenerator | None = None
    ) -> tuple[torch.Tensor, AppearanceStats]:
        """Normalised planes and own F_app of a W+ latent, from the cache when it holds them."""
        g = generator or self.generator
        key = _cache_key(g, ws)
        if key in self._planes:
            self._planes.move_to_end(key)
            return self._planes[key]
        with torch.no_grad():
            entry = g.normalised_planes(ws.to(self.device, torch.float32))
        self.synthesis_runs += 1
        self._planes[key] = entry
        while len(self._planes) > _PLANE_CACHE_SIZE:
            self._planes.popitem(last=False)
        return entry

    def face_from_ws(
        self, ws: torch.Tensor, seed: int | None = None, truncation: float | None = None, history: list | None = None
    ) -> Face:
        """A face with its own appearance from a W+ latent (1, num_ws, w_dim)."""
        _, stats = self._synthesise(ws)
        return Face(
            ws.detach().cpu().float(),
            AppearanceStats(stats.mean.cpu(), stats.std.cpu()),
            self.model_id,
            seed,
            truncation,
            list(history or []),
        )

    def generate(
        self, seed: int = 0, truncation: float = 1.0, truncation_cutoff: int | None = 14, camera: Camera | None = None
    ) -> Face:
        """The face of `seed`: EG3D's latent for that seed, mapped with the frontal camera (or `camera`)."""
        if not 0.0 <= truncation <= 2.0:  # (NaN fails too)
            raise NFEError(f"truncation must be between 0 (the average face) and 2 (1: none), got {truncation}")
        z = torch.from_numpy(seed_latent(seed, self.cfg.mapping.z_dim)).float()
        ws = self.mapping(z, camera, truncation, truncation_cutoff)
        op = {"op": "generate", "seed": seed, "truncation": truncation}
        return self.face_from_ws(ws, seed, truncation, [op])

    def planes(self, face: Face, appearance: Face | AppearanceStats | None = None) -> torch.Tensor:
        """The face's tri-planes (1, 3, 32, R, R), de-normalised with its own (or the given) appearance."""
        return denormalise(self._synthesise(face.ws, self.generator_for(face))[0], self._stats(face, appearance))

    def _stats(self, face: Face, appearance: Face | AppearanceStats | None) -> AppearanceStats:
        if appearance is None:
            stats = face.appearance
        elif isinstance(appearance, Face):
            stats = appearance.appearance
        else:
            stats = appearance
        return stats.to(self.device)

    # ----------------------------------------------------------------------------------------------
    def render(
        self,
        face: Face,
        camera: Camera,
        size: int | None = None,
        outputs: Iterable[str] = ("rgb",),
        appearance: Face | AppearanceStats | None = None,
        jitter: bool = True,
        seed: int = 0,
        neural_resolution: int | None = None,
        skip_empty: bool = True,
    ) -> dict[str, np.ndarray]:
        """Render `face` from `camera`. Returns numpy arrays for the requested outputs:

        rgb (size, size, 3) float in [0, 1], super-resolved; rgb_raw (r, r, 3), the neural render at
        resolution r; labels (size, size) uint8; logits (15, size, size); depth (size, size) in world
        units along the ray; opacity (size, size) in [0, 1]. `size` defaults to the model's output
        resolution; buffers made at another resolution are resized (bilinear, antialiased; labels are
        the argmax of resized logits). `appearance` renders this geometry with another face's F_app.
        Ray jitter is drawn from `seed`; `jitter=False` renders without it. `skip_empty` decodes only the
        samples in the face's occupancy grid (rendering/occupancy.py; within 1e-3 of the full render) where
        the render's samples outnumber the grid's cells (a 512² model's renders; the default model's at 128²
        neural resolution, as a mesh's); False decodes every sample.
        """
        outputs = tuple(outputs)
        unknown = [o for o in outputs if o not in RENDER_OUTPUTS]
        if unknown:
            raise NFEError(f"unknown render output {', '.join(unknown)}; accepted: {', '.join(RENDER_OUTPUTS)}")
        if ({"labels", "logits"} & set(outputs)) and not self.generator.disentangled:
            raise NFEError(
                f"model {self.model_id} has no geometry decoder, so it renders no semantic labels "
                "(EG3D weights gain one through NeRFFaceEditing fine-tuning)"
            )
        size = self.cfg.image_resolution if size is None else size
        if isinstance(size, bool) or not isinstance(size, (int, np.integer)) or not 8 <= size <= 4096:
            raise NFEError(f"size must be a whole number of pixels between 8 and 4096, got {size!r}")
        g = self.generator_for(face)
        normalised, _ = self._synthesise(face.ws, g)
        stats = self._stats(face, appearance)
        field = g.field(normalised, stats)
        if skip_empty:
            field = self._sparse(field, g, face.ws, stats, neural_resolution)
        cam2world = torch.from_numpy(camera.cam2world).to(self.device)[None]
        intrinsics = torch.from_numpy(camera.intrinsics).to(self.device)[None]
        gen = torch.Generator(device=self.device).manual_seed(seed)
        with torch.no_grad():
            out = g.render_field(field, cam2world, intrinsics, neural_resolution, jitter=jitter, generator=gen)
            result: dict[str, np.ndarray] = {}
            if "rgb" in outputs:
                image = g.superresolve(out["feature_image"], face.ws.to(self.device))
                result["rgb"] = _to_hwc(_resize(image, size) * 0.5 + 0.5)
            if "rgb_raw" in outputs:
                result["rgb_raw"] = _to_hwc(out["rgb_raw"] * 0.5 + 0.5)
            if "logits" in outputs:
                result["logits"] = _resize(out["logits"], size)[0].cpu().numpy()
            if "labels" in outputs:
                result["labels"] = resized_argmax(out["logits"], size).cpu().numpy()
            for name in ("depth", "opacity"):
                if name in outputs:
                    result[name] = _resize(out[name], size)[0, 0].cpu().numpy()
        return result

    def _sparse(self, field, g: TriPlaneGenerator, ws: torch.Tensor, stats: AppearanceStats, resolution: int | None):
        """`field` through the face's occupancy grid where the render's samples outnumber the grid's cells (the
        grid then costs less than it saves); the grid is built once per face and appearance and kept."""
        rc = g.cfg.rendering
        r = resolution or rc.neural_rendering_resolution
        if r * r * (rc.depth_resolution + rc.depth_resolution_importance) < GRID_RESOLUTION**3:
            return field
        key = _cache_key(g, ws, stats.mean, stats.std)
        grid = self._grids.pop(key, None)
        if grid is None:
            with torch.no_grad():
                grid = g.occupancy_grid(field)
        self._grids[key] = grid
        while len(self._grids) > _PLANE_CACHE_SIZE:
            self._grids.popitem(last=False)
        return SparseField(field, grid)

    # ----------------------------------------------------------------------------------------------
    def lpips(self):
        """LPIPS-VGG on this engine's device (loaded once; `nfe weights fetch` provides the weights)."""
        if self._lpips is None:
            from .losses.lpips import LPIPS

            self._lpips = LPIPS.pretrained().to(self.device)
        return self._lpips

    def style(self, geometry: Face, appearance: Face, mix: float = 1.0) -> Face:
        """`geometry`'s face with `appearance`'s F_app (the CAM); `mix` in [0, 1] interpolates the statistics
        from the face's own (0) to the donor's (1). The W+ latent is kept exactly: on a NeRFFaceEditing model
        the geometry with it; on a model without disentangled decoders (EG3D) F_app feeds the density too, so
        the geometry changes (`style_changes_geometry`)."""
        if not 0.0 <= mix <= 1.0:  # (NaN fails too)
            raise NFEError(f"mix must be between 0 (the face's own look) and 1 (the donor's), got {mix}")
        stats = geometry.appearance.lerp(appearance.appearance, float(mix))
        op = {"op": "style", "appearance_seed": appearance.seed, "mix": float(mix), **self.provenance(geometry)}
        return Face(
            geometry.ws.clone(),
            stats,
            self.model_id,
            geometry.seed,
            geometry.truncation,
            [*geometry.history, op],
            geometry.tuning,
        )

    def style_changes_geometry(self) -> str | None:
        """The warning for a style transfer on a model whose one decoder reads the de-normalised planes (EG3D
        weights): the donor's F_app moves density, depth and silhouette too. None for NeRFFaceEditing models,
        whose Psi_geo sees the normalised planes only."""
        if self.generator.disentangled:
            return None
        return (
            f"model {self.model_id} has no disentangled decoders (EG3D weights): its density reads the appearance "
            "too, so the styled face's geometry (depth, silhouette) changes as well as its look; a NeRFFaceEditing "
            "model keeps the geometry exactly"
        )

    def provenance(self, face: Face) -> dict:
        """For the history entry of an operation this model made on `face`: the model the face came from,
        where it was another (the result is this model's face, and records this model's id)."""
        return {"from_model": face.model_id} if face.model_id and face.model_id != self.model_id else {}

    def mesh(
        self,
        face: Face,
        resolution: int = 256,
        texture_size: int = 2048,
        progress=None,
        topology: str = "sculpt",
        parts: bool = True,
        expression: bool = False,
        **options,
    ):
        """The face's head as a mesh; options as `mesh.extract.MeshConfig`.
        topology "sculpt": a `mesh.extract.HeadMesh` (marching cubes: vertices, faces, normals, UVs, baked
        texture, label texture, per-vertex colours and labels); "template": a `mesh.template.TemplateMesh`, Anny's
        head fitted to the face (quads, MakeHuman UVs, baked texture, 52 expressions as shape keys, eyes), with
        the sculpt's hair, hat, glasses, cloth and jewellery as parts unless `parts` is False; `expression`: the
        fit fits an expression too (else neutral)."""
        from .mesh.extract import MeshConfig, build_mesh

        cfg = MeshConfig(resolution=resolution, texture_size=texture_size, **options)
        if topology == "sculpt":
            return build_mesh(self, face, cfg, progress)
        if topology != "template":
            raise NFEError(f"topology must be 'sculpt' (marching cubes) or 'template' (Anny's head), got {topology!r}")
        from .mesh.template import build_template_mesh
        from .mesh.template_fit import FitConfig

        return build_template_mesh(self, face, cfg, FitConfig(expression=expression), parts, progress=progress)

    def fit_template(self, face: Face, progress=None, **options):
        """Anny's head fitted to the face's own geometry (`mesh.template_fit`) -> TemplateFit (Anny's parameters,
        the similarity placing it, the fitted vertices (V, 3), figures); options as `FitConfig`."""
        from .mesh.template_fit import FitConfig, fit_template

        return fit_template(self, face, FitConfig(**options), progress=progress)

    def invert(
        self,
        image: np.ndarray,
        yaw: float | None = None,
        pitch: float | None = None,
        progress=None,
        cancel=None,
        framed: bool = False,
        **options,
    ) -> tuple[Face, dict]:
        """A photo (H, W, 3) float in [0, 1] as a face (see `inversion.py`): landmarks, FFHQ alignment, pose
        (or the given yaw / pitch), W then W+ optimisation, pivotal tuning; `framed` skips detection and
        alignment for an image already cropped as the model frames heads. Returns (face, info)."""
        from .editing.inversion import InversionConfig, invert

        return invert(self, image, yaw, pitch, InversionConfig(**options), progress, cancel, framed)

    def edit(
        self,
        face: Face,
        camera: Camera,
        target: np.ndarray,
        roi: np.ndarray | None = None,
        steps: int = 100,
        progress=None,
        cancel=None,
        **options,
    ) -> Face:
        """Mask-guided edit (`editing/mask_edit.py`): a new face whose label mask at `camera` is `target`
        ((H, W) uint8 labels, square, 8 to 4096 pixels a side); `roi` (H, W) bool limits the change (default: where
        the labels change, dilated). `progress(step, total, losses)` is called after each step; `cancel()` returning
        True stops between steps with `errors.Cancelled` and leaves `face` as it was."""
        from .editing.mask_edit import EditConfig, edit_face

        return edit_face(self, face, camera, target, roi, EditConfig(steps=steps, **options), progress, cancel)


def _resize(x: torch.Tensor, size: int) -> torch.Tensor:
    if x.shape[-1] == size:
        return x
    return F.interpolate(x, size=(size, size), mode="bilinear", align_corners=False, antialias=size < x.shape[-1])


def resized_argmax(logits: torch.Tensor, size: int, band: int = 256) -> torch.Tensor:
    """(1, C, r, r) logits -> (size, size) uint8: the argmax of `_resize(logits, size)`, made a band of rows at a
    time when enlarging, so a 4096-px mask never holds the (C, size, size) buffer (1 GB for 15 labels).
    Bilinear enlarging is separable: the columns first (C, r, size), then each band's rows, with the
    sample positions of `F.interpolate(align_corners=False)`."""
    r = logits.shape[-1]
    if size <= r:
        return _resize(logits, size)[0].argmax(0).to(torch.uint8)
    cols = F.interpolate(logits, size=(r, size), mode="bilinear", align_corners=False)[0]  # (C, r, size)
    src = ((torch.arange(size, device=logits.device, dtype=torch.float64) + 0.5) * (r / size) - 0.5).clamp(min=0)
    low = src.floor().long().clamp(max=r - 1)
    high = (low + 1).clamp(max=r - 1)
    frac = (src - low).to(cols.dtype)
    out = torch.empty(size, size, dtype=torch.uint8, device=logits.device)
    for y in range(0, size, band):
        rows = slice(y, y + band)
        w = frac[rows][None, :, None]
        out[rows] = (cols[:, low[rows]] * (1 - w) + cols[:, high[rows]] * w).argmax(0).to(torch.uint8)
    return out


def _to_hwc(x: torch.Tensor) -> np.ndarray:
    return x[0].clamp(0, 1).permute(1, 2, 0).cpu().numpy()
