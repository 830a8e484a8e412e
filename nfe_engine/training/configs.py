"""The training stages' settings: one dataclass per stage, the single source of `nfe train`'s options.

Torch-free, so the command line can build its options from them without loading torch. The comment
on a field is its `--help` (see `cli_options.py`); fields whose type is not a plain value (loss
weights, Adam betas) are settings of the code, not options.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from ..model.config import PRECISIONS

TRAIN_HEADS, TRAIN_VIEWS = 2000, 4  # the base's training set: world heads 1,000,000 .. and views of each
ABLATIONS = ("no-sim", "whole-image-hist", "parser-masks", "shared-decoder", "label-branch")
DECODER_ABLATIONS = {"shared-decoder": "shared", "label-branch": "label-branch"}  # ablation -> decoder_variant
CHOICES = {"precision": PRECISIONS, "ablations": ABLATIONS}  # the values a field's option accepts


@dataclass
class BaseTrainConfig:
    preset: str = "tiny"  # generator preset (tiny, ffhq512, ...)
    heads: int = TRAIN_HEADS  # synthetic training heads
    views: int = TRAIN_VIEWS  # views of each training head
    batch: int = 4  # images per step
    steps: int = 4000  # optimisation steps (the length of the learning-rate schedule)
    lr: float = 2e-3  # peak learning rate of the cosine schedule
    betas: tuple[float, float] = (0.9, 0.99)
    swap_prob: float = 0.5  # probability of conditioning the mapping on a random pose instead of the rendering camera
    lpips_size: int = 64  # LPIPS on the super-resolved image resized to this (VGG at 128 px costs 4x)
    weights: dict = field(
        default_factory=lambda: {"l1_raw": 1.0, "l1": 1.0, "lpips": 1.0, "depth": 5.0, "opacity": 1.0}
    )
    seed: int = 0
    checkpoint_every: int = 100  # steps between checkpoints
    init: str | None = None  # start from this model file's weights (e.g. nfe_engine/weights/default_base.safetensors)
    # factor on the mapping's learning rate: 100 undoes EG3D's lr_multiplier 0.01, made for a GAN that sees
    # 25 M images (a regression of a few thousand heads would otherwise never move the mapping)
    mapping_lr_scale: float = 100.0
    until: int | None = None  # stop at this step; the learning-rate schedule still spans --steps
    # forward pass in bf16 autocast (auto: where the CPU has native bf16, about 1.5-1.8x faster a step) or fp32
    precision: str = "auto"
    # differentiate the coarse pass of each render too (on, as EG3D) or only the importance pass (off: a
    # step about 1.2x faster, nearly the same gradient; nfe bench train)
    coarse_grad: bool = True


@dataclass
class FinetuneConfig:
    batch: int = 3  # samples per step (the paper's B = 3 for L_Sim)
    steps: int = 1500  # optimisation steps
    lr: float = 2e-3  # peak learning rate of the cosine schedule
    betas: tuple[float, float] = (0.0, 0.99)
    truncation: float = 1.0  # truncation of the latents drawn for training
    lambdas: dict = field(default_factory=lambda: {"l1": 15.0, "lpips": 15.0, "ce": 1.0, "depth": 5.0, "sim": 15.0})
    lpips_size: int = 64  # LPIPS on the images resized to this
    histogram_size: int = 64  # L_Sim's histograms on the images resized to this
    reference: int = 0  # k: whose appearance the L_Sim renders take (the paper's k = 1, the first)
    ablations: tuple[str, ...] = ()  # an ablation baseline of the paper (repeatable; see docs/model-card.md)
    seed: int = 0
    checkpoint_every: int = 50  # steps between checkpoints
    # start from this NeRFFaceEditing model file (e.g. the shipped default) instead of a copy of the base
    init: str | None = None
    # Theta, the teacher of the cross-entropy: a parser file or the public 79999_iter.pth (default: the embedded parser)
    parser: str | None = None
    precision: str = "auto"  # forward pass in bf16 autocast (auto: where the CPU has native bf16) or fp32
    coarse_grad: bool = True  # differentiate the coarse pass of each render too (on) or only the importance pass (off)


@dataclass
class ParserTrainConfig:
    width: float = 0.25  # channel width of the BiSeNet relative to the public one
    size: int = 256  # image size
    batch: int = 16  # images per step
    steps: int = 6000  # optimisation steps
    lr: float = 2e-3  # peak learning rate of the cosine schedule
    aux_weight: float = 0.4  # weight of the auxiliary heads' cross-entropy
    seed: int = 0
    detail: int = 2  # detail decoder stages: 2 to full resolution, 1 to 1/2, 0 the public BiSeNet's 1/8 output
    init: str | None = None  # start from this parser file's weights (a detail decoder it lacks starts fresh)


WORLD_HEADS, WORLD_VIEWS = 10_000, 8  # the world stage's training set: heads 1,000,000 .. and the cameras of each
POINT_TERMS = ("occupancy", "free_space", "colour", "labels")  # the world stage's loss terms at points, then on images
IMAGE_TERMS = ("l1_raw", "l1", "lpips", "depth", "opacity", "ce", "sim", "patch", "patch_depth")
CHOICES["without"] = POINT_TERMS + IMAGE_TERMS


@dataclass
class WorldTrainConfig:
    preset: str = "tiny"  # generator preset of a model trained from random weights (ignored with --init)
    heads: int = WORLD_HEADS  # synthetic training heads (seeds 1,000,000 ..; the held-out heads are 900,000 ..)
    views: int = WORLD_VIEWS  # cameras of each training head (rendered when drawn), for the image terms
    batch: int = 3  # heads rendered per step (the paper's B = 3 for L_Sim)
    point_heads: int = 8  # heads taught at points per step (the first --batch of them are also rendered)
    image_every: int = 1  # steps between the image terms' renders (the points are taught every step, ~7x cheaper)
    surface_points: int = 2048  # surface points per head and step (colour and label; rare labels drawn more)
    near_points: int = 2048  # points near the surface per head and step (occupancy)
    free_points: int = 2048  # points anywhere in the box per head and step (occupancy)
    steps: int = 6000  # optimisation steps (the length of the learning-rate schedule)
    until: int | None = None  # stop at this step; the learning-rate schedule still spans --steps
    lr: float = 1e-3  # peak learning rate of the cosine schedule
    betas: tuple[float, float] = (0.9, 0.99)
    mapping_lr_scale: float = 100.0  # factor on the mapping's learning rate (undoes EG3D's lr_multiplier 0.01)
    swap_prob: float = 0.5  # probability of conditioning the mapping on a random pose instead of the rendering camera
    # loss weights; a weight of 0 turns its term off (the points: occupancy, off by default as it slows every
    # image term, see the model card's ablation; colour, labels; the images:
    # l1_raw neural image, l1 and lpips super-resolved image at full size, depth, opacity, ce the world's
    # labels on the rendered logits, sim the paper's L_Sim, patch the field at full resolution: colour, opacity
    # and labels of a rendered patch, patch_depth its depth)
    weights: dict = field(
        default_factory=lambda: {
            "occupancy": 0.0,
            "free_space": 0.0,
            "colour": 5.0,
            "labels": 1.0,
            "l1_raw": 1.0,
            "l1": 1.0,
            "lpips": 1.0,
            "depth": 5.0,
            "opacity": 1.0,
            "ce": 1.0,
            "sim": 1.0,
            "patch": 1.0,
            "patch_depth": 5.0,
        }
    )
    without: tuple[str, ...] = ()  # a loss term turned off (repeatable; the ablations of the model card)
    histogram_size: int = 64  # L_Sim's histograms on the images resized to this
    # disk budget of the 3-D truth cache (about 0.34 MB a head); refused before any work if over
    point_cache_gb: float = 4.0
    seed: int = 0
    checkpoint_every: int = 100  # steps between checkpoints
    init: str | None = None  # start from this NeRFFaceEditing model file (e.g. nfe_engine/weights/default.safetensors)
    # grow the tri-planes to this resolution first (0: keep them): new layers start as an upsampling of the planes
    plane_resolution: int = 0
    precision: str = "auto"  # forward pass in bf16 autocast (auto: where the CPU has native bf16) or fp32
    coarse_grad: bool = True  # differentiate the coarse pass of each render too (on) or only the importance pass (off)
