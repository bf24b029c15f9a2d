"""Shared-encoder depth and pose networks (paper Sec. V-A).

A ResNet18 (or ResNet50) encoder modified for one input channel feeds Monodepth2's depth decoder
and Monodepth2's pose decoder (the shared-encoder variant: the two frames' deepest features are
squeezed and concatenated). :class:`DepthPoseNet` owns all three and exposes them as plain
methods, so a training step computes each frame's features once and reuses them for depth and
pose (:meth:`DepthPoseNet.predict_group`). Upstream ran the encoder 11 times per 3-frame group;
reusing the features is the same math (same outputs and gradients) and about twice as fast.

The ResNet is written here because torchvision does not install beside the CPU torch wheel; its
parameter names match torchvision's so a local torchvision-format ImageNet state dict loads
directly (:func:`load_imagenet_weights`). Nothing is ever downloaded.

Example:
    >>> import torch
    >>> from thermodepth.params import ModelParams
    >>> p = ModelParams("resnet18", pretrained_weights=None, input_mean=0.45, input_std=0.225)
    >>> net = DepthPoseNet(p).eval()
    >>> feats = net.encode(torch.zeros(2, 1, 64, 80))
    >>> [tuple(d.shape) for d in net.depth(feats)]
    [(2, 1, 64, 80), (2, 1, 32, 40), (2, 1, 16, 20), (2, 1, 8, 10)]
    >>> tuple(net.pose(feats, feats).shape)
    (2, 6)
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from thermodepth.params import ModelParams

# Disparity = DISP_ALPHA · sigmoid + DISP_BETA, as SC-SfMLearner's DispResNet (depth ∈ [0.1, 100]).
DISP_ALPHA = 10.0
DISP_BETA = 0.01
# Monodepth2's PoseDecoder scales its raw output by 0.01 so initial poses are near identity.
POSE_SCALE = 0.01
NUM_DEPTH_SCALES = 4
# Height and width must be multiples of this so that scale s has exactly H/2^s × W/2^s pixels.
SIZE_MULTIPLE = 2 ** (NUM_DEPTH_SCALES - 1)

# (block type, blocks per stage) as in torchvision / He et al.
_RESNET_SPECS: dict[str, tuple[str, tuple[int, int, int, int]]] = {
    "resnet18": ("basic", (2, 2, 2, 2)),
    "resnet50": ("bottleneck", (3, 4, 6, 3)),
}


class BasicBlock(nn.Module):
    """torchvision ``BasicBlock`` (two 3×3 convs), same parameter names."""

    expansion = 1

    def __init__(self, in_ch: int, ch: int, stride: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_ch, ch, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(ch)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(ch, ch, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(ch)
        self.downsample = _downsample(in_ch, ch * self.expansion, stride)

    def forward(self, x: Tensor) -> Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        return self.relu(self.bn2(self.conv2(out)) + identity)


class Bottleneck(nn.Module):
    """torchvision ``Bottleneck`` (ResNet v1.5: stride on the 3×3 conv), same parameter names."""

    expansion = 4

    def __init__(self, in_ch: int, ch: int, stride: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_ch, ch, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(ch)
        self.conv2 = nn.Conv2d(ch, ch, 3, stride, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(ch)
        self.conv3 = nn.Conv2d(ch, ch * self.expansion, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(ch * self.expansion)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = _downsample(in_ch, ch * self.expansion, stride)

    def forward(self, x: Tensor) -> Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.relu(self.bn2(self.conv2(out)))
        return self.relu(self.bn3(self.conv3(out)) + identity)


def _downsample(in_ch: int, out_ch: int, stride: int) -> nn.Sequential | None:
    if stride == 1 and in_ch == out_ch:
        return None
    return nn.Sequential(nn.Conv2d(in_ch, out_ch, 1, stride, bias=False), nn.BatchNorm2d(out_ch))


class ResNetEncoder(nn.Module):
    """ResNet trunk with a single-channel ``conv1``, returning Monodepth2's 5 feature maps.

    Parameter names are torchvision's (``conv1``, ``bn1``, ``layer1.0.conv1`` …) without ``fc``.
    """

    def __init__(self, name: str) -> None:
        super().__init__()
        if name not in _RESNET_SPECS:
            raise ValueError(f"unknown encoder {name!r}; expected one of {sorted(_RESNET_SPECS)}")
        kind, blocks = _RESNET_SPECS[name]
        block: type[BasicBlock] | type[Bottleneck] = BasicBlock if kind == "basic" else Bottleneck
        self.conv1 = nn.Conv2d(1, 64, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        in_ch = 64
        stages = []
        for i, (ch, n) in enumerate(zip((64, 128, 256, 512), blocks, strict=True)):
            layers = []
            for j in range(n):
                layers.append(block(in_ch, ch, 2 if (i > 0 and j == 0) else 1))
                in_ch = ch * block.expansion
            stages.append(nn.Sequential(*layers))
        self.layer1, self.layer2, self.layer3, self.layer4 = stages
        self.num_ch_enc: tuple[int, ...] = (64, *(c * block.expansion for c in (64, 128, 256, 512)))
        # torchvision's initialization (He et al. fan-out for convs, BN γ=1, β=0).
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    def forward(self, img: Tensor) -> list[Tensor]:
        """``img [B, 1, H, W]`` → 5 maps at strides 2, 4, 8, 16, 32 (Monodepth2 order)."""
        f0 = self.relu(self.bn1(self.conv1(img)))
        f1 = self.layer1(self.maxpool(f0))
        f2 = self.layer2(f1)
        f3 = self.layer3(f2)
        return [f0, f1, f2, f3, self.layer4(f3)]


def load_imagenet_weights(encoder: ResNetEncoder, path: str | Path) -> None:
    """Initialize ``encoder`` from a local torchvision-format ImageNet state dict (``.pth``).

    ``conv1`` is converted from RGB to one channel by **summing** over the colour axis: a grey
    image fed as three identical, identically normalized channels gives exactly the response
    ``Σ_c w_c · x``, so the sum keeps conv1's activation scale — and with it the pretrained
    ``bn1`` running statistics — matched; the mean would shrink it 3×. ``fc.*`` is ignored and
    ``num_batches_tracked`` may be absent (torchvision's published files predate that buffer).

    Raises:
        ValueError: naming the file and the offending key when the file is missing, is not a
            state dict, or does not match this architecture.
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"model.pretrained_weights: {path}: file not found")
    try:
        loaded: Any = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises several types for a foreign file
        raise ValueError(f"{path}: not a torch state dict ({type(err).__name__}: {err})") from None
    if not isinstance(loaded, Mapping) or not all(isinstance(v, Tensor) for v in loaded.values()):
        raise ValueError(f"{path}: expected a flat state dict of tensors (torchvision format)")
    source = {k: v for k, v in loaded.items() if not k.startswith("fc.")}
    target = encoder.state_dict()
    if "conv1.weight" in source and source["conv1.weight"].dim() == 4:
        w = source["conv1.weight"]
        source["conv1.weight"] = w.sum(dim=1, keepdim=True) if w.shape[1] == 3 else w
    unexpected = sorted(set(source) - set(target))
    if unexpected:
        raise ValueError(
            f"{path}: unexpected key {unexpected[0]!r} for model.encoder (wrong architecture?)"
        )
    missing = [
        k for k in sorted(set(target) - set(source)) if not k.endswith("num_batches_tracked")
    ]
    if missing:
        raise ValueError(
            f"{path}: missing key {missing[0]!r} for model.encoder (wrong architecture?)"
        )
    for key in set(target) - set(source):  # only num_batches_tracked: keep the fresh buffer
        source[key] = target[key]
    for key, value in source.items():
        if value.shape != target[key].shape:
            raise ValueError(
                f"{path}: key {key!r} has shape {list(value.shape)}, "
                f"expected {list(target[key].shape)} (wrong model.encoder?)"
            )
    encoder.load_state_dict({k: v.to(target[k].dtype) for k, v in source.items()})


