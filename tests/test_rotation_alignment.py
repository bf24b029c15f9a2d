"""Rotation by direct image alignment (thermodepth.rotation_alignment) and the pose prior that
composes it with the pose network (model.pose_prior: rotation_alignment)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from test_models import model_params
from thermodepth.geometry import inverse_warp, mat2euler, mat2pose_vec, pose_vec2mat
from thermodepth.models import DepthPoseNet
from thermodepth.rotation_alignment import (
    estimate_rotation,
    phase_correlation_shift,
    pyramid_levels,
    shallow_pyramid_note,
    standardize,
)

H, W = 64, 80


def _K(batch: int, focal: float = 105.0, size: tuple[int, int] = (H, W)) -> torch.Tensor:
    h, w = size
    K = torch.tensor([[focal, 0.0, (w - 1) / 2], [0.0, focal, (h - 1) / 2], [0.0, 0.0, 1.0]])
    return K.expand(batch, 3, 3).clone()


def _texture(batch: int, seed: int = 0, size: tuple[int, int] = (H, W)) -> torch.Tensor:
    """``[B, 1, h, w]`` smooth random texture (blobs of a few pixels, like mapped thermal)."""
    h, w = size
    g = torch.Generator().manual_seed(seed)
    coarse = torch.randn(batch, 1, h // 4, w // 4, generator=g)
    fine = F.interpolate(coarse, size=(h, w), mode="bilinear", align_corners=False)
    return F.avg_pool2d(fine, 3, 1, 1)


def _rotated_view(ref: torch.Tensor, angles: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """tgt view of ``ref`` under ``ref_R_tgt = euler2mat(angles)``, by the depth warp of
    thermodepth.geometry (an implementation independent of the one under test)."""
    T = pose_vec2mat(torch.cat([torch.zeros_like(angles), angles], dim=1))
    depth = torch.full((ref.shape[0], 1, *ref.shape[-2:]), 3.0)
    warped, _ = inverse_warp(ref, depth, T, K, padding_mode="border")
    return warped


def test_recovers_a_known_rotation_including_large_yaw() -> None:
    # Yaw 0.15 rad moves the image by ~16 px at focal 105: beyond Lucas-Kanade's basin on its
    # own, so this also checks the phase-correlation start.
    angles = torch.tensor(
        [
            [0.0, 0.15, 0.0],
            [0.02, -0.09, 0.01],
            [-0.03, 0.05, -0.02],
            [0.01, 0.0, 0.03],
            [0.0, 0.0, 0.0],
        ]
    )
    ref = _texture(len(angles))
    K = _K(len(angles))
    tgt = _rotated_view(ref, angles, K)
    est = mat2euler(estimate_rotation(tgt, ref, K))
    assert (est - angles).abs().max() < 1e-3, est - angles


def test_pyramid_levels_count_and_bad_values() -> None:
    # auto: halve while a side stays >= 8 px (64 -> 32 -> 16 -> 8; 256 -> ... -> 8)
    assert pyramid_levels("auto", 64, 80) == 4
    assert pyramid_levels("auto", 128, 160) == 5
    assert pyramid_levels("auto", 256, 320) == 6
    assert pyramid_levels("auto", 15, 20) == 1
    assert pyramid_levels(3, 64, 80) == 3
    assert pyramid_levels(3, 16, 20) == 2  # never a level below 8 px
    assert pyramid_levels(9, 256, 320) == 6
    for bad in (0, -1, True, 2.0, "deep"):
        with pytest.raises(ValueError, match="alignment levels"):
            pyramid_levels(bad, 64, 80)  # type: ignore[arg-type]


def test_a_shallow_pyramid_for_the_frame_size_is_pointed_out() -> None:
    assert shallow_pyramid_note(3, 64, 80) is None  # the measured default: coarsest 16×20
    assert shallow_pyramid_note(5, 256, 320) is None  # coarsest 16×20 again
    assert shallow_pyramid_note("auto", 256, 320) is None
    note = shallow_pyramid_note(3, 256, 320)
    assert note is not None and "64 px side for 256×320" in note and "'auto'" in note
    assert "32 px side" in str(shallow_pyramid_note(3, 128, 160))


def test_auto_levels_recover_a_roll_at_the_paper_size_that_three_levels_miss() -> None:
    """A roll is no image shift, so the phase-correlation start does not help: at 256×320 a
    0.12–0.3 rad roll moves the corners by 25–60 px, 6–15 px at the coarsest of 3 levels (outside
    Lucas-Kanade's basin), and the estimate stays near no roll. ``auto`` (6 levels, coarsest
    8×10) recovers it, as 3 levels do at 64×80 (the size they were chosen for)."""
    angles = torch.tensor([[0.0, 0.0, 0.12], [0.03, 0.0, 0.15], [0.0, 0.05, 0.2], [0.0, 0.0, 0.3]])
    for size, focal in (((256, 320), 420.0), ((64, 80), 105.0)):
        ref = _texture(len(angles), size=size)
        K = _K(len(angles), focal, size)
        tgt = _rotated_view(ref, angles, K)
        auto = mat2euler(estimate_rotation(tgt, ref, K, levels="auto"))
        assert (auto - angles).abs().max() < 1e-3, (size, auto - angles)
        three = mat2euler(estimate_rotation(tgt, ref, K, levels=3))
        if size == (64, 80):
            assert (three - angles).abs().max() < 1e-3, three - angles
        else:
            assert ((three - angles).abs().amax(dim=1) > 0.05).all(), three - angles


def test_the_estimate_records_no_gradient() -> None:
    ref = _texture(1).requires_grad_()
    tgt = _rotated_view(ref.detach(), torch.tensor([[0.0, 0.05, 0.0]]), _K(1)).requires_grad_()
    assert not estimate_rotation(tgt, ref, _K(1)).requires_grad


def test_estimate_ignores_gain_and_offset_of_either_frame() -> None:
    angles = torch.tensor([[0.01, -0.06, 0.005], [0.0, 0.04, 0.0]])
    ref = _texture(2, seed=1)
    K = _K(2)
    tgt = _rotated_view(ref, angles, K)
    plain = estimate_rotation(tgt, ref, K)
    scaled = estimate_rotation(3.0 * tgt + 7.0, 0.2 * ref - 1.0, K)
    assert torch.allclose(plain, scaled, atol=1e-4)


def test_identical_frames_give_identity() -> None:
    img = _texture(3, seed=2)
    est = estimate_rotation(img, img, _K(3))
    assert torch.allclose(est, torch.eye(3).expand(3, 3, 3), atol=1e-5)


def test_phase_correlation_finds_an_integer_shift() -> None:
    ref = _texture(1, seed=3)
    tgt = torch.roll(ref, shifts=(-3, 7), dims=(2, 3))  # tgt(u, v) = ref(u + 7, v + 3)... wrapped
    shift = phase_correlation_shift(standardize(tgt), standardize(ref))
    assert shift.tolist() == [[-7.0, 3.0]] or shift.tolist() == [[7.0, -3.0]]
    # The convention: tgt(p) = ref(p + d). With torch.roll by +s, tgt(p) = ref(p − s).
    assert shift.tolist() == [[-7.0, 3.0]]


def test_bad_shapes_are_refused() -> None:
    with pytest.raises(ValueError, match="differ in shape"):
        estimate_rotation(torch.zeros(1, 1, H, W), torch.zeros(1, 1, H, W + 8), _K(1))
    with pytest.raises(ValueError, match="K"):
        estimate_rotation(torch.zeros(2, 1, H, W), torch.zeros(2, 1, H, W), _K(1))


@pytest.mark.parametrize("pose_net", ["concat_squeeze", "separate_encoder"])
def test_pose_prior_composes_the_network_pose_after_the_estimate(pose_net: str) -> None:
    params = dataclasses.replace(model_params(pose_net=pose_net), pose_prior="rotation_alignment")
    net = DepthPoseNet(params).eval()
    plain = DepthPoseNet(dataclasses.replace(params, pose_prior="none")).eval()
    plain.load_state_dict(net.state_dict())
    angles = torch.tensor([[0.01, -0.07, 0.0], [0.0, 0.03, 0.01]])
    ref = _texture(2, seed=5)
    K = _K(2)
    tgt = _rotated_view(ref, angles, K)
    with torch.no_grad():
        composed = net.pose(tgt, ref, K=K)
        own = plain.pose(tgt, ref)
    prior = torch.eye(4).repeat(2, 1, 1)
    prior[:, :3, :3] = estimate_rotation(tgt, ref, K)
    expected = mat2pose_vec(pose_vec2mat(own) @ prior)
    assert torch.allclose(composed, expected, atol=1e-6)
    # The prior carries the rotation (the untrained network adds ~0.01-scale noise).
    assert (composed[:, 3:] - angles).abs().max() < 0.03
    assert (own[:, 3:] - angles).abs().max() > 0.02


def test_pose_prior_keeps_the_gradient_of_the_network() -> None:
    params = dataclasses.replace(model_params(), pose_prior="rotation_alignment")
    net = DepthPoseNet(params).train()
    ref = _texture(2, seed=6)
    K = _K(2)
    tgt = _rotated_view(ref, torch.tensor([[0.0, 0.05, 0.0], [0.0, -0.02, 0.0]]), K)
    net.pose(tgt, ref, K=K).square().sum().backward()
    grad = net.pose_decoder.pose2.weight.grad
    assert grad is not None and grad.abs().sum() > 0


def test_derotated_pair_shows_the_network_the_reference_turned_onto_the_target() -> None:
    """model.pose_prior derotated_pair: the pose network's second input is the reference warped
    by the estimated rotation (≈ the target where both see the scene), its rotation outputs are
    unused and its translation t′ is expressed in the target's orientation, ref_t = R t′."""
    params = dataclasses.replace(
        model_params(pose_net="separate_encoder"), pose_prior="derotated_pair"
    )
    net = DepthPoseNet(params).eval()
    angles = torch.tensor([[0.01, -0.07, 0.0], [0.0, 0.05, 0.02]])
    ref = _texture(2, seed=7)
    K = _K(2)
    tgt = _rotated_view(ref, angles, K)
    seen: list[torch.Tensor] = []
    own = net._network_pose

    def spy(a: torch.Tensor, b: torch.Tensor, fa: object, fb: object) -> torch.Tensor:
        seen.append(b)
        return own(a, b, None, None)

    net._network_pose = spy  # type: ignore[method-assign]
    with torch.no_grad():
        vec = net.pose(tgt, ref, K=K)
    inner = (slice(None), slice(None), slice(12, -12), slice(12, -12))
    assert (seen[0] - tgt)[inner].abs().max() < 0.05 * tgt.abs().max()  # derotated ≈ target
    assert (ref - tgt)[inner].abs().max() > 0.3 * tgt.abs().max()  # the raw pair is not
    R = estimate_rotation(tgt, ref, K)
    t_net = own(tgt, seen[0], None, None)[:, :3]
    T = pose_vec2mat(vec)
    assert torch.allclose(T[:, :3, :3], R, atol=1e-6)
    assert torch.allclose(T[:, :3, 3], (R @ t_net[..., None])[..., 0], atol=1e-6)


