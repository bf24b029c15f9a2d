"""Tests for thermodepth.models: shapes, output ranges, feature reuse, ImageNet conversion,
the pose-network switches (pose_net, pose_scale, encoder_bn_updates) and train.pose_lr_scale."""

from __future__ import annotations

import copy
import dataclasses
from pathlib import Path, PurePosixPath
from typing import Any

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch import nn

from thermodepth.geometry import pose_vec2mat
from thermodepth.models import (
    DISP_ALPHA,
    DISP_BETA,
    POSE_NETS,
    DepthPoseNet,
    PoseFrames,
    ResNetEncoder,
    load_imagenet_weights,
)
from thermodepth.params import ModelParams, Params, load_params

ROOT = Path(__file__).resolve().parents[1]
SHARED = ("squeeze_each", "concat_squeeze")


def model_params(
    encoder: str = "resnet18",
    weights: str | None = None,
    pose_net: str = "squeeze_each",
    pose_scale: float = 0.01,
    encoder_bn_updates: str = "once",
    pose_inputs: str = "both_orders",
) -> ModelParams:
    return ModelParams(
        encoder=encoder,  # type: ignore[arg-type]
        pretrained_weights=weights,
        input_units="counts14",
        input_normalization="fixed",
        input_mean=0.45,
        input_std=0.225,
        pose_net=pose_net,  # type: ignore[arg-type]
        pose_scale=pose_scale,
        pose_inputs=pose_inputs,  # type: ignore[arg-type]
        pose_prior="none",
        encoder_bn_updates=encoder_bn_updates,  # type: ignore[arg-type]
        pose_input_scale=1,
        alignment_levels=3,
    )


@pytest.fixture(autouse=True)
def _seed() -> None:
    torch.manual_seed(0)
    torch.set_num_threads(1)


@pytest.fixture(scope="module")
def net18() -> DepthPoseNet:
    torch.manual_seed(0)
    return DepthPoseNet(model_params())


