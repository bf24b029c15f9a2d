"""Tests for thermodepth.models: shapes, output ranges, feature reuse, ImageNet conversion."""

from __future__ import annotations

from pathlib import Path, PurePosixPath

import pytest
import torch
import torch.nn.functional as F

from thermodepth.geometry import pose_vec2mat
from thermodepth.models import (
    DISP_ALPHA,
    DISP_BETA,
    DepthPoseNet,
    ResNetEncoder,
    load_imagenet_weights,
)
from thermodepth.params import ModelParams


def model_params(encoder: str = "resnet18", weights: str | None = None) -> ModelParams:
    return ModelParams(
        encoder=encoder, pretrained_weights=weights, input_mean=0.45, input_std=0.225
    )  # type: ignore[arg-type]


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
    assert net18.pose(feats, feats).shape == (batch, 6)


@torch.no_grad()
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
    poses = [net.pose(net.encode(tgt), net.encode(r)) for r in refs]
    poses_inv = [net.pose(net.encode(r), net.encode(tgt)) for r in refs]
    return tgt_disps, ref_disps, poses, poses_inv


def _scalar(tgt_disps, ref_disps, poses, poses_inv) -> torch.Tensor:
    # weights make every output (every scale, every pose entry) matter for the gradients
    out = sum((d * (s + 1)).mean() for s, d in enumerate(tgt_disps))
    out = out + sum(d.pow(2).mean() for ds in ref_disps for d in ds)
    out = out + sum((p * torch.arange(1, 7)).sum() for p in poses)
    return out + sum((pose_vec2mat(p) ** 2).sum() for p in poses_inv)


def test_feature_reuse_equals_recomputation_outputs_and_gradients() -> None:
    # float64 so that the only difference left, the summation order of gradient contributions
    # from 3 vs 11 encoder graph copies, is far below the tolerance
    net = DepthPoseNet(model_params()).double().train()  # batch-norm in training mode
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
