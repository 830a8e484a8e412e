"""Mask-guided geometry editing (paper Sec. 3.4): optimise an offset dw+ of a face's W+ latent so that
the semantic mask Psi_geo renders at one camera becomes the target mask, while the image outside the
region of interest stays as it was.

  L = ce * CE(rendered logits, target labels)                       (mean over all pixels)
    + ce_roi * CE(rendered logits, target labels)                   (mean over the ROI's pixels)
    + lpips * LPIPS(I ⊙ (1 - r), I0 ⊙ (1 - r)) + mse * MSE(I ⊙ (1 - r), I0 ⊙ (1 - r))

The paper's loss is the first and last lines. With a mask decoder that is unsure of its own labels
everywhere, the whole-image mean is lowered fastest by sharpening the logits the edit does not touch,
and a small painted change (a lock of hair, a nose) barely moves (measured in docs/editing.md); the
ROI term gives the painted pixels the weight of the whole image. LPIPS is taken at most at 256² (`lpips_size`).

How the outside of the ROI is kept (`preserve`): "image" is the loss above on the whole super-resolved image (the
reference path). "window" (the default) takes it on the whole image only every `full_every` steps; between, it
super-resolves only a window around the ROI (`sr_window`) and takes the loss there, and elsewhere keeps the
neural feature image F (the super-resolution's whole input) as it was, feature_mse * MSE(F, F0). The
super-resolved image is a local function of F and of W+'s last layer, which the offset moves too and which
reaches every pixel: the whole-image steps hold it (docs/benchmarks.md).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from ..camera import Camera
from ..errors import Cancelled, NFEError
from ..face import Face
from ..labels import LABEL_NAMES, NUM_LABELS
from ..model.precision import training_autocast
from ..networks.superresolution import UPSCALE, WINDOW_MARGIN
from ..rendering.renderer import coarse_gradients

PRESERVE = ("window", "image")  # EditConfig.preserve: how an edit keeps the image outside the region of interest


@dataclass
class EditConfig:
    steps: int = 100
    lr: float = 0.05  # the official code: 0.02 (docs/editing.md)
    init_std: float = 0.01  # the offset starts at N(0, 0.01^2), as the official editing code
    per_layer: bool = True  # one offset per layer of W+ (the paper's dw+); False: one shared by all (the official code)
    ce: float = 1.0
    ce_roi: float = 1.0  # cross-entropy averaged over the ROI alone (0: the paper's loss)
    lpips: float = 1.0
    mse: float = 20.0  # weight of the MSE outside the ROI: keeps the rest of the face as it was
    dilate: int = 3  # pixels the label change is grown by to make the region of interest
    size: int | None = None  # image size the losses are taken at (default: the model's output)
    seed: int = 0  # draws the offset's start and the rays' jitter
    # LPIPS on the images area-shrunk to at most this many pixels a side, as EG3D's and StyleGAN2's projectors
    # take it at 256 (VGG's features are learnt near 224 px): at 512 px it is a quarter of a large model's step
    # (docs/benchmarks.md). None: at the loss size (the reference path); no change where `size` <= lpips_size.
    lpips_size: int | None = 256
    # False: the coarse (stratified) samples enter the march as constants (training's `coarse_grad=False`): the
    # loss's value is the reference's, its gradient leaves out the coarse pass's backward. True: the reference.
    coarse_grad: bool = True
    # how the image outside the ROI is kept: "window" (the super-resolved image in a window around the ROI, the neural
    # features elsewhere) or "image" (the whole super-resolved image: the reference path)
    preserve: str = "window"
    full_every: int = 2  # "window": the whole image's loss every this many steps (it holds the super-resolution's
    # style, which the offset moves and which reaches every pixel; measured in docs/benchmarks.md)
    feature_mse: float = 10.0  # "window": the weight of the neural features' MSE outside the ROI's box


def dilate_mask(mask: torch.Tensor, pixels: int) -> torch.Tensor:
    """mask (H, W) bool -> grown by `pixels` (square structuring element)."""
    if pixels <= 0:
        return mask
    k = 2 * pixels + 1
    return F.max_pool2d(mask[None, None].float(), k, stride=1, padding=pixels)[0, 0] > 0


def paint_at_size(target: np.ndarray, painted: np.ndarray, own: np.ndarray) -> tuple[np.ndarray, torch.Tensor]:
    """What was painted, on the edit's grid: `own` (S, S), the face's mask at the edit's size, where each pixel
    any painted pixel of `target` (M, M) falls in takes the label painted most there (a one-pixel stroke
    survives shrinking, which nearest-neighbour resampling would drop on every other row).
    painted (M, M) bool: where target differs from the face's mask at size M -> (labels (S, S) uint8, those pixels
    (S, S) bool)."""
    size = own.shape[0]
    share = torch.zeros(NUM_LABELS, size, size)  # each label's painted share of each cell, one label at a time (a
    for label in np.unique(target[painted]):  # one-hot of a 4096-px mask would be 1 GB)
        hit = torch.from_numpy((target == label) & painted).float()
        share[label] = F.adaptive_avg_pool2d(hit[None, None], size)[0, 0]
    cells = share.sum(0) > 0
    out = own.copy()
    out[cells.numpy()] = share.argmax(0).to(torch.uint8).numpy()[cells.numpy()]
    return out, cells


def resize_region(mask: np.ndarray, size: int) -> torch.Tensor:
    """(H, W) bool -> (size, size) bool: a pixel is in the region where any pixel it covers is (a thin
    stroke survives shrinking; enlarging repeats pixels)."""
    if mask.shape == (size, size):
        return torch.from_numpy(mask)
    return F.adaptive_max_pool2d(torch.from_numpy(mask)[None, None].float(), size)[0, 0] > 0


def edit_face(
    engine,
    face: Face,
    camera: Camera,
    target: np.ndarray,
    roi: np.ndarray | None = None,
    cfg: EditConfig | None = None,
    progress: Callable[[int, int, dict], None] | None = None,
    cancel: Callable[[], bool] | None = None,
) -> Face:
    """A new Face whose Psi_geo mask at `camera` is `target` (H, W) uint8 labels; `roi` (H, W) bool optional."""
    cfg = cfg or EditConfig()
    if cfg.steps < 1:
        raise NFEError(f"an edit takes at least 1 optimisation step, got {cfg.steps}")
    if cfg.preserve not in PRESERVE:
        raise NFEError(f"unknown preserve {cfg.preserve!r}; accepted: {', '.join(PRESERVE)}")
    if cfg.full_every < 1:
        raise NFEError(f"full_every must be 1 or more (steps between whole-image losses), got {cfg.full_every}")
    g = engine.generator_for(face)
    if not g.disentangled:
        raise NFEError(f"model {engine.model_id} has no geometry decoder, so its faces cannot be edited by masks")
    if target.dtype != np.uint8 or target.max(initial=0) >= NUM_LABELS:
        raise NFEError(f"target mask labels must be 0..{NUM_LABELS - 1} (uint8); got values up to {int(target.max())}")
    for name, mask in (("target mask", target), ("region of interest", roi)):
        if mask is not None and mask.ndim != 2:
            raise NFEError(f"the {name} must be a single-channel (H, W) image, got shape {mask.shape}")
        if mask is not None and mask.shape[0] != mask.shape[1]:
            raise NFEError(
                f"the {name} must be square, as the camera's view is; got {mask.shape[1]}x{mask.shape[0]} pixels"
            )
    if not 8 <= target.shape[0] <= 4096:
        raise NFEError(f"the target mask must be 8 to 4096 pixels a side, got {target.shape[0]}")
    size = cfg.size or engine.cfg.image_resolution
    before = engine.render(face, camera, size, ("rgb", "labels"), jitter=False)
    # what was painted: the mask against the face's own at the mask's size (resampling would move every edge)
    own = (
        before["labels"]
        if target.shape[0] == size
        else engine.render(face, camera, target.shape[0], ("labels",), jitter=False)["labels"]
    )
    painted, painted_cells = paint_at_size(target, target != own, before["labels"])
    if roi is None:
        roi_t = dilate_mask(painted_cells, cfg.dilate)
    else:
        roi_t = resize_region(np.asarray(roi) > 0.5, size)
    if not roi_t.any():
        if roi is not None:
            raise NFEError("the region of interest is empty: paint white where the face may change")
        raise NFEError("the target mask equals the face's current mask at this camera: nothing to edit")
    target = np.where(roi_t.numpy(), painted, before["labels"]).astype(np.uint8)  # outside the region: the face's own
    dev = engine.device
    keep = (~roi_t).float().to(dev)[None, None]
    target_t = torch.from_numpy(target.astype(np.int64)).to(dev)[None]
    roi_d = roi_t.to(dev)[None]
    image0 = torch.from_numpy(before["rgb"]).permute(2, 0, 1)[None].to(dev) * 2 - 1
    stats = face.appearance.to(dev)
    ws0 = face.ws.to(dev)
    shape = ws0.shape if cfg.per_layer else (1, 1, ws0.shape[-1])
    init = torch.Generator().manual_seed(cfg.seed)
    delta = (torch.randn(shape, generator=init) * cfg.init_std).to(dev).requires_grad_()
    opt = torch.optim.Adam([delta], lr=cfg.lr)
    cam2world = torch.from_numpy(camera.cam2world).to(dev)[None]
    intrinsics = torch.from_numpy(camera.intrinsics).to(dev)[None]
    gen = torch.Generator(device=dev).manual_seed(cfg.seed)

    def render(ws: torch.Tensor) -> dict[str, torch.Tensor]:
        normalised, _ = g.normalised_planes(ws)
        with coarse_gradients(cfg.coarse_grad):
            return g.render_field(g.field(normalised, stats), cam2world, intrinsics, jitter=False, generator=gen)

    lpips = engine.lpips()
    lpips_input = lpips_shrink(size, cfg.lpips_size)
    sr = g.superresolution.cfg
    window = None
    if cfg.preserve == "window" and sr.noise_mode == "none":  # a noise image is the whole image's: no window of it
        window = sr_window(roi_t, size, sr.input_resolution, g.cfg.rendering.neural_rendering_resolution)
    with torch.no_grad(), training_autocast(dev, engine.precision):  # in the precision of each step's features
        reference = lpips.features(lpips_input(image0 * keep))  # the outside of the ROI as it was: fixed, made once
        held = None if window is None else WindowKeep(window, render(ws0)["feature_image"], image0, keep)
        if held is not None:
            held.reference = lpips.features(lpips_input(held.keep_image))
    for step in range(1, cfg.steps + 1):
        if cancel is not None and cancel():
            raise Cancelled("edit cancelled; the face is unchanged")
        ws = ws0 + delta
        with training_autocast(dev, engine.precision):  # the decoders and LPIPS-VGG in bf16 where native
            out = render(ws)
            logits = F.interpolate(out["logits"], size=(size, size), mode="bilinear", align_corners=False)
            ce = F.cross_entropy(logits, target_t, reduction="none")  # (1, S, S)
            terms = {"ce": ce.mean(), "ce_roi": ce[roi_d].mean()}
            if held is not None and (step - 1) % cfg.full_every:  # the first step and every full_every-th: whole
                image = g.superresolve(out["feature_image"], ws, window=window.input)
                terms["mse"] = held.image_mse(image)
                terms["feature_mse"] = held.feature_mse(out["feature_image"])
                terms["lpips"] = lpips.distance(lpips_input(image * held.keep), held.reference).mean() * held.share
            else:
                image = g.superresolve(out["feature_image"], ws)
                if image.shape[-1] != size:
                    image = F.interpolate(image, size=(size, size), mode="bilinear", antialias=True)
                terms["mse"] = ((image - image0) * keep).square().mean()
                terms["lpips"] = lpips.distance(lpips_input(image * keep), reference).mean()
        loss = cfg.ce * terms["ce"] + cfg.ce_roi * terms["ce_roi"] + cfg.mse * terms["mse"] + cfg.lpips * terms["lpips"]
        if "feature_mse" in terms:
            loss = loss + cfg.feature_mse * terms["feature_mse"]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if progress is not None:
            progress(step, cfg.steps, {k: float(v.detach()) for k, v in terms.items()})
    roi_np = roi_t.numpy()
    changed = sorted({LABEL_NAMES[i] for i in np.unique(np.concatenate([target[roi_np], before["labels"][roi_np]]))})
    edited = Face(
        (ws0 + delta).detach().cpu(),
        face.appearance,
        engine.model_id,
        face.seed,
        face.truncation,
        list(face.history),
        face.tuning,
    )
    after = engine.render(edited, camera, size, ("labels",), jitter=False)["labels"]
    op = {
        "op": "edit",
        "camera": camera.label().round(6).tolist(),
        "steps": cfg.steps,
        "roi_pixels": int(roi_np.sum()),
        "labels": changed,
        "iou": painted_iou(target, before["labels"], after, roi_np),
        **engine.provenance(face),
    }
    edited.history.append(op)
    return edited


@dataclass(frozen=True)
class Window:
    """A window of the super-resolved image around the ROI, each box (top, bottom, left, right) in pixels of the
    super-resolution's input: `input` the window, `valid` the part of it that equals the whole image's there,
    `free` the part where the neural features may change (the ROI's neural pixels; all that they reach through
    the resize and the super-resolution lies inside `valid`)."""

    input: tuple[int, int, int, int]
    valid: tuple[int, int, int, int]
    free: tuple[int, int, int, int]


def sr_window(roi: torch.Tensor, size: int, input_resolution: int, neural_resolution: int) -> Window | None:
    """The window around `roi` (S, S) bool that an edit super-resolves. `free` is the ROI's bounding box grown by a
    neural pixel (k = input_resolution / neural_resolution input pixels), `valid` that grown by the reach of a
    neural pixel (k / 2 for the resize, `WINDOW_MARGIN` for the blocks), `input` that grown by `WINDOW_MARGIN`;
    all clamped to the image. None where the loss's size is not the super-resolution's output (the image path
    resizes it) or the window is the whole image."""
    if size != UPSCALE * input_resolution:
        return None
    k = -(-input_resolution // neural_resolution)
    reach = k + -(-k // 2)  # the free box's edge and what a neural pixel there reaches through the resize
    grow = {"free": k, "valid": reach + WINDOW_MARGIN, "input": reach + 2 * WINDOW_MARGIN}
    rows, cols = (torch.nonzero(roi.any(dim)).flatten() for dim in (1, 0))
    box = [
        (int(lo) // UPSCALE, -(-(int(hi) + 1) // UPSCALE))
        for lo, hi in ((rows.min(), rows.max()), (cols.min(), cols.max()))
    ]
    boxes = {}
    for name, g in grow.items():
        (t, b), (le, r) = ((max(a - g, 0), min(z + g, input_resolution)) for a, z in box)
        boxes[name] = (t, b, le, r)
    if boxes["input"] == (0, input_resolution, 0, input_resolution):
        return None
    return Window(**boxes)


class WindowKeep:
    """The "window" path's loss outside the ROI: the image's where the window's image is the whole image's
    (`Window.valid`), the neural features' on every neural pixel not wholly inside `Window.free`; the image's a
    sum over its pixels over the image's pixel count, as the reference's mean. features0 (1, 32, r, r) and
    image0 (1, 3, S, S) as they were, keep (1, 1, S, S) the outside of the ROI."""

    def __init__(self, window: Window, features0: torch.Tensor, image0: torch.Tensor, keep: torch.Tensor):
        size = image0.shape[-1]
        top, bottom, left, right = window.input
        self.out = tuple(UPSCALE * v for v in window.input)  # in output pixels

        def mask(box: tuple[int, int, int, int]) -> torch.Tensor:
            m = torch.zeros_like(keep)
            t, b, le, r = (UPSCALE * v for v in box)
            m[..., t:b, le:r] = 1
            return m

        self.features0, self.size = features0, size
        self.image0 = self.crop(image0)
        self.keep = self.crop(keep * mask(window.valid))  # the window's margin differs from the whole image's
        self.keep_image = self.image0 * self.keep
        self.outside = (F.adaptive_avg_pool2d(mask(window.free), features0.shape[-1]) < 1 - 1e-6).float()
        self.share = (bottom - top) * (right - left) * UPSCALE**2 / size**2  # of the image: the window LPIPS's weight
        self.reference: torch.Tensor | None = None  # LPIPS-VGG's features of keep_image, made by the caller

    def crop(self, x: torch.Tensor) -> torch.Tensor:
        """(N, C, S, S) -> the window's part (N, C, h, w)."""
        top, bottom, left, right = self.out
        return x[..., top:bottom, left:right]

    def image_mse(self, image: torch.Tensor) -> torch.Tensor:
        """image (1, 3, h, w), the window's -> its squared error where it is kept, over the whole image's size."""
        return ((image - self.image0) * self.keep).square().sum() / (3 * self.size**2)

    def feature_mse(self, features: torch.Tensor) -> torch.Tensor:
        """features (1, 32, r, r) -> their mean squared change outside `Window.free`."""
        return ((features - self.features0) * self.outside).square().mean()


