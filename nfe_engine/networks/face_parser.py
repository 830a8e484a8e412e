"""The face-parsing network Theta: BiSeNet (Yu et al. 2018) as the public face-parsing code builds it.

ResNet-18 context path (features at 1/8, 1/16, 1/32), attention refinement modules on the 1/16 and
1/32 features plus a global-average branch, and a feature fusion module that merges the 1/8
ResNet features (standing in for the spatial path, as that code does) with the context. Module and
parameter names follow it, so the public `79999_iter.pth` (19 CelebAMask-HQ classes) loads with
`torch.load(weights_only=True)` when a user supplies it; its logits are merged to our 15 labels.
`width` scales every channel count for the small parser trained on the synthetic world.
`detail` adds a light upsampling decoder (`DetailDecoder`, not in the public code) that refines the
1/8-resolution logits with the ResNet's 1/4 and 1/2 features (level 1) and then with the image at
full resolution (level 2): glasses frames, earrings and necklaces are 1-3 px wide at 256^2, below
what a 1/8 grid can place.
"""

from __future__ import annotations

import os
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from ..errors import CheckpointError
from ..formats.state_check import check_tensors
from ..labels import CELEBAMASK_TO_LABEL, NUM_LABELS

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def _c(channels: int, width: float) -> int:
    return max(8, int(round(channels * width)))


class ConvBNReLU(nn.Module):
    def __init__(self, in_ch: int, out_ch: int, ks: int = 3, stride: int = 1, padding: int = 1):
        super().__init__()
        self.conv = nn.Conv2d(in_ch, out_ch, ks, stride, padding, bias=False)
        self.bn = nn.BatchNorm2d(out_ch)

    def forward(self, x):
        return F.relu(self.bn(self.conv(x)))


