"""Photo inversion: a real photo -> a Face (paper's pipeline for real images, with pivotal tuning).

1. Landmarks: MediaPipe FaceMesh (478 points; the package carries its model) -- an error for no
   face or several.
2. FFHQ-style alignment: the crop square of FFHQ's recipe from eye centres and mouth corners
   (x = eye-to-eye minus the rotated eye-to-mouth vector, size max(2 * eye distance, 1.8 *
   eye-to-mouth), centre eye midpoint + 0.1 * eye-to-mouth), resampled to the model's output size.
3. Camera pose from the landmarks: the face plane's normal from three anchors (cheeks and chin /
   forehead) in MediaPipe's metric-like 3D landmarks gives yaw and pitch (a pitch offset measured on
   frontal synthetic renders is removed); `yaw` / `pitch` given explicitly override the estimate.
4. Optimisation at that camera, LPIPS + MSE against the aligned photo: w (one vector, from w_avg),
   then W+ (per layer), then pivotal tuning: a copy of the generator's synthesis, decoder and
   super-resolution weights tuned with the latent fixed; the weight offsets travel with the face
   (`Face.tuning`, saved beside the face file).

Each stage's step count is a ceiling: a stage stops when its loss stops falling (`Plateau`: the loss smoothed
by an exponential moving average has not gone `tolerance` below its best for `patience` steps); `patience=None`
runs every step (the reference path). LPIPS is taken on the images area-shrunk to at most `lpips_size` (256,
as EG3D's projector; a model whose output is at most that is unchanged), and `coarse_grad=False` leaves the
coarse pass's backward out as the mask edit's option does (off by default). The default model's figures under
these defaults beside the first defaults' (200 / 100 / 200 steps): docs/benchmarks.md, "A photo inversion on a
large model".
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from ..camera import Camera
from ..errors import Cancelled, NFEError
from ..face import Face
from ..model.disentangle import AppearanceStats
from ..model.precision import training_autocast
from ..rendering.renderer import coarse_gradients
from .mask_edit import lpips_shrink

# MediaPipe FaceMesh indices
LEFT_EYE = (33, 133, 160, 159, 158, 144, 145, 153)
RIGHT_EYE = (362, 263, 387, 386, 385, 373, 374, 380)
MOUTH_LEFT, MOUTH_RIGHT = 61, 291
CHEEK_LEFT, CHEEK_RIGHT, FOREHEAD, CHIN = 234, 454, 10, 152
# The anchor plane's normal tilts 8 degrees up on frontal heads and follows the pitch with slope 0.8
# (fitted on 24 synthetic renders, 4 heads x 6 poses; yaw needs no correction: mean error 1.7 deg;
# pitch varies by up to ~12 deg between heads, so --pitch overrides it where it matters).
PITCH_OFFSET = 8.0
PITCH_SLOPE = 0.8


@dataclass
class InversionConfig:
    # The most steps of each stage (a stage stops sooner when its loss stops falling: `patience`). Half the
    # steps of the first defaults (200 / 100 / 200 at lr 0.01 / 3e-4, whose losses still fell at every stage's
    # end) at 5x / 3.3x the step sizes: the default model's photo figures as good (docs/benchmarks.md).
    w_steps: int = 100
    wplus_steps: int = 50
    tune_steps: int = 100  # generator tuning steps (PTI); fewer keep less of the photo (docs/editing.md)
    lr: float = 0.05
    tune_lr: float = 1e-3
    lpips: float = 1.0
    mse: float = 1.0
    # A stage stops once its smoothed loss has not fallen `tolerance` (relative) below its best for `patience`
    # steps (`Plateau`); None: every step runs (the reference path).
    patience: int | None = 20
    tolerance: float = 0.005
    smoothing: float = 0.8  # the moving average's factor: each step's loss counts 1 - smoothing
    # LPIPS on the images area-shrunk to at most this many pixels a side (as EG3D's projector: 256); None: at
    # the model's output size (the reference path); no change for a model whose output is at most this.
    lpips_size: int | None = 256
    coarse_grad: bool = True  # False: the coarse pass's backward left out (as `EditConfig.coarse_grad`)


class Plateau:
    """Whether a loss has stopped falling: its exponential moving average (factor `smoothing`, corrected for
    its start as Adam's moments are) has not gone below (1 - `tolerance`) x its best for `patience` updates."""

    def __init__(self, patience: int, tolerance: float, smoothing: float):
        if patience < 1 or not 0 <= tolerance < 1 or not 0 <= smoothing < 1:
            raise NFEError(
                f"a plateau test needs patience >= 1, 0 <= tolerance < 1 and 0 <= smoothing < 1; got {patience}, "
                f"{tolerance}, {smoothing}"
            )
        self.patience, self.tolerance, self.smoothing = patience, tolerance, smoothing
        self.average, self.steps, self.best, self.since_best = 0.0, 0, math.inf, 0

    def update(self, loss: float) -> bool:
        """Take one step's loss; True when the stage should stop."""
        self.steps += 1
        self.average = self.smoothing * self.average + (1 - self.smoothing) * loss
        smoothed = self.average / (1 - self.smoothing**self.steps)
        if smoothed < self.best * (1 - self.tolerance):
            self.best, self.since_best = smoothed, 0
        else:
            self.since_best += 1
        return self.since_best >= self.patience


def as_rgb_float(image: np.ndarray) -> np.ndarray:
    """Any photo array -> (H, W, 3) float32 in [0, 1]: integer pixels scaled by their type's range,
    grey repeated, alpha dropped."""
    if image.ndim == 2:
        image = image[..., None]
    if image.ndim != 3 or image.shape[2] not in (1, 2, 3, 4):
        raise NFEError(f"a photo must be an (H, W, channels) image with 1-4 channels, got shape {image.shape}")
    if np.issubdtype(image.dtype, np.integer):
        image = image.astype(np.float32) / np.iinfo(image.dtype).max
    image = image.astype(np.float32)
    if image.shape[2] < 3:
        image = np.repeat(image[..., :1], 3, axis=2)
    return np.clip(image[..., :3], 0, 1)


def find_landmarks(image: np.ndarray) -> np.ndarray:
    """image (H, W, 3) float in [0, 1] -> (478, 3) landmarks in pixels (x right, y down, z depth in
    pixels of the image width, larger = farther)."""
    from .native_output import silenced_native_output

    rgb = np.ascontiguousarray((as_rgb_float(image) * 255).round().astype(np.uint8))
    with silenced_native_output():  # TF-Lite, absl and matplotlib lines: not the user's business
        try:
            import mediapipe as mp
        except ImportError as exc:  # pragma: no cover - installed with the engine
            raise NFEError("photo inversion needs the mediapipe package (pip install mediapipe==0.10.21)") from exc
        with mp.solutions.face_mesh.FaceMesh(static_image_mode=True, max_num_faces=2, refine_landmarks=True) as mesh:
            found = mesh.process(rgb).multi_face_landmarks or []
    if not found:
        raise NFEError(
            "no face found in the photo; use a photo with one face, seen from the front or the side, "
            "at least ~100 pixels wide"
        )
    if len(found) > 1:
        raise NFEError(f"{len(found)} faces found in the photo; crop it to the one face to invert")
    h, w = rgb.shape[:2]
    return np.array([[p.x * w, p.y * h, p.z * w] for p in found[0].landmark], dtype=np.float64)


def ffhq_quad(landmarks: np.ndarray) -> np.ndarray:
    """The four corners (4, 2) of FFHQ's crop: top-left, bottom-left, bottom-right, top-right."""
    eye_l = landmarks[list(LEFT_EYE), :2].mean(0)
    eye_r = landmarks[list(RIGHT_EYE), :2].mean(0)
    eye_avg = (eye_l + eye_r) / 2
    eye_to_eye = eye_r - eye_l
    mouth_avg = (landmarks[MOUTH_LEFT, :2] + landmarks[MOUTH_RIGHT, :2]) / 2
    eye_to_mouth = mouth_avg - eye_avg
    x = eye_to_eye - np.flipud(eye_to_mouth) * [-1, 1]
    x /= np.hypot(*x)
    x *= max(np.hypot(*eye_to_eye) * 2.0, np.hypot(*eye_to_mouth) * 1.8)
    y = np.flipud(x) * [-1, 1]
    c = eye_avg + eye_to_mouth * 0.1
    return np.stack([c - x - y, c - x + y, c + x + y, c + x - y])


def align(image: np.ndarray, quad: np.ndarray, size: int) -> np.ndarray:
    """Resample the crop quad to (size, size, 3) (bilinear, borders replicated)."""
    tl, bl, br, tr = quad
    u = (np.arange(size) + 0.5) / size
    gx, gy = np.meshgrid(u, u)
    pts = tl[None, None] + gx[..., None] * (tr - tl)[None, None] + gy[..., None] * (bl - tl)[None, None]
    h, w = image.shape[:2]
    grid = torch.from_numpy(np.stack([pts[..., 0] / w * 2 - 1, pts[..., 1] / h * 2 - 1], -1)).float()[None]
    img = torch.from_numpy(np.ascontiguousarray(image[..., :3])).permute(2, 0, 1)[None].float()
    out = F.grid_sample(img, grid, mode="bilinear", padding_mode="border", align_corners=False)
    return out[0].permute(1, 2, 0).numpy()


def estimate_pose(landmarks: np.ndarray) -> tuple[float, float]:
    """(yaw, pitch) of the camera in degrees (the engine's orbit convention) from the face plane's normal."""
    x_axis = landmarks[CHEEK_RIGHT] - landmarks[CHEEK_LEFT]
    y_axis = landmarks[CHIN] - landmarks[FOREHEAD]
    normal = np.cross(x_axis, y_axis)
    normal /= np.linalg.norm(normal)
    yaw = math.degrees(math.atan2(normal[0], normal[2]))
    pitch = (math.degrees(math.atan2(-normal[1], normal[2])) - PITCH_OFFSET) / PITCH_SLOPE
    return yaw, pitch


def invert(
    engine,
    image: np.ndarray,
    yaw: float | None = None,
    pitch: float | None = None,
    cfg: InversionConfig | None = None,
    progress: Callable[[int, int, str, dict], None] | None = None,
    cancel: Callable[[], bool] | None = None,
    framed: bool = False,
) -> tuple[Face, dict]:
    """image (H, W, 3) float in [0, 1] -> (Face with its tuning, info: pose, crop quad, aligned image, losses).
    `framed`: the image is already cropped as the model's cameras frame a head (an FFHQ-style crop, or a
    render); detection and alignment are skipped and the pose is the given one (default frontal)."""
    cfg = cfg or InversionConfig()
    if cfg.w_steps < 1 or cfg.wplus_steps < 0 or cfg.tune_steps < 0:
        raise NFEError(
            f"inversion steps: w_steps at least 1, wplus_steps and tune_steps 0 or more; got "
            f"{cfg.w_steps}, {cfg.wplus_steps}, {cfg.tune_steps}"
        )
    image = as_rgb_float(image)
    size = engine.cfg.image_resolution
    if framed:
        h, w = image.shape[:2]
        if h != w:
            raise NFEError(f"a framed photo must be square (the model's crop), got {w}x{h}")
        quad = np.array([[0, 0], [0, h], [w, h], [w, 0]], dtype=np.float64)
        est_yaw, est_pitch = 0.0, 0.0
    else:
        landmarks = find_landmarks(image)
        quad = ffhq_quad(landmarks)
        est_yaw, est_pitch = estimate_pose(landmarks)
    yaw = est_yaw if yaw is None else float(yaw)
    pitch = est_pitch if pitch is None else float(pitch)
    aligned = align(image, quad, size)
    camera = Camera.orbit(yaw, pitch)
    dev = engine.device
    target = torch.from_numpy(aligned).permute(2, 0, 1)[None].to(dev) * 2 - 1
    lpips = engine.lpips()
    lpips_input = lpips_shrink(size, cfg.lpips_size)
    with torch.no_grad(), training_autocast(dev, engine.precision):  # in the precision of each step's features
        reference = lpips.features(lpips_input(target))  # the photo's VGG features: fixed, so made once
    cam = torch.from_numpy(camera.label())[None].float().to(dev)
    G = engine.generator
    total = cfg.w_steps + cfg.wplus_steps + cfg.tune_steps
    done = 0

    def loss_of(g, ws):
        with training_autocast(dev, engine.precision):  # the decoders and LPIPS-VGG in bf16 where native
            with coarse_gradients(cfg.coarse_grad):
                image_out = g(ws, cam, jitter=False)["image"]
            if image_out.shape[-1] != size:
                image_out = F.interpolate(
                    image_out, size=(size, size), mode="bilinear", align_corners=False, antialias=True
                )
            terms = {
                "lpips": lpips.distance(lpips_input(image_out), reference).mean(),
                "mse": (image_out - target).square().mean(),
            }
        return cfg.lpips * terms["lpips"] + cfg.mse * terms["mse"], terms

    steps_run: dict[str, int] = {}

    def run(stage: str, steps: int, params, g, make_ws, lr):
        nonlocal done
        opt = torch.optim.Adam(params, lr=lr)
        plateau = Plateau(cfg.patience, cfg.tolerance, cfg.smoothing) if cfg.patience else None
        terms, end = {}, done + steps
        steps_run[stage] = 0
        for _ in range(steps):
            if cancel is not None and cancel():
                raise Cancelled("inversion cancelled; nothing was written")
            loss, terms = loss_of(g, make_ws())
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            done += 1
            steps_run[stage] += 1
            if progress is not None:
                progress(done, total, stage, {k: float(v.detach()) for k, v in terms.items()})
            if plateau is not None and plateau.update(float(loss.detach())):
                break
        done = end  # a stage that stopped early leaves the progress fraction at its end
        return {k: float(v.detach()) for k, v in terms.items()}

    num_ws = engine.cfg.num_ws
    w = G.backbone.mapping.w_avg.detach().clone()[None, None].requires_grad_()
    losses = {"w": run("w", cfg.w_steps, [w], G, lambda: w.expand(1, num_ws, -1), cfg.lr)}
    ws = w.detach().expand(1, num_ws, -1).clone().requires_grad_()
    losses["w+"] = run("w+", cfg.wplus_steps, [ws], G, lambda: ws, cfg.lr)
    ws = ws.detach()
    tuning = None
    if cfg.tune_steps:
        tuned = copy.deepcopy(G).requires_grad_(False)
        trainable = [
            *tuned.backbone.synthesis.parameters(),
            *tuned.decoder.parameters(),
            *tuned.superresolution.parameters(),
        ]
        for p in trainable:
            p.requires_grad_(True)
        losses["tuning"] = run("tuning", cfg.tune_steps, trainable, tuned, lambda: ws, cfg.tune_lr)
        base, new = G.state_dict(), tuned.state_dict()
        tuning = {
            k: (new[k] - base[k]).detach().cpu()
            for k in new
            if new[k].dtype.is_floating_point and not torch.equal(new[k], base[k])
        }
    with torch.no_grad():
        normalised, stats = (tuned if tuning else G).normalised_planes(ws)
    op = {
        "op": "invert",
        "yaw": round(yaw, 2),
        "pitch": round(pitch, 2),
        "framed": framed,
        "estimated": None if framed else [round(est_yaw, 2), round(est_pitch, 2)],
        "steps": [steps_run.get(stage, 0) for stage in ("w", "w+", "tuning")],  # as run (each stage's most: config)
    }
    face = Face(ws.cpu(), AppearanceStats(stats.mean.cpu(), stats.std.cpu()), engine.model_id, None, None, [op], tuning)
    return face, {
        "yaw": yaw,
        "pitch": pitch,
        "estimated_pose": None if framed else (est_yaw, est_pitch),
        "quad": quad.tolist(),
        "aligned": aligned,
        "losses": losses,
        "steps": {stage: steps_run.get(stage, 0) for stage in ("w", "w+", "tuning")},
    }