class Conv3x3(nn.Module):
    """Reflection-padded 3×3 convolution (Monodepth2 ``Conv3x3``)."""

    def __init__(self, in_ch: int, out_ch: int) -> None:
        super().__init__()
        self.pad = nn.ReflectionPad2d(1)
        self.conv = nn.Conv2d(in_ch, out_ch, 3)

    def forward(self, x: Tensor) -> Tensor:
        return self.conv(self.pad(x))


class ConvBlock(nn.Module):
    """Conv3x3 + ELU (Monodepth2 ``ConvBlock``)."""

    def __init__(self, in_ch: int, out_ch: int) -> None:
        super().__init__()
        self.conv = Conv3x3(in_ch, out_ch)
        self.nonlin = nn.ELU(inplace=True)

    def forward(self, x: Tensor) -> Tensor:
        return self.nonlin(self.conv(x))


class DepthDecoder(nn.Module):
    """Monodepth2 depth decoder: 5 up-stages with skips, disparity heads at 4 scales.

    Upsampling is nearest-neighbour to the size of the next skip (= Monodepth2's ×2 when the
    input is a multiple of 32; it also handles e.g. 80 px widths whose stride-32 map is rounded).
    """

    NUM_CH_DEC = (16, 32, 64, 128, 256)

    def __init__(self, num_ch_enc: Sequence[int]) -> None:
        super().__init__()
        dec = self.NUM_CH_DEC
        self.upconv0 = nn.ModuleList()
        self.upconv1 = nn.ModuleList()
        for i in range(5):  # index = decoder level (stride 2^i after its upsampling)
            self.upconv0.append(ConvBlock(num_ch_enc[-1] if i == 4 else dec[i + 1], dec[i]))
            self.upconv1.append(ConvBlock(dec[i] + (num_ch_enc[i - 1] if i > 0 else 0), dec[i]))
        self.dispconv = nn.ModuleList(Conv3x3(dec[s], 1) for s in range(NUM_DEPTH_SCALES))

    def forward(self, features: Sequence[Tensor]) -> list[Tensor]:
        """5 encoder maps → disparities ``[B, 1, H/2^s, W/2^s]``, s = 0..3 (0 = full res)."""
        x = features[-1]
        disps: dict[int, Tensor] = {}
        for i in range(4, -1, -1):
            x = self.upconv0[i](x)
            if i > 0:
                skip = features[i - 1]
                x = torch.cat([F.interpolate(x, size=skip.shape[-2:], mode="nearest"), skip], 1)
            else:
                x = F.interpolate(x, scale_factor=2.0, mode="nearest")
            x = self.upconv1[i](x)
            if i < NUM_DEPTH_SCALES:
                disps[i] = DISP_ALPHA * torch.sigmoid(self.dispconv[i](x)) + DISP_BETA
        return [disps[s] for s in range(NUM_DEPTH_SCALES)]