def test_derotated_pair_needs_the_separate_pose_encoder() -> None:
    params = dataclasses.replace(
        model_params(pose_net="concat_squeeze"), pose_prior="derotated_pair"
    )
    with pytest.raises(ValueError, match="separate_encoder"):
        DepthPoseNet(params)


def test_pose_prior_needs_the_intrinsics() -> None:
    params = dataclasses.replace(model_params(), pose_prior="rotation_alignment")
    net = DepthPoseNet(params).eval()
    img = _texture(1)
    with pytest.raises(ValueError, match="needs the intrinsics"):
        net.pose(img, img)


def test_consecutive_poses_pass_the_intrinsics_scaled_to_the_model() -> None:
    """The pose evaluation path: raws at 2x the model size, K at that size; the prior must see
    K scaled to the model's 64x80 (an unscaled K would double every estimated angle)."""
    from thermodepth.camera import scale_intrinsics
    from thermodepth.params import load_params
    from thermodepth.predict import consecutive_relative_poses, prepare_inputs
    from thermodepth.synth.radiometry import temperature_to_counts

    params = load_params("params.yaml")
    params = dataclasses.replace(
        params,
        train=dataclasses.replace(params.train, height=H, width=W),
        model=dataclasses.replace(
            params.model, pretrained_weights=None, pose_prior="rotation_alignment"
        ),
    )
    net = DepthPoseNet(params.model).eval()
    big = F.interpolate(_texture(1, seed=7), size=(2 * H, 2 * W), mode="bilinear")
    K_big = _K(1, focal=210.0)
    K_big[:, 0, 2], K_big[:, 1, 2] = (2 * W - 1) / 2, (2 * H - 1) / 2
    angles = torch.tensor([[0.0, 0.06, 0.0], [0.01, -0.04, 0.0]])
    frames = [big[0]]
    for a in angles:  # each frame a rotated view of the one before
        frames.append(_rotated_view(frames[-1][None], a[None], K_big)[0])
    temps = 293.0 + 2.0 * torch.stack(frames)[:, 0]
    raws = np.round(temperature_to_counts(temps.numpy())).astype(np.uint16)
    rel = consecutive_relative_poses(net, raws, params, batch_size=2, K=K_big[0].numpy())
    m = params.model
    x = prepare_inputs(raws, H, W, m.input_mean, m.input_std, m.input_normalization, m.input_units)
    x = torch.from_numpy(x)
    K_small = torch.from_numpy(scale_intrinsics(K_big[0].numpy(), (2 * H, 2 * W), (H, W)))
    with torch.no_grad():
        expected = net.pose(x[:-1], x[1:], K=K_small.float().expand(2, 3, 3))
    np.testing.assert_allclose(rel, pose_vec2mat(expected).double().numpy(), atol=1e-5)
    with pytest.raises(ValueError, match="needs the intrinsics"):
        consecutive_relative_poses(net, raws, params, batch_size=2)


