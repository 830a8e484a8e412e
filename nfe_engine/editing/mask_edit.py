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

I0 is the face's render before the edit, r the region of interest: the pixels whose label changes,
dilated by `dilate` pixels, unless given. The change is found at the target's own size (a mask painted
on a 256-pixel view and shrunk to the model's 128 would otherwise differ at every edge) and carried to
the edit's grid so that no painted pixel is lost (`paint_at_size`); outside r the target is the face's own mask.
The appearance statistics F_app stay the face's own (frozen): the edit changes geometry only. The offset is
the paper's dw+ in W+, one per layer; the official code shares one offset by all layers (`per_layer=False`),
which moves a lock of hair less (measured in docs/editing.md). As that code the offset starts at N(0,
0.01^2) and takes about 100 steps, but of Adam at lr 0.05 (that code: 0.02) with the MSE weighted 20 (was
10): in 100 steps lr 0.02 leaves an opened mouth half drawn, and the heavier MSE keeps the outside of the
ROI as it was under the larger steps (docs/editing.md). Progress callback and cancellation between steps.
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
from ..rendering.renderer import coarse_gradients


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
    lpips = engine.lpips()
    lpips_input = lpips_shrink(size, cfg.lpips_size)
    with torch.no_grad(), training_autocast(dev, engine.precision):  # in the precision of each step's features
        reference = lpips.features(lpips_input(image0 * keep))  # the outside of the ROI as it was: fixed, made once
    gen = torch.Generator(device=dev).manual_seed(cfg.seed)
    for step in range(1, cfg.steps + 1):
        if cancel is not None and cancel():
            raise Cancelled("edit cancelled; the face is unchanged")
        ws = ws0 + delta
        with training_autocast(dev, engine.precision):  # the decoders and LPIPS-VGG in bf16 where native
            normalised, _ = g.normalised_planes(ws)
            with coarse_gradients(cfg.coarse_grad):
                out = g.render_field(g.field(normalised, stats), cam2world, intrinsics, jitter=False, generator=gen)
            logits = F.interpolate(out["logits"], size=(size, size), mode="bilinear", align_corners=False)
            image = g.superresolve(out["feature_image"], ws)
            if image.shape[-1] != size:
                image = F.interpolate(image, size=(size, size), mode="bilinear", align_corners=False, antialias=True)
            ce = F.cross_entropy(logits, target_t, reduction="none")  # (1, S, S)
            terms = {
                "ce": ce.mean(),
                "ce_roi": ce[roi_d].mean(),
                "mse": ((image - image0) * keep).square().mean(),
                "lpips": lpips.distance(lpips_input(image * keep), reference).mean(),
            }
        loss = cfg.ce * terms["ce"] + cfg.ce_roi * terms["ce_roi"] + cfg.mse * terms["mse"] + cfg.lpips * terms["lpips"]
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


def lpips_shrink(size: int, lpips_size: int | None) -> Callable[[torch.Tensor], torch.Tensor]:
    """The map LPIPS's inputs (1, 3, size, size) go through: an area shrink to `lpips_size` (EG3D's projector's
    `mode="area"`), or the identity where no shrink is asked for or needed (the reference path, bit for bit)."""
    if lpips_size is None or size <= lpips_size:
        return lambda x: x
    return lambda x: F.interpolate(x, size=(lpips_size, lpips_size), mode="area")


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