class PoseDecoder(nn.Module):
    """Monodepth2 pose decoder, shared-encoder variant (two frames' squeezed features stacked)."""

    def __init__(self, num_ch_enc: Sequence[int]) -> None:
        super().__init__()
        self.squeeze = nn.Conv2d(num_ch_enc[-1], 256, 1)
        self.pose0 = nn.Conv2d(2 * 256, 256, 3, 1, 1)
        self.pose1 = nn.Conv2d(256, 256, 3, 1, 1)
        self.pose2 = nn.Conv2d(256, 6, 1)

    def forward(self, deepest_tgt: Tensor, deepest_ref: Tensor) -> Tensor:
        """Stride-32 maps of tgt and ref → ``[B, 6]`` pose vector of ``ref_T_tgt``."""
        x = torch.cat([F.relu(self.squeeze(deepest_tgt)), F.relu(self.squeeze(deepest_ref))], 1)
        x = F.relu(self.pose1(F.relu(self.pose0(x))))
        return POSE_SCALE * self.pose2(x).mean(dim=(2, 3))


@dataclass
class GroupPrediction:
    """Network outputs for one target and its references (features computed once per frame).

    Attributes:
        tgt_disps: per scale ``[B, 1, H/2^s, W/2^s]``.
        ref_disps: per reference, per scale.
        poses: per reference ``[B, 6]`` pose vector of ``ref_T_tgt`` (= ``pose(tgt, ref)``).
        poses_inv: per reference ``[B, 6]`` of ``tgt_T_ref`` (= ``pose(ref, tgt)``), predicted
            separately as SC-SfMLearner's ``compute_pose_with_inv`` does.
    """

    tgt_disps: list[Tensor]
    ref_disps: list[list[Tensor]]
    poses: list[Tensor]
    poses_inv: list[Tensor]

    @property
    def tgt_depths(self) -> list[Tensor]:
        """Per scale depth ``1 / disparity``."""
        return [1.0 / d for d in self.tgt_disps]

    @property
    def ref_depths(self) -> list[list[Tensor]]:
        """Per reference, per scale depth ``1 / disparity``."""
        return [[1.0 / d for d in disps] for disps in self.ref_disps]