def lpips_shrink(size: int, lpips_size: int | None) -> Callable[[torch.Tensor], torch.Tensor]:
    """The map LPIPS's inputs (1, 3, size, size) go through: an area shrink to `lpips_size` (EG3D's projector's
    `mode="area"`), or the identity where no shrink is asked for or needed (the reference path, bit for bit).
    A window of the image (1, 3, h, w) shrinks by the same factor."""
    if lpips_size is None or size <= lpips_size:
        return lambda x: x
    return lambda x: F.interpolate(x, size=tuple(round(n * lpips_size / size) for n in x.shape[-2:]), mode="area")


def painted_iou(target: np.ndarray, before: np.ndarray, after: np.ndarray, roi: np.ndarray) -> dict[str, float]:
    """How far an edit drew what was painted: for each label the target gives pixels it did not have
    before, the IoU of the pixels the edit gave that label against those the target gave it, inside the
    region of interest (pixels that had the label before count for neither: an edit that drew nothing
    scores 0, however much of the label was already there).
    target, before, after (S, S) uint8 labels; roi (S, S) bool -> {label name: IoU}."""
    iou = {}
    for i in np.unique(target[roi & (target != before)]):
        new = roi & (before != i)
        painted, drawn = new & (target == i), new & (after == i)
        iou[LABEL_NAMES[i]] = round(float((painted & drawn).sum() / (painted | drawn).sum()), 4)
    return iou


def edit_warnings(op: dict, below: float = 0.2) -> list[str]:
    """A warning for each painted label an edit (`op`, the history entry) drew at IoU under `below`: the
    model may not render that label (the default model renders no glasses, docs/editing.md)
    or that shape."""
    return [
        f"the edit drew {label} at IoU {iou:.2f} of the painted shape: this model may not render {label}, or not "
        f"that shape, at this view; the face was saved with the edit as it came out"
        for label, iou in op.get("iou", {}).items()
        if iou < below
    ]