class BasicBlock(nn.Module):
    def __init__(self, in_ch: int, out_ch: int, stride: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(in_ch, out_ch, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(out_ch)
        self.conv2 = nn.Conv2d(out_ch, out_ch, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(out_ch)
        self.downsample = None
        if in_ch != out_ch or stride != 1:
            self.downsample = nn.Sequential(nn.Conv2d(in_ch, out_ch, 1, stride, bias=False), nn.BatchNorm2d(out_ch))

    def forward(self, x):
        residual = self.bn2(self.conv2(F.relu(self.bn1(self.conv1(x)))))
        shortcut = x if self.downsample is None else self.downsample(x)
        return F.relu(shortcut + residual)


class Resnet18(nn.Module):
    def __init__(self, width: float = 1.0):
        super().__init__()
        c = [_c(n, width) for n in (64, 128, 256, 512)]
        self.conv1 = nn.Conv2d(3, c[0], 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(c[0])
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        self.layer1 = nn.Sequential(BasicBlock(c[0], c[0]), BasicBlock(c[0], c[0]))
        self.layer2 = nn.Sequential(BasicBlock(c[0], c[1], 2), BasicBlock(c[1], c[1]))
        self.layer3 = nn.Sequential(BasicBlock(c[1], c[2], 2), BasicBlock(c[2], c[2]))
        self.layer4 = nn.Sequential(BasicBlock(c[2], c[3], 2), BasicBlock(c[3], c[3]))

    def forward(self, x):
        """-> features at 1/2, 1/4, 1/8, 1/16, 1/32 of the input."""
        feat2 = F.relu(self.bn1(self.conv1(x)))
        feat4 = self.layer1(self.maxpool(feat2))
        feat8 = self.layer2(feat4)
        feat16 = self.layer3(feat8)
        return feat2, feat4, feat8, feat16, self.layer4(feat16)


class AttentionRefinementModule(nn.Module):
    def __init__(self, in_ch: int, out_ch: int):
        super().__init__()
        self.conv = ConvBNReLU(in_ch, out_ch)
        self.conv_atten = nn.Conv2d(out_ch, out_ch, 1, bias=False)
        self.bn_atten = nn.BatchNorm2d(out_ch)

    def forward(self, x):
        feat = self.conv(x)
        atten = torch.sigmoid(self.bn_atten(self.conv_atten(F.adaptive_avg_pool2d(feat, 1))))
        return feat * atten


class ContextPath(nn.Module):
    def __init__(self, width: float = 1.0):
        super().__init__()
        self.resnet = Resnet18(width)
        c128 = _c(128, width)
        self.arm16 = AttentionRefinementModule(_c(256, width), c128)
        self.arm32 = AttentionRefinementModule(_c(512, width), c128)
        self.conv_head32 = ConvBNReLU(c128, c128)
        self.conv_head16 = ConvBNReLU(c128, c128)
        self.conv_avg = ConvBNReLU(_c(512, width), c128, ks=1, padding=0)

    def forward(self, x):
        """-> ResNet features at 1/2, 1/4, 1/8 and the context at 1/8, 1/16."""
        feat2, feat4, feat8, feat16, feat32 = self.resnet(x)
        avg = self.conv_avg(F.adaptive_avg_pool2d(feat32, 1))
        feat32_sum = self.arm32(feat32) + F.interpolate(avg, feat32.shape[2:], mode="nearest")
        feat32_up = self.conv_head32(F.interpolate(feat32_sum, feat16.shape[2:], mode="nearest"))
        feat16_sum = self.arm16(feat16) + feat32_up
        feat16_up = self.conv_head16(F.interpolate(feat16_sum, feat8.shape[2:], mode="nearest"))
        return feat2, feat4, feat8, feat16_up, feat32_up


class FeatureFusionModule(nn.Module):
    def __init__(self, in_ch: int, out_ch: int):
        super().__init__()
        self.convblk = ConvBNReLU(in_ch, out_ch, ks=1, padding=0)
        self.conv1 = nn.Conv2d(out_ch, out_ch // 4, 1, bias=False)
        self.conv2 = nn.Conv2d(out_ch // 4, out_ch, 1, bias=False)

    def forward(self, fsp, fcp):
        feat = self.convblk(torch.cat([fsp, fcp], dim=1))
        atten = torch.sigmoid(self.conv2(F.relu(self.conv1(F.adaptive_avg_pool2d(feat, 1)))))
        return feat * atten + feat


class BiSeNetOutput(nn.Module):
    def __init__(self, in_ch: int, mid_ch: int, n_classes: int):
        super().__init__()
        self.conv = ConvBNReLU(in_ch, mid_ch)
        self.conv_out = nn.Conv2d(mid_ch, n_classes, 1, bias=False)

    def forward(self, x):
        return self.conv_out(self.conv(x))


DETAIL_LEVELS = (0, 1, 2)  # BiSeNet(detail=...): no decoder, to 1/2, to the input's resolution


class DetailDecoder(nn.Module):
    """Fused 1/8 features (N, c8, H/8, W/8) + ResNet features at 1/4 (N, c4) and 1/2 (N, c2) -> logits at 1/2,
    or with `full_res` at the input's size. Each stage upsamples, concatenates the skip and mixes with one
    3x3 conv (a U-Net's decoder, kept small). The full-resolution stage's skip is the image itself (where
    a 1 px frame's edges are): a residual whose last conv starts at zero, so a level-1 decoder's weights
    give the same logits before it is trained (a 1x1 conv commutes with bilinear upsampling)."""

    def __init__(self, c8: int, c4: int, c2: int, n_classes: int, full_res: bool = False):
        super().__init__()
        self.up4 = ConvBNReLU(c8 + c4, c4)
        self.up2 = ConvBNReLU(c4 + c2, c2)
        self.conv_out = nn.Conv2d(c2, n_classes, 1)
        self.full_res = full_res
        if full_res:
            self.up1 = nn.Sequential(ConvBNReLU(c2 + 3, c2), nn.Conv2d(c2, c2, 3, padding=1))
            nn.init.zeros_(self.up1[1].weight)
            nn.init.zeros_(self.up1[1].bias)

    def forward(self, fused8, feat4, feat2, image=None):
        up = dict(mode="bilinear", align_corners=False)
        x = self.up4(torch.cat([F.interpolate(fused8, feat4.shape[2:], **up), feat4], 1))
        x = self.up2(torch.cat([F.interpolate(x, feat2.shape[2:], **up), feat2], 1))
        if self.full_res:
            x = F.interpolate(x, image.shape[2:], mode="bilinear", align_corners=True)
            x = x + self.up1(torch.cat([x, image], 1))
        return self.conv_out(x)


class BiSeNet(nn.Module):
    """image (N, 3, H, W), ImageNet-normalised -> logits (N, n_classes, H, W); with aux=True also the
    auxiliary heads' logits (a list, same size) for deep supervision: the 1/8 and 1/16 context heads, and
    with `detail` the 1/8 fused head whose output the detail decoder refines. `detail`: 0 the public
    network (logits at 1/8), 1 the decoder to 1/2, 2 and on to the input's resolution."""

    def __init__(self, n_classes: int = NUM_LABELS, width: float = 1.0, detail: int = 0):
        super().__init__()
        if detail not in DETAIL_LEVELS:
            raise ValueError(f"detail must be one of {DETAIL_LEVELS}, got {detail!r}")
        self.n_classes, self.width, self.detail_level = n_classes, width, int(detail)
        self.has_detail = self.detail_level > 0
        self.cp = ContextPath(width)
        c256 = _c(256, width)
        self.ffm = FeatureFusionModule(_c(128, width) + _c(128, width), c256)
        self.conv_out = BiSeNetOutput(c256, c256, n_classes)
        self.conv_out16 = BiSeNetOutput(_c(128, width), _c(64, width), n_classes)
        self.conv_out32 = BiSeNetOutput(_c(128, width), _c(64, width), n_classes)
        if self.has_detail:
            self.detail = DetailDecoder(c256, _c(64, width), _c(64, width), n_classes, full_res=self.detail_level >= 2)

    def forward(self, x: torch.Tensor, aux: bool = False):
        h, w = x.shape[2:]
        feat2, feat4, feat8, cp8, cp16 = self.cp(x)
        up = dict(size=(h, w), mode="bilinear", align_corners=True)
        fused = self.ffm(feat8, cp8)
        coarse = self.conv_out(fused)
        out = self.detail(fused, feat4, feat2, x) if self.has_detail else coarse
        if out.shape[2:] != (h, w):  # level 2 predicts at the input's size already
            out = F.interpolate(out, **up)
        if not aux:
            return out
        heads = [self.conv_out16(cp8), self.conv_out32(cp16)] + ([coarse] if self.has_detail else [])
        return out, [F.interpolate(head, **up) for head in heads]


def celebamask_to_labels(logits19: torch.Tensor) -> torch.Tensor:
    """(N, 19, H, W) CelebAMask-HQ logits -> (N, 15, H, W) log-probabilities of our labels (merged classes
    add their probabilities)."""
    logp = torch.log_softmax(logits19, dim=1)
    index = torch.tensor(CELEBAMASK_TO_LABEL, device=logits19.device)
    out = torch.full(
        (logits19.shape[0], NUM_LABELS, *logits19.shape[2:]), float("-inf"), device=logits19.device, dtype=logp.dtype
    )
    for ours in range(NUM_LABELS):
        members = (index == ours).nonzero().flatten()
        out[:, ours] = torch.logsumexp(logp[:, members], dim=1)
    return out


class FaceParser:
    """Theta as the method uses it: RGB in [0, 1] -> 15-label logits at the input resolution."""

    def __init__(self, net: BiSeNet, input_size: int | None = None):
        self.net = net.eval()
        self.input_size = input_size
        self.mean = torch.tensor(IMAGENET_MEAN).reshape(1, 3, 1, 1)
        self.std = torch.tensor(IMAGENET_STD).reshape(1, 3, 1, 1)

    def logits(self, rgb: torch.Tensor) -> torch.Tensor:
        """rgb (N, 3, H, W) in [0, 1] -> (N, 15, H, W). Differentiable (used as a loss)."""
        h, w = rgb.shape[2:]
        x = (rgb - self.mean.to(rgb)) / self.std.to(rgb)
        if self.input_size and (h, w) != (self.input_size, self.input_size):
            x = F.interpolate(x, size=(self.input_size, self.input_size), mode="bilinear", align_corners=False)
        out = self.net(x)
        if self.net.n_classes == len(CELEBAMASK_TO_LABEL):
            out = celebamask_to_labels(out)
        if out.shape[2:] != (h, w):
            out = F.interpolate(out, size=(h, w), mode="bilinear", align_corners=False)
        return out

    @torch.no_grad()
    def labels(self, rgb: torch.Tensor) -> torch.Tensor:
        return self.logits(rgb).argmax(dim=1)


# what a parser file's metadata may ask for: the public network is width 1, ours 0.25-0.5, at 256-512²
PARSER_WIDTHS = (0.05, 2.0)
PARSER_INPUT_SIZES = (16, 2048)
PARSER_CLASSES = (NUM_LABELS, len(CELEBAMASK_TO_LABEL))


def bisenet_from_metadata(path, meta: dict[str, str], levels=DETAIL_LEVELS) -> tuple[BiSeNet, int]:
    """The (untrained) network and input size a parser file's metadata describes, each value typed and
    bounded before anything is built: a `width` of 500 would ask for 37 GB. `levels`: the detail levels
    the reader accepts. Raises CheckpointError."""

    def number(key: str, kind, low, high):
        try:
            value = kind(meta[key])
        except KeyError:
            raise CheckpointError(f"{path} is not a complete face-parser file: its metadata lacks {key!r}") from None
        except (TypeError, ValueError):
            value = None
        if value is None or not low <= value <= high:  # NaN fails both comparisons
            raise CheckpointError(
                f"{path} has face-parser {key} {str(meta[key])[:40]!r}; accepted: {kind.__name__} from {low} to {high}"
            )
        return value

    n_classes = int(number("n_classes", int, 1, 64))
    if n_classes not in PARSER_CLASSES:
        raise CheckpointError(f"{path} has a parser of {n_classes} classes; accepted: {PARSER_CLASSES}")
    width = number("width", float, *PARSER_WIDTHS)
    input_size = number("input_size", int, *PARSER_INPUT_SIZES)
    level = meta.get("detail", "0")
    if level not in {str(v) for v in levels}:
        raise CheckpointError(
            f"{path} has detail level {str(level)[:40]!r}; this version reads {', '.join(map(str, levels))}"
        )
    return BiSeNet(n_classes, width, detail=int(level)), input_size


def load_bisenet_pth(path: str | os.PathLike) -> FaceParser:
    """The public face-parsing BiSeNet (`79999_iter.pth`, 19 classes, 512 x 512 input), loaded without
    executing anything (`torch.load(weights_only=True)`) and strictly checked."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"face-parsing checkpoint {path} does not exist")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any unreadable file: one message
        raise CheckpointError(f"{path} is not a readable PyTorch state dict: {exc}") from exc
    net = BiSeNet(n_classes=len(CELEBAMASK_TO_LABEL))
    expected = net.state_dict()
    if isinstance(state, dict):
        for k, v in expected.items():  # checkpoints saved before BatchNorm counted its batches lack these
            if k.endswith("num_batches_tracked") and k not in state:
                state[k] = torch.zeros_like(v)
    check_tensors(expected, state, str(path), "the public BiSeNet face parser (79999_iter.pth)")
    net.load_state_dict(state)
    return FaceParser(net, input_size=512)