class DepthPoseNet(nn.Module):
    """Shared encoder with depth and pose heads; depth and pose are plain methods.

    Args:
        params: ``model`` section of params.yaml.
        load_pretrained: read ``params.pretrained_weights`` (if set). Pass ``False`` when the
            weights come from a checkpoint next, so the ImageNet file need not exist then.
    """

    def __init__(self, params: ModelParams, *, load_pretrained: bool = True) -> None:
        super().__init__()
        self.encoder = ResNetEncoder(params.encoder)
        if load_pretrained and params.pretrained_weights is not None:
            load_imagenet_weights(self.encoder, params.pretrained_weights)
        self.depth_decoder = DepthDecoder(self.encoder.num_ch_enc)
        self.pose_decoder = PoseDecoder(self.encoder.num_ch_enc)

    def encode(self, img: Tensor) -> list[Tensor]:
        """``img [B, 1, H, W]`` (H, W multiples of 8) → 5 maps at strides 2, 4, 8, 16, 32."""
        if img.dim() != 4 or img.shape[1] != 1:
            raise ValueError(f"img: expected shape [B, 1, H, W], got {list(img.shape)}")
        if img.shape[2] % SIZE_MULTIPLE or img.shape[3] % SIZE_MULTIPLE:
            raise ValueError(
                f"img: height and width must be multiples of {SIZE_MULTIPLE}, got {list(img.shape)}"
            )
        return self.encoder(img)

    def depth(self, features: Sequence[Tensor]) -> list[Tensor]:
        """5 maps from :meth:`encode` → disparities ``[B, 1, H/2^s, W/2^s]``, s = 0..3."""
        if len(features) != 5:
            raise ValueError(f"features: expected the 5 maps of encode(), got {len(features)}")
        return self.depth_decoder(features)

    def pose(self, features_tgt: Sequence[Tensor], features_ref: Sequence[Tensor]) -> Tensor:
        """Features of tgt and ref → ``[B, 6]`` pose vector of ``ref_T_tgt``."""
        if len(features_tgt) != 5 or len(features_ref) != 5:
            raise ValueError("features_tgt, features_ref: expected the 5 maps of encode()")
        if features_tgt[-1].shape != features_ref[-1].shape:
            raise ValueError(
                f"features_tgt and features_ref differ in shape: "
                f"{list(features_tgt[-1].shape)} vs {list(features_ref[-1].shape)}"
            )
        return self.pose_decoder(features_tgt[-1], features_ref[-1])

    def forward(self, img: Tensor) -> list[Tensor]:
        """``img [B, 1, H, W]`` → disparities at all 4 scales (same type in train and eval)."""
        return self.depth(self.encode(img))

    def predict_group(self, tgt_img: Tensor, ref_imgs: Sequence[Tensor]) -> GroupPrediction:
        """Depth of every frame and poses in both directions, encoding each frame once.

        Args:
            tgt_img: ``[B, 1, H, W]`` network input of the target frame.
            ref_imgs: references, each ``[B, 1, H, W]``.
        """
        tgt_feats = self.encode(tgt_img)
        ref_feats = [self.encode(r) for r in ref_imgs]
        return GroupPrediction(
            tgt_disps=self.depth(tgt_feats),
            ref_disps=[self.depth(f) for f in ref_feats],
            poses=[self.pose(tgt_feats, f) for f in ref_feats],
            poses_inv=[self.pose(f, tgt_feats) for f in ref_feats],
        )