def test_predict_group_hands_the_intrinsics_to_every_pose() -> None:
    params = dataclasses.replace(model_params(), pose_prior="rotation_alignment")
    net = DepthPoseNet(params).eval()
    K = _K(2)
    before, tgt, after = (_texture(2, seed=s) for s in (8, 9, 10))
    with torch.no_grad():
        pred = net.predict_group(tgt, [before, after], K)
        assert torch.allclose(pred.poses[1], net.pose(tgt, after, K=K), atol=1e-6)
        assert torch.allclose(pred.poses_inv[0], net.pose(before, tgt, K=K), atol=1e-6)


def test_rotation_from_alignment_takes_the_rotation_from_the_estimate_alone() -> None:
    params = dataclasses.replace(model_params(), pose_prior="rotation_from_alignment")
    net = DepthPoseNet(params).eval()
    plain = DepthPoseNet(dataclasses.replace(params, pose_prior="none")).eval()
    plain.load_state_dict(net.state_dict())
    ref = _texture(2, seed=11)
    K = _K(2)
    tgt = _rotated_view(ref, torch.tensor([[0.0, 0.05, 0.01], [0.02, -0.03, 0.0]]), K)
    with torch.no_grad():
        T = pose_vec2mat(net.pose(tgt, ref, K=K))
        own = plain.pose(tgt, ref)
    torch.testing.assert_close(T[:, :3, :3], estimate_rotation(tgt, ref, K), atol=1e-6, rtol=0)
    torch.testing.assert_close(T[:, :3, 3], own[:, :3], atol=1e-7, rtol=0)


def test_the_pose_prior_aligns_with_the_models_pyramid_levels() -> None:
    """``model.alignment_levels`` reaches the alignment: a 0.3 rad roll at 64×80 is missed with
    one level and recovered with three."""
    ref = _texture(1, seed=5)
    K = _K(1)
    angles = torch.tensor([[0.0, 0.0, 0.3]])
    tgt = _rotated_view(ref, angles, K)
    errors = {}
    for levels in (1, 3):
        params = dataclasses.replace(
            model_params(), pose_prior="rotation_from_alignment", alignment_levels=levels
        )
        with torch.no_grad():
            R = pose_vec2mat(DepthPoseNet(params).eval().pose(tgt, ref, K=K))[:, :3, :3]
        torch.testing.assert_close(
            R, estimate_rotation(tgt, ref, K, levels=levels), atol=1e-6, rtol=0
        )
        errors[levels] = float((mat2euler(R) - angles).abs().max())
    assert errors[1] > 0.1 and errors[3] < 1e-3, errors