@pytest.mark.parametrize(("h", "w", "batch"), [(64, 80, 2), (128, 160, 1), (256, 320, 1)])
@torch.no_grad()
@pytest.mark.slow
def test_encoder_decoder_shapes_single_channel(
    net18: DepthPoseNet, h: int, w: int, batch: int
) -> None:
    net18.eval()
    img = torch.randn(batch, 1, h, w)
    feats = net18.encode(img)
    assert [f.shape[1] for f in feats] == [64, 64, 128, 256, 512]
    for f, stride in zip(feats, (2, 4, 8, 16, 32), strict=True):
        assert f.shape[2:] == (-(-h // stride), -(-w // stride))
    disps = net18.depth(feats)
    assert [tuple(d.shape) for d in disps] == [(batch, 1, h >> s, w >> s) for s in range(4)]
    for d in disps:
        assert float(d.min()) > DISP_BETA and float(d.max()) < DISP_ALPHA + DISP_BETA
    assert net18.pose(img, img, feats, feats).shape == (batch, 6)


@torch.no_grad()
@pytest.mark.slow
def test_resnet50_channels_and_forward_type_in_train_and_eval() -> None:
    net = DepthPoseNet(model_params("resnet50"))
    img = torch.randn(2, 1, 64, 64)
    assert [f.shape[1] for f in net.encode(img)] == [64, 256, 512, 1024, 2048]
    for mode in (net.train, net.eval):
        mode()
        out = net(img)
        assert isinstance(out, list) and len(out) == 4 and out[0].shape == (2, 1, 64, 64)


def test_input_checks(net18: DepthPoseNet) -> None:
    with pytest.raises(ValueError, match=r"\[B, 1, H, W\]"):
        net18.encode(torch.zeros(1, 3, 64, 64))
    with pytest.raises(ValueError, match="multiples of 8"):
        net18.encode(torch.zeros(1, 1, 60, 64))
    feats = net18.encode(torch.zeros(1, 1, 64, 64))
    with pytest.raises(ValueError, match="5 maps"):
        net18.depth(feats[:4])


def _upstream_group(net: DepthPoseNet, tgt: torch.Tensor, refs: list[torch.Tensor]):
    """SC-SfMLearner's train step: disp_net per frame, pose_net(a, b) encodes both frames."""
    tgt_disps = net(tgt)
    ref_disps = [net(r) for r in refs]
    poses = [net.pose(tgt, r) for r in refs]  # no features given: pose() encodes both frames
    poses_inv = [net.pose(r, tgt) for r in refs]
    return tgt_disps, ref_disps, poses, poses_inv


def _scalar(tgt_disps, ref_disps, poses, poses_inv) -> torch.Tensor:
    # weights make every output (every scale, every pose entry) matter for the gradients
    out = sum((d * (s + 1)).mean() for s, d in enumerate(tgt_disps))
    out = out + sum(d.pow(2).mean() for ds in ref_disps for d in ds)
    out = out + sum((p * torch.arange(1, 7)).sum() for p in poses)
    return out + sum((pose_vec2mat(p) ** 2).sum() for p in poses_inv)


@pytest.mark.parametrize("pose_net", POSE_NETS)
@pytest.mark.slow
def test_feature_reuse_equals_recomputation_outputs_and_gradients(pose_net: str) -> None:
    # float64 so that the only difference left, the summation order of gradient contributions
    # from 3 vs 11 encoder graph copies, is far below the tolerance
    net = DepthPoseNet(model_params(pose_net=pose_net)).double().train()  # batch-norm: train
    frames = [torch.randn(2, 1, 64, 80, dtype=torch.float64) for _ in range(3)]
    tgt, refs = frames[1], [frames[0], frames[2]]

    pred = net.predict_group(tgt, refs)
    ours = (pred.tgt_disps, pred.ref_disps, pred.poses, pred.poses_inv)
    net.zero_grad()
    _scalar(*ours).backward()
    grads_ours = {n: p.grad.clone() for n, p in net.named_parameters()}

    theirs = _upstream_group(net, tgt, refs)
    net.zero_grad()
    _scalar(*theirs).backward()

    for a, b in zip(ours[0], theirs[0], strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    for a_list, b_list in zip(ours[1], theirs[1], strict=True):
        for a, b in zip(a_list, b_list, strict=True):
            torch.testing.assert_close(a, b, rtol=0, atol=0)
    for a, b in zip(ours[2] + ours[3], theirs[2] + theirs[3], strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    for name, p in net.named_parameters():
        assert p.grad is not None
        torch.testing.assert_close(grads_ours[name], p.grad, rtol=1e-9, atol=1e-12)
    assert any(float(g.abs().sum()) > 0 for n, g in grads_ours.items() if n.startswith("encoder."))
    torch.testing.assert_close(pred.tgt_depths[0], 1.0 / pred.tgt_disps[0])


def _fake_imagenet(tmp_path: Path, encoder: str = "resnet18") -> tuple[Path, dict]:
    """A torchvision-format state dict: RGB conv1, fc.*, no num_batches_tracked."""
    state = {
        k: torch.randn_like(v.float()) if v.is_floating_point() else v
        for k, v in ResNetEncoder(encoder).state_dict().items()
        if not k.endswith("num_batches_tracked")
    }
    state["conv1.weight"] = torch.randn(64, 3, 7, 7)
    state["fc.weight"], state["fc.bias"] = torch.randn(1000, 512), torch.randn(1000)
    path = tmp_path / f"{encoder}-imagenet.pth"
    torch.save(state, path)
    return path, state


@pytest.mark.slow
def test_imagenet_conversion_sums_rgb_conv1(tmp_path: Path) -> None:
    path, state = _fake_imagenet(tmp_path)
    net = DepthPoseNet(model_params(weights=str(path)))
    enc = net.encoder.state_dict()
    torch.testing.assert_close(enc["layer3.1.bn2.running_var"], state["layer3.1.bn2.running_var"])
    torch.testing.assert_close(
        enc["layer4.0.downsample.0.weight"], state["layer4.0.downsample.0.weight"]
    )
    # the summed 1-channel conv1 on a grey image = the RGB conv1 on that image replicated
    grey = torch.rand(1, 1, 32, 32)
    rgb_response = F.conv2d(grey.expand(1, 3, 32, 32), state["conv1.weight"], stride=2, padding=3)
    torch.testing.assert_close(net.encoder.conv1(grey), rgb_response, rtol=1e-5, atol=1e-5)
    # not loaded when a checkpoint supplies the weights
    other = DepthPoseNet(model_params(weights=str(tmp_path / "absent.pth")), load_pretrained=False)
    assert not torch.equal(other.encoder.conv1.weight, net.encoder.conv1.weight)


@pytest.mark.slow
def test_imagenet_mismatch_errors_name_file_and_key(tmp_path: Path) -> None:
    path, state = _fake_imagenet(tmp_path)
    with pytest.raises(ValueError, match=r"absent\.pth: file not found"):
        DepthPoseNet(model_params(weights=str(tmp_path / "absent.pth")))
    del state["layer2.0.bn1.weight"]
    torch.save(state, path)
    with pytest.raises(
        ValueError, match=r"resnet18-imagenet.pth: missing key 'layer2.0.bn1.weight'"
    ):
        DepthPoseNet(model_params(weights=str(path)))
    with pytest.raises(ValueError, match=r"imagenet\.pth: missing key 'layer1\.0\.bn3\.bias'"):
        load_imagenet_weights(ResNetEncoder("resnet50"), _fake_imagenet(tmp_path)[0])
    path, state = _fake_imagenet(tmp_path)
    state["layer1.0.conv1.weight"] = torch.randn(64, 64, 1, 1)
    torch.save(state, path)
    with pytest.raises(
        ValueError, match=r"imagenet\.pth: key 'layer1\.0\.conv1\.weight' has shape"
    ):
        load_imagenet_weights(ResNetEncoder("resnet18"), path)
    path, state = _fake_imagenet(tmp_path)
    state["layer5.0.conv1.weight"] = torch.zeros(1)
    torch.save(state, path)
    with pytest.raises(ValueError, match=r"unexpected key 'layer5\.0\.conv1\.weight'"):
        load_imagenet_weights(ResNetEncoder("resnet18"), path)
    bad = tmp_path / "not_weights.pth"
    torch.save([torch.zeros(1)], bad)
    with pytest.raises(ValueError, match=r"not_weights\.pth: expected a flat state dict"):
        load_imagenet_weights(ResNetEncoder("resnet18"), bad)
    pickled = tmp_path / "pickled.pth"
    torch.save({"opts": PurePosixPath("x")}, pickled)  # arbitrary object: refused by weights_only
    with pytest.raises(ValueError, match=r"pickled\.pth: not a torch state dict"):
        load_imagenet_weights(ResNetEncoder("resnet18"), pickled)
    garbage = tmp_path / "garbage.pth"
    garbage.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match=r"garbage\.pth: not a torch state dict"):
        load_imagenet_weights(ResNetEncoder("resnet18"), garbage)


# --- pose network switches ----------------------------------------------------------------------
def _conv(cin: int, cout: int, k: int, bias: bool = True) -> int:
    return cin * cout * k * k + (cout if bias else 0)


def _resnet18_count(in_channels: int) -> int:
    """ResNet18 trunk without fc, counted from He et al.'s layer table (BN: γ and β)."""
    bn = 2
    total = _conv(in_channels, 64, 7, bias=False) + bn * 64
    in_ch = 64
    for stage, ch in enumerate((64, 128, 256, 512)):
        for block in range(2):
            total += _conv(in_ch, ch, 3, bias=False) + bn * ch + _conv(ch, ch, 3, bias=False)
            total += bn * ch
            if stage > 0 and block == 0:  # stride-2 block: 1×1 projection shortcut + BN
                total += _conv(in_ch, ch, 1, bias=False) + bn * ch
            in_ch = ch
    return total


def _pose_decoder_count(squeeze_in: int, num_inputs: int) -> int:
    """Monodepth2 pose decoder: squeeze 1×1, pose0/pose1 3×3, pose2 1×1 to 6 (all with bias)."""
    return (
        _conv(squeeze_in, 256, 1)
        + _conv(num_inputs * 256, 256, 3)
        + _conv(256, 256, 3)
        + _conv(256, 6, 1)
    )


def _count(module: nn.Module | None) -> int:
    return 0 if module is None else sum(p.numel() for p in module.parameters())


@pytest.mark.parametrize(
    ("pose_net", "decoder", "pose_encoder"),
    [
        # the parameter totals of each pose network variant (squeeze_each: the count of
        # upstream's DispPoseResNet pose decoder)
        ("squeeze_each", 1_902_854, 0),
        ("concat_squeeze", 1_444_102, 0),
        ("separate_encoder", 1_313_030, 11_173_376),
    ],
)
@pytest.mark.slow
def test_pose_net_parameter_counts_by_hand(pose_net: str, decoder: int, pose_encoder: int) -> None:
    by_hand = {
        "squeeze_each": _pose_decoder_count(512, 2),
        "concat_squeeze": _pose_decoder_count(1024, 1),
        "separate_encoder": _pose_decoder_count(512, 1),
    }
    assert by_hand[pose_net] == decoder
    assert _resnet18_count(2) == pose_encoder or pose_encoder == 0
    net = DepthPoseNet(model_params(pose_net=pose_net))
    assert _count(net.pose_decoder) == decoder
    assert _count(net.pose_encoder) == pose_encoder
    assert _count(net.encoder) == _resnet18_count(1) == 11_170_240  # depth encoder unchanged
    assert sum(p.numel() for p in net.pose_parameters()) == decoder + pose_encoder
    assert net.shares_encoder == (pose_net != "separate_encoder")
    if pose_net == "separate_encoder":
        assert net.pose_encoder is not None and net.pose_encoder.conv1.weight.shape[1] == 2


@pytest.mark.parametrize("pose_net", POSE_NETS)
@torch.no_grad()
@pytest.mark.slow
def test_pose_shapes_order_and_feature_reuse(pose_net: str) -> None:
    net = DepthPoseNet(model_params(pose_net=pose_net)).eval()
    a, b = torch.randn(3, 1, 64, 80), torch.randn(3, 1, 64, 80)
    ab, ba = net.pose(a, b), net.pose(b, a)
    assert ab.shape == ba.shape == (3, 6)
    # the frames enter in order: swapping them is a different prediction, not its inverse
    assert (ab - ba).abs().max() > 1e-3 * ab.abs().max()
    assert (ab + ba).abs().max() > 1e-3 * ab.abs().max()
    # given features are the ones pose() would compute (the separate encoder ignores them)
    fa, fb = net.encode(a), net.encode(b)
    torch.testing.assert_close(net.pose(a, b, fa, fb), ab, rtol=0, atol=0)
    if pose_net == "separate_encoder":
        zeros = [torch.zeros_like(f) for f in fa]
        torch.testing.assert_close(net.pose(a, b, zeros, zeros), ab, rtol=0, atol=0)
    with pytest.raises(ValueError, match="differ in shape"):
        net.pose(a, b[:, :, :32])


def _count_calls(module: nn.Module | None) -> list[int]:
    calls = [0]
    if module is not None:
        module.register_forward_hook(lambda *_: calls.__setitem__(0, calls[0] + 1))
    return calls


@pytest.mark.parametrize("bn_updates", ["once", "upstream"])
@pytest.mark.parametrize("pose_net", POSE_NETS)
@pytest.mark.slow
def test_predict_group_encodes_each_frame_once(pose_net: str, bn_updates: str) -> None:
    net = DepthPoseNet(model_params(pose_net=pose_net, encoder_bn_updates=bn_updates))
    tgt, refs = torch.randn(2, 1, 64, 80), [torch.randn(2, 1, 64, 80) for _ in range(2)]
    depth_calls, pose_calls = _count_calls(net.encoder), _count_calls(net.pose_encoder)
    net.train()
    net.predict_group(tgt, refs)
    assert depth_calls[0] == 3  # upstream's BN updates are replayed without running it
    assert pose_calls[0] == (4 if pose_net == "separate_encoder" else 0)
    net.eval()
    depth_calls[0] = 0
    with torch.no_grad():
        pred = net.predict_group(tgt, refs)
        assert depth_calls[0] == 3
        for ref, pose, pose_inv in zip(refs, pred.poses, pred.poses_inv, strict=True):
            torch.testing.assert_close(pose, net.pose(tgt, ref), rtol=0, atol=0)
            torch.testing.assert_close(pose_inv, net.pose(ref, tgt), rtol=0, atol=0)


@pytest.mark.parametrize("pose_net", POSE_NETS)
@pytest.mark.slow
def test_time_ordered_pose_inputs_ask_earlier_frame_first_and_invert(pose_net: str) -> None:
    net = DepthPoseNet(model_params(pose_net=pose_net, pose_inputs="time_ordered")).eval()
    before, tgt, after = (torch.randn(2, 1, 64, 80) for _ in range(3))
    pose_calls = _count_calls(net.pose_decoder)
    with torch.no_grad():
        pred = net.predict_group(tgt, [before, after])
        assert pose_calls[0] == 2  # one prediction per pair, not four
        # the network only ever sees (earlier, later): tgt_T_before and after_T_tgt
        torch.testing.assert_close(pred.poses_inv[0], net.pose(before, tgt), rtol=0, atol=0)
        torch.testing.assert_close(pred.poses[1], net.pose(tgt, after), rtol=0, atol=0)
        # the other direction is the exact inverse, not a second prediction
        for fwd, inv in zip(pred.poses, pred.poses_inv, strict=True):
            product = pose_vec2mat(fwd) @ pose_vec2mat(inv)
            torch.testing.assert_close(product, torch.eye(4).expand(2, 4, 4), atol=1e-6, rtol=0)
        assert (pred.poses[0] - net.pose(tgt, before)).abs().max() > 1e-6
    with pytest.raises(ValueError, match="pose_inputs"):
        DepthPoseNet(model_params(pose_inputs="random"))


@pytest.mark.slow
def test_separate_encoder_pose_loss_reaches_only_the_pose_network() -> None:
    tgt, refs = torch.randn(2, 1, 64, 80), [torch.randn(2, 1, 64, 80) for _ in range(2)]
    weights = torch.arange(1.0, 7.0)
    for pose_net in POSE_NETS:
        net = DepthPoseNet(model_params(pose_net=pose_net)).train()
        pred = net.predict_group(tgt, refs)
        sum((p * weights).sum() for p in pred.poses + pred.poses_inv).backward()
        depth_grad = [p.grad for p in net.encoder.parameters()]
        if pose_net == "separate_encoder":
            assert all(g is None for g in depth_grad)
            assert all(p.grad is None for p in net.depth_decoder.parameters())
            assert all(
                p.grad is not None and float(p.grad.abs().sum()) > 0 for p in net.pose_parameters()
            )
        else:  # the shared encoder learns from the pose too (the control: this can fail)
            assert all(g is not None for g in depth_grad)
            assert float(net.encoder.conv1.weight.grad.abs().sum()) > 0


def test_pose_scale_multiplies_the_output() -> None:
    torch.manual_seed(1)
    small = DepthPoseNet(model_params(pose_net="concat_squeeze", pose_scale=0.01)).eval()
    large = DepthPoseNet(model_params(pose_net="concat_squeeze", pose_scale=0.05)).eval()
    large.load_state_dict(small.state_dict())
    a, b = torch.randn(2, 1, 64, 80), torch.randn(2, 1, 64, 80)
    with torch.no_grad():
        torch.testing.assert_close(large.pose(a, b), 5.0 * small.pose(a, b), rtol=1e-5, atol=0)
    with pytest.raises(ValueError, match="pose_scale must be > 0"):
        model_params(pose_scale=0.0)


# --- encoder batch-norm statistics: once vs upstream's 11 passes ------------------------------
def _params(**model: Any) -> Params:
    base = load_params(ROOT / "params.yaml")
    return dataclasses.replace(
        base,
        # pose_prior none: these tests check the network's own pose (prior: test_rotation_alignment)
        model=dataclasses.replace(
            base.model, pretrained_weights=None, **{"pose_prior": "none", **model}
        ),
        train=dataclasses.replace(base.train, height=64, width=80),
    )


def _batch(seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    b, h, w = 2, 64, 80
    K = torch.tensor([[64.0, 0.0, 39.5], [0.0, 64.0, 31.5], [0.0, 0.0, 1.0]])
    return {
        "inputs": torch.randn(b, 3, 1, h, w, generator=g),
        "images": torch.rand(b, 3, 1, h, w, generator=g),
        "K": K.expand(b, 3, 3).contiguous(),
    }


def _bn_buffers(module: nn.Module) -> dict[str, torch.Tensor]:
    return {
        n: v.clone()
        for n, v in module.named_buffers()
        if n.endswith(("running_mean", "running_var", "num_batches_tracked"))
    }


def _train_one_step(
    pose_net: str, bn_updates: str, **model_keys: Any
) -> tuple[DepthPoseNet, dict[str, float], nn.Module]:
    """One real train_step; returns the model, its logs and a copy of the pre-step encoder."""
    from thermodepth.training.loop import _make_model, train_step

    params = _params(pose_net=pose_net, encoder_bn_updates=bn_updates, **model_keys)
    torch.manual_seed(0)
    model, optimizer = _make_model(params, torch.device("cpu"))
    model.train()
    before = copy.deepcopy(model.encoder)
    logs = train_step(model, optimizer, _batch(), params)
    return model, logs, before


@pytest.mark.parametrize("pose_net", SHARED)
@pytest.mark.slow
def test_encoder_bn_updates_upstream_equals_11_passes(pose_net: str) -> None:
    once, logs_once, before = _train_one_step(pose_net, "once")
    upstream, logs_up, _ = _train_one_step(pose_net, "upstream")
    # identical training signal: same loss terms, gradients (left in .grad by train_step) and,
    # after Adam, weights
    assert logs_up == logs_once
    for (name, a), b in zip(once.named_parameters(), upstream.parameters(), strict=True):
        assert torch.equal(a, b), name
        if a.grad is None:  # decoder scales the loss does not use (loss.num_scales)
            assert b.grad is None and name.startswith("depth_decoder."), name
        else:
            assert b.grad is not None and torch.equal(a.grad, b.grad), name
    assert float(once.encoder.conv1.weight.grad.abs().sum()) > 0

    frames = _batch()["inputs"]
    tgt, ref1, ref2 = frames[:, 1], frames[:, 0], frames[:, 2]
    # upstream's step: compute_depth(tgt, ref1, ref2), then pose(tgt, ref1), pose(ref1, tgt),
    # pose(tgt, ref2), pose(ref2, tgt), each encoding its first argument, then its second
    order = [tgt, ref1, ref2, tgt, ref1, ref1, tgt, tgt, ref2, ref2, tgt]
    references = {}
    for passes in (3, 11):
        enc = copy.deepcopy(before).train()
        with torch.no_grad():
            for img in order[:passes]:
                enc(img)
        references[passes] = _bn_buffers(enc)
    got_up, got_once = _bn_buffers(upstream.encoder), _bn_buffers(once.encoder)
    assert len(got_up) == 3 * 20  # every BN of ResNet18 (20 layers), 3 buffers each
    for name, ref in references[11].items():
        # the replay blends recorded batch statistics: equal up to float32 rounding
        torch.testing.assert_close(got_up[name], ref, rtol=1e-5, atol=1e-6, msg=name)
        torch.testing.assert_close(got_once[name], references[3][name], rtol=0, atol=0, msg=name)
    # and the two really differ (the test can fail)
    assert not torch.allclose(got_up["bn1.running_mean"], got_once["bn1.running_mean"])
    assert int(got_up["bn1.num_batches_tracked"]) == 11


@pytest.mark.slow
def test_encoder_bn_updates_has_no_effect_with_separate_encoder() -> None:
    """Upstream's separate PoseResNet case already runs like ours: depth encoder 3×, pose 4×
    (upstream's call pattern: both frame orders per reference)."""
    once, logs_once, _ = _train_one_step("separate_encoder", "once", pose_inputs="both_orders")
    upstream, logs_up, _ = _train_one_step(
        "separate_encoder", "upstream", pose_inputs="both_orders"
    )
    assert logs_up == logs_once
    for (name, a), b in zip(once.state_dict().items(), upstream.state_dict().values(), strict=True):
        assert torch.equal(a, b), name
    for (name, a), b in zip(once.named_parameters(), upstream.parameters(), strict=True):
        assert (a.grad is None and b.grad is None) or torch.equal(a.grad, b.grad), name
    assert int(upstream.encoder.bn1.num_batches_tracked) == 3
    assert upstream.pose_encoder is not None
    assert int(upstream.pose_encoder.bn1.num_batches_tracked) == 4


@pytest.mark.slow
def test_pose_lr_scale_is_the_pose_group_learning_rate() -> None:
    """Adam's first step moves every parameter by lr · g / (|g| + eps): with g = 1, by ~lr."""
    from thermodepth.training.loop import _make_model

    params = _params(pose_net="separate_encoder")
    params = dataclasses.replace(params, train=dataclasses.replace(params.train, pose_lr_scale=4.0))
    model, optimizer = _make_model(params, torch.device("cpu"))
    lr = params.train.lr
    assert [g["lr"] for g in optimizer.param_groups] == [lr, 4.0 * lr]
    pose_ids = {id(p) for p in model.pose_parameters()}
    assert {id(p) for p in optimizer.param_groups[1]["params"]} == pose_ids
    before = {n: p.detach().clone() for n, p in model.named_parameters()}
    for p in model.parameters():
        p.grad = torch.ones_like(p)
    optimizer.step()
    for name, p in model.named_parameters():
        scale = 4.0 if name.startswith(("pose_decoder.", "pose_encoder.")) else 1.0
        step = (before[name] - p.detach()).double()  # float32 rounding of θ ≈ 1: ~1e-3 of lr
        torch.testing.assert_close(step, torch.full_like(step, scale * lr), rtol=1e-2, atol=0)


# --- ImageNet weights and checkpoints with a separate pose encoder ----------------------------
def test_imagenet_weights_for_the_two_frame_pose_encoder(tmp_path: Path) -> None:
    path, state = _fake_imagenet(tmp_path)
    net = DepthPoseNet(model_params(weights=str(path), pose_net="separate_encoder"))
    assert net.pose_encoder is not None
    pose_enc = net.pose_encoder.state_dict()
    torch.testing.assert_close(pose_enc["layer2.1.conv2.weight"], state["layer2.1.conv2.weight"])
    # two identical grey frames stacked give the RGB conv1's response to that frame
    grey = torch.rand(1, 1, 32, 32)
    rgb_response = F.conv2d(grey.expand(1, 3, 32, 32), state["conv1.weight"], stride=2, padding=3)
    pair = torch.cat([grey, grey], 1)
    torch.testing.assert_close(net.pose_encoder.conv1(pair), rgb_response, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(net.encoder.conv1(grey), rgb_response, rtol=1e-5, atol=1e-5)


@pytest.mark.slow
def test_checkpoint_rebuilds_the_pose_net_it_was_trained_with(tmp_path: Path) -> None:
    from thermodepth.checkpoint import load_model, save_checkpoint
    from thermodepth.predict import consecutive_relative_poses, prepare_inputs

    params = _params(pose_net="separate_encoder", pose_scale=0.02)
    model = DepthPoseNet(params.model).eval()
    path = save_checkpoint(
        tmp_path / "best_pose.pt", model=model, optimizer=None, epoch=1, global_step=1,
        params=params, metrics={}, best={},
    )  # fmt: skip
    loaded, stored = load_model(path, torch.device("cpu"))
    assert stored.model == params.model and loaded.pose_encoder is not None
    raws = np.random.default_rng(0).integers(7000, 9000, size=(4, 64, 80), dtype=np.uint16)
    rel = consecutive_relative_poses(loaded, raws, stored, batch_size=2)
    m = params.model
    x = prepare_inputs(
        raws, 64, 80, m.input_mean, m.input_std, m.input_normalization, m.input_units
    )
    x = torch.from_numpy(x)
    with torch.no_grad():
        expected = pose_vec2mat(model.pose(x[:-1], x[1:])).double().numpy()  # pose(i, i+1)
    np.testing.assert_allclose(rel, expected, rtol=1e-5, atol=1e-7)


def test_pose_input_scale_needs_the_separate_encoder_and_the_pose_frames() -> None:
    with pytest.raises(ValueError, match="pose_input_scale must be 1, 2 or 4"):
        dataclasses.replace(model_params(), pose_input_scale=3)
    with pytest.raises(ValueError, match="separate_encoder"):
        DepthPoseNet(dataclasses.replace(model_params(), pose_input_scale=2))
    net = DepthPoseNet(
        dataclasses.replace(model_params(pose_net="separate_encoder"), pose_input_scale=2)
    ).eval()
    lo = torch.rand(2, 1, 64, 80)
    hi = torch.nn.functional.interpolate(lo, scale_factor=2.0)
    with pytest.raises(ValueError, match="needs pose_frames"):
        net.predict_group(lo, [lo, lo])
    with torch.no_grad():
        pred = net.predict_group(lo, [lo, lo], pose_frames=PoseFrames(hi, [hi, hi], torch.eye(3)))
        direct = net.pose(hi, hi)
    assert pred.tgt_disps[0].shape == (2, 1, 64, 80)  # depth at the model's resolution
    assert torch.allclose(pred.poses[0], direct, atol=1e-6)  # pose from the fine frames
