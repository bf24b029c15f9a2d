"""Depth and pose networks (paper Sec. V-A) and the pose-network variants (``model.pose_net``).

A ResNet18 (or ResNet50) encoder modified for one input channel feeds Monodepth2's depth decoder.
The pose network is selected by ``model.pose_net`` (:data:`POSE_NETS`):

- ``squeeze_each``: the shared encoder's deepest map of each frame is squeezed 512→256 by the
  same 1×1 conv, the two are concatenated (512 channels) and Monodepth2's pose convs follow.
- ``concat_squeeze``: the paper's shared-encoder design as the official ThermalMonoDepth code
  builds it (``DispPoseResNet``): both frames' deepest maps are concatenated (1024 channels) and
  squeezed once, 1024→256.
- ``separate_encoder``: early fusion (SC-SfMLearner / ThermalMonoDepth ``PoseResNet``): a pose
  network of its own, a ResNet whose ``conv1`` takes the two frames stacked as 2 channels,
  followed by Monodepth2's pose decoder. The depth encoder gets no gradient from the pose.

``model.pose_inputs`` says which frame orders the pose network is asked about in training
(:meth:`DepthPoseNet.predict_group`): ``both_orders`` predicts ``pose(tgt, ref)`` and
``pose(ref, tgt)`` separately (upstream's ``compute_pose_with_inv``), so the network itself must
tell from the images which frame came first; ``time_ordered`` asks once per pair with the earlier
frame first, the order the pose evaluation uses (frame i, then i+1), and takes the other direction
as the exact inverse (:func:`thermodepth.geometry.invert_pose_vec`). Why it exists: docs/training.md
("Time order").

:class:`DepthPoseNet` owns the networks and exposes depth and pose as plain methods, so a
training step computes each frame's depth-encoder features once and reuses them for depth and
(shared-encoder heads) pose (:meth:`DepthPoseNet.predict_group`). Upstream ran the shared encoder
11 times per 3-frame group; reusing the features is the same math (same outputs and gradients)
and about twice as fast. Only the batch-norm running statistics differ (3 updates per step
instead of 11); ``model.encoder_bn_updates: upstream`` applies the 8 missing updates to
reproduce upstream's statistics (:func:`replay_upstream_bn_updates`).

The ResNet is written here because torchvision does not install beside the CPU torch wheel; its
parameter names match torchvision's so a local torchvision-format ImageNet state dict loads
directly (:func:`load_imagenet_weights`). Nothing is ever downloaded.

Example:
    >>> import torch
    >>> from thermodepth.geometry import invert_pose_vec
    >>> from thermodepth.params import ModelParams
    >>> p = ModelParams("resnet18", pretrained_weights=None, input_units="counts14",
    ...                 input_normalization="fixed", input_mean=0.45, input_std=0.225,
    ...                 pose_net="concat_squeeze", pose_scale=0.01, pose_inputs="both_orders",
    ...                 pose_prior="none", encoder_bn_updates="once", pose_input_scale=1,
    ...                 alignment_levels=3)
    >>> net = DepthPoseNet(p).eval()
    >>> img = torch.zeros(2, 1, 64, 80)
    >>> feats = net.encode(img)
    >>> [tuple(d.shape) for d in net.depth(feats)]
    [(2, 1, 64, 80), (2, 1, 32, 40), (2, 1, 16, 20), (2, 1, 8, 10)]
    >>> tuple(net.pose(img, img, feats, feats).shape)
    (2, 6)
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from thermodepth.geometry import inverse_warp, invert_pose_vec, mat2pose_vec, pose_vec2mat
from thermodepth.params import ModelParams
from thermodepth.rotation_alignment import estimate_rotation
from thermodepth.shapes import check_shape

# Disparity = DISP_ALPHA · sigmoid + DISP_BETA, as SC-SfMLearner's DispResNet (depth ∈ [0.1, 100]).
DISP_ALPHA = 10.0
DISP_BETA = 0.01
# model.pose_net values; see the module docstring. The first two share the depth encoder.
POSE_NETS: tuple[str, ...] = ("squeeze_each", "concat_squeeze", "separate_encoder")
# model.pose_inputs values; see the module docstring.
POSE_INPUTS: tuple[str, ...] = ("both_orders", "time_ordered")
POSE_PRIORS: tuple[str, ...] = (
    "none",
    "rotation_alignment",
    "rotation_from_alignment",
    "derotated_pair",
)
# Monodepth2's pose decoder width (channels after the squeeze and in the pose convs).
POSE_DECODER_CH = 256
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
    """ResNet trunk with an ``in_channels``-channel ``conv1``, returning Monodepth2's 5 maps.

    ``in_channels`` is 1 for the depth encoder (one thermal frame) and 2 for the early-fusion
    pose encoder (two frames stacked, Monodepth2's ``ResNetMultiImageInput``).
    Parameter names are torchvision's (``conv1``, ``bn1``, ``layer1.0.conv1`` …) without ``fc``.
    """

    def __init__(self, name: str, in_channels: int = 1) -> None:
        super().__init__()
        if name not in _RESNET_SPECS:
            raise ValueError(f"unknown encoder {name!r}; expected one of {sorted(_RESNET_SPECS)}")
        kind, blocks = _RESNET_SPECS[name]
        block: type[BasicBlock] | type[Bottleneck] = BasicBlock if kind == "basic" else Bottleneck
        self.in_channels = in_channels
        self.conv1 = nn.Conv2d(in_channels, 64, 7, 2, 3, bias=False)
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
        """``img [B, C, H, W]`` → 5 maps at strides 2, 4, 8, 16, 32 (Monodepth2 order)."""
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
    ``bn1`` running statistics — matched; the mean would shrink it 3×. For an encoder of ``n``
    stacked frames (the early-fusion pose encoder, ``n = 2``) that one-channel kernel is
    repeated per frame and divided by ``n``, as Monodepth2 does, so ``n`` identical frames give
    the same response again. (Upstream's 1-channel conversion takes the RGB *mean*, then the
    same ``/ n``.) ``fc.*`` is ignored and ``num_batches_tracked`` may be absent (torchvision's
    published files predate that buffer).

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
        if w.shape[1] == 3:
            n = encoder.in_channels
            source["conv1.weight"] = w.sum(dim=1, keepdim=True).repeat(1, n, 1, 1) / n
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
    """Monodepth2 pose decoder: a shared 1×1 squeeze, two 3×3 convs, a 1×1 conv to 6 values.

    Args:
        squeeze_in: channels of each input map (512: one frame's deepest ResNet18 map;
            1024: two frames' maps concatenated).
        num_inputs: maps squeezed separately and concatenated after the squeeze (Monodepth2's
            ``num_input_features``): 2 for ``squeeze_each``, 1 otherwise.
        scale: the raw output is multiplied by it (``model.pose_scale``; Monodepth2's 0.01 keeps
            the initial poses near identity).
    """

    def __init__(self, squeeze_in: int, num_inputs: int, scale: float) -> None:
        super().__init__()
        ch = POSE_DECODER_CH
        self.num_inputs = num_inputs
        self.scale = scale
        self.squeeze = nn.Conv2d(squeeze_in, ch, 1)
        self.pose0 = nn.Conv2d(num_inputs * ch, ch, 3, 1, 1)
        self.pose1 = nn.Conv2d(ch, ch, 3, 1, 1)
        self.pose2 = nn.Conv2d(ch, 6, 1)

    def forward(self, maps: Sequence[Tensor]) -> Tensor:
        """``num_inputs`` maps ``[B, squeeze_in, h, w]`` → ``[B, 6]`` (spatial mean of pose2)."""
        if len(maps) != self.num_inputs:
            raise ValueError(f"PoseDecoder: expected {self.num_inputs} maps, got {len(maps)}")
        x = torch.cat([F.relu(self.squeeze(m)) for m in maps], 1)
        x = F.relu(self.pose1(F.relu(self.pose0(x))))
        return self.scale * self.pose2(x).mean(dim=(2, 3))


@dataclass(frozen=True)
class PoseFrames:
    """A group's frames at the pose network's resolution (``model.pose_input_scale`` > 1).

    Attributes:
        tgt: ``[B, 1, s·H, s·W]`` network input of the target.
        refs: the references, each ``[B, 1, s·H, s·W]``, in the order of ``ref_imgs``.
        K: ``[B, 3, 3]`` intrinsics at ``s·H × s·W``.
    """

    tgt: Tensor
    refs: Sequence[Tensor]
    K: Tensor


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


def _check_frame(name: str, img: Tensor) -> None:
    if img.dim() != 4 or img.shape[1] != 1:
        raise ValueError(f"{name}: expected shape [B, 1, H, W], got {list(img.shape)}")
    if img.shape[2] % SIZE_MULTIPLE or img.shape[3] % SIZE_MULTIPLE:
        raise ValueError(
            f"{name}: height and width must be multiples of {SIZE_MULTIPLE}, got {list(img.shape)}"
        )


class DepthPoseNet(nn.Module):
    """Depth encoder and decoder plus the pose network of ``params.pose_net``.

    Modules (state-dict prefixes): ``encoder`` (depth encoder, shared with the pose head unless
    ``pose_net`` is ``separate_encoder``), ``depth_decoder``, ``pose_decoder`` and, for
    ``separate_encoder`` only, ``pose_encoder`` (2-channel input). ``squeeze_each`` has the
    parameter names of the networks trained before the switch existed.

    Args:
        params: ``model`` section of params.yaml.
        load_pretrained: read ``params.pretrained_weights`` (if set) into the depth encoder and
            the pose encoder. Pass ``False`` when the weights come from a checkpoint next, so
            the ImageNet file need not exist then.
    """

    def __init__(self, params: ModelParams, *, load_pretrained: bool = True) -> None:
        super().__init__()
        if params.pose_net not in POSE_NETS:
            raise ValueError(f"unknown pose_net {params.pose_net!r}; expected one of {POSE_NETS}")
        if params.pose_inputs not in POSE_INPUTS:
            raise ValueError(
                f"unknown pose_inputs {params.pose_inputs!r}; expected one of {POSE_INPUTS}"
            )
        if params.pose_prior not in POSE_PRIORS:
            raise ValueError(
                f"unknown pose_prior {params.pose_prior!r}; expected one of {POSE_PRIORS}"
            )
        if params.pose_input_scale != 1 and params.pose_net != "separate_encoder":
            raise ValueError(
                f"model.pose_input_scale {params.pose_input_scale} needs model.pose_net "
                "separate_encoder (the shared encoder sees the depth network's resolution)"
            )
        if params.pose_prior == "derotated_pair" and params.pose_net != "separate_encoder":
            raise ValueError(
                "model.pose_prior derotated_pair needs model.pose_net separate_encoder (the "
                "derotated reference is a new image: the shared encoder's features of the frame "
                "do not describe it)"
            )
        self.pose_net = params.pose_net
        self.pose_inputs = params.pose_inputs
        self.pose_input_scale = params.pose_input_scale
        self.pose_prior = params.pose_prior
        self.alignment_levels = params.alignment_levels
        self.encoder_bn_updates = params.encoder_bn_updates
        self.encoder = ResNetEncoder(params.encoder)
        self.depth_decoder = DepthDecoder(self.encoder.num_ch_enc)
        deepest = self.encoder.num_ch_enc[-1]
        self.pose_encoder: ResNetEncoder | None = None
        if self.pose_net == "squeeze_each":
            self.pose_decoder = PoseDecoder(deepest, 2, params.pose_scale)
        elif self.pose_net == "concat_squeeze":
            self.pose_decoder = PoseDecoder(2 * deepest, 1, params.pose_scale)
        else:  # separate_encoder
            self.pose_encoder = ResNetEncoder(params.encoder, in_channels=2)
            self.pose_decoder = PoseDecoder(deepest, 1, params.pose_scale)
        if load_pretrained and params.pretrained_weights is not None:
            load_imagenet_weights(self.encoder, params.pretrained_weights)
            if self.pose_encoder is not None:
                load_imagenet_weights(self.pose_encoder, params.pretrained_weights)

    @property
    def shares_encoder(self) -> bool:
        """Whether the pose head reads the depth encoder's features (not ``separate_encoder``)."""
        return self.pose_encoder is None

    def pose_parameters(self) -> list[nn.Parameter]:
        """Parameters used only by the pose (decoder, and the pose encoder when separate)."""
        modules: list[nn.Module] = [self.pose_decoder]
        if self.pose_encoder is not None:
            modules.append(self.pose_encoder)
        return [p for m in modules for p in m.parameters()]

    def encode(self, img: Tensor) -> list[Tensor]:
        """``img [B, 1, H, W]`` (H, W multiples of 8) → 5 maps at strides 2, 4, 8, 16, 32."""
        _check_frame("img", img)
        return self.encoder(img)

    def depth(self, features: Sequence[Tensor]) -> list[Tensor]:
        """5 maps from :meth:`encode` → disparities ``[B, 1, H/2^s, W/2^s]``, s = 0..3."""
        if len(features) != 5:
            raise ValueError(f"features: expected the 5 maps of encode(), got {len(features)}")
        return self.depth_decoder(features)

    def pose(
        self,
        tgt_img: Tensor,
        ref_img: Tensor,
        features_tgt: Sequence[Tensor] | None = None,
        features_ref: Sequence[Tensor] | None = None,
        K: Tensor | None = None,
    ) -> Tensor:
        """Pose vector ``[B, 6]`` of ``ref_T_tgt`` from frames ``[B, 1, H, W]``.

        ``pose(a, b)`` and ``pose(b, a)`` are separate predictions (the inputs are stacked in
        order), as SC-SfMLearner's ``compute_pose_with_inv`` uses them.

        Args:
            tgt_img, ref_img: network inputs of the two frames.
            features_tgt, features_ref: their :meth:`encode` maps when already computed; the
                shared-encoder heads reuse them instead of encoding again (same result), the
                separate pose encoder never reads them.
            K: ``[B, 3, 3]`` intrinsics of the frames; required with a ``model.pose_prior``
                other than ``none``, which estimates the pair's ``ref_R_tgt`` by image
                alignment (no gradient): ``rotation_alignment`` composes the network's pose
                after it, ``ref_T_tgt = net_T @ [ref_R_tgt | 0]`` (the network predicts the
                translation and a residual rotation); ``rotation_from_alignment`` takes the
                rotation from it alone, ``ref_T_tgt = [ref_R_tgt | net_t]`` (the network's
                rotation outputs are unused); ``derotated_pair`` also takes the rotation from
                it alone, but the network sees ``ref`` warped by the rotation homography onto
                the target's orientation (the pair then differs by the translation's parallax
                only) and predicts that camera's translation ``t′``:
                ``ref_T_tgt = [ref_R_tgt | 0] @ [I | t′]`` (Bian et al. 2020's weak
                rectification, applied to the pose network's input only).
        """
        if self.pose_prior == "none":
            return self._network_pose(tgt_img, ref_img, features_tgt, features_ref)
        if K is None:
            raise ValueError(f"pose: model.pose_prior {self.pose_prior} needs the intrinsics K")
        check_shape("K", K, (tgt_img.shape[0], 3, 3))
        rot = estimate_rotation(
            tgt_img.detach(), ref_img.detach(), K.detach(), levels=self.alignment_levels
        )
        prior = torch.zeros(rot.shape[0], 4, 4, dtype=tgt_img.dtype, device=tgt_img.device)
        prior[:, :3, :3] = rot.to(tgt_img.dtype)
        prior[:, 3, 3] = 1.0
        if self.pose_prior == "derotated_pair":
            with torch.no_grad():  # ref(K R K⁻¹ p): what a camera at tgt's orientation sees
                ones = torch.ones_like(tgt_img)
                derotated, _ = inverse_warp(ref_img.detach(), ones, prior, K.detach(), "zeros")
            vec = _translation_only(self._network_pose(tgt_img, derotated, None, None))
            return mat2pose_vec(prior @ pose_vec2mat(vec))
        vec = self._network_pose(tgt_img, ref_img, features_tgt, features_ref)
        if self.pose_prior == "rotation_from_alignment":
            vec = _translation_only(vec)
        return mat2pose_vec(pose_vec2mat(vec) @ prior.to(vec.dtype))

    def _network_pose(
        self,
        tgt_img: Tensor,
        ref_img: Tensor,
        features_tgt: Sequence[Tensor] | None,
        features_ref: Sequence[Tensor] | None,
    ) -> Tensor:
        """The pose network's own ``[B, 6]`` (see :meth:`pose`)."""
        _check_frame("tgt_img", tgt_img)
        _check_frame("ref_img", ref_img)
        if tgt_img.shape != ref_img.shape:
            raise ValueError(
                f"tgt_img and ref_img differ in shape: {list(tgt_img.shape)} vs "
                f"{list(ref_img.shape)}"
            )
        if self.pose_encoder is not None:  # early fusion: both frames enter conv1 together
            return self.pose_decoder([self.pose_encoder(torch.cat([tgt_img, ref_img], 1))[-1]])
        feats = [
            self.encoder(img) if f is None else f
            for img, f in ((tgt_img, features_tgt), (ref_img, features_ref))
        ]
        if any(len(f) != 5 for f in feats):
            raise ValueError("features_tgt, features_ref: expected the 5 maps of encode()")
        deepest_tgt, deepest_ref = feats[0][-1], feats[1][-1]
        if deepest_tgt.shape != deepest_ref.shape:
            raise ValueError(
                f"features_tgt and features_ref differ in shape: "
                f"{list(deepest_tgt.shape)} vs {list(deepest_ref.shape)}"
            )
        if self.pose_net == "squeeze_each":
            return self.pose_decoder([deepest_tgt, deepest_ref])
        return self.pose_decoder([torch.cat([deepest_tgt, deepest_ref], 1)])  # concat_squeeze

    def forward(self, img: Tensor) -> list[Tensor]:
        """``img [B, 1, H, W]`` → disparities at all 4 scales (same type in train and eval)."""
        return self.depth(self.encode(img))

    def predict_group(
        self,
        tgt_img: Tensor,
        ref_imgs: Sequence[Tensor],
        K: Tensor | None = None,
        pose_frames: PoseFrames | None = None,
    ) -> GroupPrediction:
        """Depth of every frame and poses in both directions, encoding each frame once.

        The depth encoder runs once per frame (tgt, then the references in order); its features
        feed the depth decoder and the shared-encoder pose heads. ``separate_encoder`` runs its
        own encoder once per ordered pair (4 times for 2 references, as SC-SfMLearner).
        With ``encoder_bn_updates: upstream`` (training mode, shared-encoder heads only), the
        batch statistics of those 3 passes are recorded and blended into the running statistics
        8 more times in the order of upstream's pose calls, so they end as after upstream's 11
        encoder passes (:func:`replay_upstream_bn_updates`); outputs and gradients are the same.

        ``model.pose_inputs: time_ordered`` asks the pose network once per reference, earlier
        frame first, and inverts that pose for the other direction (2 pose calls instead of 4).

        Args:
            tgt_img: ``[B, 1, H, W]`` network input of the target frame.
            ref_imgs: references, each ``[B, 1, H, W]``, in time order with the target in the
                middle (the dataset's group order): the first ``len(ref_imgs) // 2`` precede
                the target in time, the others follow it.
            K: ``[B, 3, 3]`` intrinsics (needed by any ``model.pose_prior`` but ``none``).
            pose_frames: the same frames at the pose network's resolution
                (``model.pose_input_scale`` > 1), with their intrinsics; required then.
        """
        if (pose_frames is None) != (self.pose_input_scale == 1):
            raise ValueError(
                f"predict_group: model.pose_input_scale {self.pose_input_scale} "
                + ("needs pose_frames" if pose_frames is None else "takes no pose_frames")
            )
        if pose_frames is None:
            pose_tgt, pose_refs, pose_K = tgt_img, list(ref_imgs), K
        else:
            pose_tgt, pose_refs, pose_K = pose_frames.tgt, list(pose_frames.refs), pose_frames.K
            if len(pose_refs) != len(ref_imgs):
                raise ValueError("predict_group: pose_frames.refs and ref_imgs differ in number")
        replay = self.training and self.shares_encoder and self.encoder_bn_updates == "upstream"
        with record_bn_batch_stats(self.encoder) if replay else nullcontext() as stats:
            tgt_feats = self.encode(tgt_img)
            refs = [(r, self.encode(r)) for r in ref_imgs]
        if stats is not None:
            replay_upstream_bn_updates(stats, len(ref_imgs))
        # The pose network's frames (the same as the depth network's at pose_input_scale 1).
        prs = [(p, f) for p, (_, f) in zip(pose_refs, refs, strict=True)]
        if self.pose_inputs == "both_orders":
            poses = [self.pose(pose_tgt, r, tgt_feats, f, pose_K) for r, f in prs]
            poses_inv = [self.pose(r, pose_tgt, f, tgt_feats, pose_K) for r, f in prs]
        else:  # time_ordered
            poses, poses_inv = [], []
            for k, (r, f) in enumerate(prs):
                if k < len(prs) // 2:  # ref before tgt: predict tgt_T_ref
                    inv = self.pose(r, pose_tgt, f, tgt_feats, pose_K)
                    fwd = invert_pose_vec(inv)
                else:  # ref after tgt: predict ref_T_tgt
                    fwd = self.pose(pose_tgt, r, tgt_feats, f, pose_K)
                    inv = invert_pose_vec(fwd)
                poses.append(fwd)
                poses_inv.append(inv)
        return GroupPrediction(
            tgt_disps=self.depth(tgt_feats),
            ref_disps=[self.depth(f) for _, f in refs],
            poses=poses,
            poses_inv=poses_inv,
        )


def _translation_only(vec: Tensor) -> Tensor:
    """``[B, 6]`` pose vectors with the rotation part zeroed (the prior supplies it)."""
    return torch.cat([vec[:, :3], torch.zeros_like(vec[:, 3:])], dim=1)


# SyncBatchNorm: the model's batch norms in data-parallel training with train.distributed
# batch_norm sync (thermodepth.training.distributed); the replay treats both alike.
BatchNormLayer = nn.BatchNorm2d | nn.SyncBatchNorm
BatchStats = dict[BatchNormLayer, list[tuple[Tensor, Tensor]]]


def _blend_factor(bn: BatchNormLayer, count: Tensor) -> float:
    """Weight of a batch in a running-statistics update (``count`` batches seen, this one
    included): ``momentum``, or PyTorch's cumulative average ``1 / count`` when it is None."""
    return bn.momentum if bn.momentum is not None else 1.0 / float(count)


@contextmanager
def record_bn_batch_stats(module: nn.Module) -> Iterator[BatchStats]:
    """Record, per training-mode ``BatchNorm2d`` call inside ``module``, the batch mean and
    variance (``[C]`` each) that the call blended into the running statistics.

    They are read off the buffers' change, ``s = (r_after − (1 − f) · r_before) / f``
    (:func:`_blend_factor`), so they are the kernel's own values (unbiased variance
    included) at the cost of copying ``2 · C`` numbers per call; recomputing them from the
    activations cost a third of the three encoder passes. Hooks are removed on exit.
    """
    stats: BatchStats = {}
    before: dict[BatchNormLayer, tuple[Tensor, Tensor]] = {}

    def pre(bn: BatchNormLayer, args: tuple[Tensor, ...]) -> None:
        if bn.training and bn.running_mean is not None and bn.running_var is not None:
            before[bn] = (bn.running_mean.clone(), bn.running_var.clone())

    def post(bn: BatchNormLayer, args: tuple[Tensor, ...], out: Tensor) -> None:
        if bn not in before:
            return
        mean0, var0 = before.pop(bn)
        assert bn.running_mean is not None and bn.running_var is not None
        assert bn.num_batches_tracked is not None
        f = _blend_factor(bn, bn.num_batches_tracked)
        with torch.no_grad():
            mean = (bn.running_mean - (1.0 - f) * mean0) / f
            var = (bn.running_var - (1.0 - f) * var0) / f
        stats.setdefault(bn, []).append((mean, var))

    handles = []
    for bn in (m for m in module.modules() if isinstance(m, nn.BatchNorm2d | nn.SyncBatchNorm)):
        handles += [bn.register_forward_pre_hook(pre), bn.register_forward_hook(post)]
    try:
        yield stats
    finally:
        for h in handles:
            h.remove()


@torch.no_grad()
def replay_upstream_bn_updates(stats: BatchStats, num_refs: int) -> None:
    """Advance running statistics as upstream's 8 extra encoder passes per step would.

    ``stats`` holds each BN's batch statistics of our passes, in order tgt, ref_1 … ref_n
    (:func:`record_bn_batch_stats` around :meth:`DepthPoseNet.predict_group`'s encoding).
    Upstream's step encodes tgt, ref_1 … ref_n for depth (= our passes), then for each
    reference ``pose_net(tgt, ref)`` and ``pose_net(ref, tgt)``, each encoding its first input,
    then its second: tgt, ref, ref, tgt. In training mode batch norm normalizes with the batch's
    own statistics, so those passes change no output and no gradient; they only blend the same
    per-frame batch statistics into the running statistics again, which is what this does
    (``running ← (1 − momentum) · running + momentum · batch``, without running the encoder).
    Equal to upstream's running statistics up to float rounding (tests/test_models.py).
    """
    order = [i for j in range(1, num_refs + 1) for i in (0, j, j, 0)]
    for bn, per_pass in stats.items():
        if len(per_pass) != num_refs + 1:
            raise ValueError(f"expected {num_refs + 1} recorded passes, got {len(per_pass)}")
        running_mean, running_var = bn.running_mean, bn.running_var
        count = bn.num_batches_tracked
        assert running_mean is not None and running_var is not None and count is not None
        for i in order:
            mean, var = per_pass[i]
            count = count + 1
            f = _blend_factor(bn, count)
            running_mean = (1.0 - f) * running_mean + f * mean
            running_var = (1.0 - f) * running_var + f * var
        # New tensors, not in-place updates: this step's batch-norm backward has saved the
        # buffers (unused in training mode, but their version counters are checked).
        bn.running_mean, bn.running_var, bn.num_batches_tracked = running_mean, running_var, count
