"""Tests for thermodepth.losses: SSIM, L_pe, masks, L_sm, compute_losses, supervised loss."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from thermodepth.geometry import pose_vec2mat
from thermodepth.losses import (
    SSIM_C1,
    SSIM_C2,
    compute_losses,
    geometry_inconsistency,
    pair_losses,
    photometric_error,
    scale_invariant_log_loss,
    smoothness_loss,
    ssim,
    static_mask,
    supervised_loss,
)
from thermodepth.params import LossParams, load_params


@pytest.fixture(autouse=True)
def _seed() -> None:
    torch.manual_seed(0)


@pytest.fixture
def params() -> LossParams:
    return load_params().loss


def intrinsics(batch: int, h: int, w: int, f: float, dtype=torch.float32) -> torch.Tensor:
    K = torch.tensor([[f, 0.0, (w - 1) / 2], [0.0, f, (h - 1) / 2], [0.0, 0.0, 1.0]], dtype=dtype)
    return K.expand(batch, 3, 3).clone()


def tx_pose(batch: int, tx: float) -> torch.Tensor:
    vec = torch.zeros(batch, 6)
    vec[:, 0] = tx
    return vec


def shifted_group(h: int = 12, w: int = 32, shift: int = 2):
    """Three views of a fronto-parallel textured plane under pure x translation.

    With ref_T_tgt = (tx, 0, 0), tgt pixel u sees ref pixel u + f·tx/Z = u + shift, so
    tgt = T[u + shift], ref_a = T[u], ref_b = T[u + 2·shift] for a wide texture T. T is flat
    over the margins, so border padding reproduces what leaves the image and even SSIM windows
    at the image edge reconstruct exactly.
    """
    f, z = 40.0, 5.0
    tx = shift * z / f
    margin = 3 * shift + 2
    texture = torch.full((1, 1, h, w + 2 * shift), 0.5)
    texture[..., margin : w + 2 * shift - margin] = torch.rand(h, w + 2 * shift - 2 * margin)
    tgt = texture[..., shift : shift + w]
    refs = [texture[..., :w], texture[..., 2 * shift : 2 * shift + w]]
    depth = [torch.full((1, 1, h >> s, w >> s), z) for s in range(4)]
    poses = [tx_pose(1, tx), tx_pose(1, -tx)]
    poses_inv = [tx_pose(1, -tx), tx_pose(1, tx)]
    return tgt, refs, depth, poses, poses_inv, intrinsics(1, h, w, f)


def test_ssim_identical_is_one_and_constant_patches_analytic() -> None:
    x = torch.rand(2, 1, 9, 11)
    torch.testing.assert_close(ssim(x, x), torch.ones_like(x))
    assert float(ssim(x, torch.rand_like(x)).mean()) < 0.5
    # Constant images a, b: σ = 0, so SSIM = (2ab + C1) / (a² + b² + C1).
    a, b = 0.3, 0.7
    f64 = torch.float64  # float32 E[x²] − μ² round-off is ~1e-5 of C2
    got = ssim(torch.full((1, 1, 5, 5), a, dtype=f64), torch.full((1, 1, 5, 5), b, dtype=f64))
    expected = (2 * a * b + SSIM_C1) / (a * a + b * b + SSIM_C1)
    torch.testing.assert_close(got, torch.full_like(got, expected))


def test_ssim_uses_reflection_padding() -> None:
    # Reflection padding of a corner sees pixels (1,1),(0,1),(1,0) twice: recompute one corner.
    x, y = torch.rand(1, 1, 4, 4, dtype=torch.float64), torch.rand(1, 1, 4, 4, dtype=torch.float64)
    idx = [1, 0, 1]
    wx = x[0, 0][idx][:, idx].numpy()
    wy = y[0, 0][idx][:, idx].numpy()
    mx, my = wx.mean(), wy.mean()
    sx, sy, sxy = (wx**2).mean() - mx**2, (wy**2).mean() - my**2, (wx * wy).mean() - mx * my
    expected = ((2 * mx * my + SSIM_C1) * (2 * sxy + SSIM_C2)) / (
        (mx**2 + my**2 + SSIM_C1) * (sx + sy + SSIM_C2)
    )
    assert float(ssim(x, y)[0, 0, 0, 0]) == pytest.approx(expected, rel=1e-10)


def test_photometric_error_eq4(params: LossParams) -> None:
    a, b = 0.2, 0.6
    f64 = torch.float64
    x, y = torch.full((1, 1, 4, 4), a, dtype=f64), torch.full((1, 1, 4, 4), b, dtype=f64)
    s = (2 * a * b + SSIM_C1) / (a * a + b * b + SSIM_C1)
    expected = params.ssim_weight / 2 * (1 - s) + (1 - params.ssim_weight) * abs(a - b)
    torch.testing.assert_close(photometric_error(x, y, params), torch.full_like(x, expected))
    no_ssim = dataclasses.replace(params, with_ssim=False)
    torch.testing.assert_close(photometric_error(x, y, no_ssim), torch.full_like(x, b - a))
    img = torch.rand(1, 3, 6, 6)
    assert float(photometric_error(img, img, params).abs().max()) < 1e-6


def test_masks_on_constructed_cases() -> None:
    d1 = torch.tensor([[[[1.0, 2.0, 3.0]]]])
    d2 = torch.tensor([[[[3.0, 2.0, 1.0]]]])
    torch.testing.assert_close(geometry_inconsistency(d1, d2), torch.tensor([[[[0.5, 0.0, 0.5]]]]))
    # D̃ = 0 (sampled outside with zero padding) is maximally inconsistent, not NaN
    assert float(geometry_inconsistency(d1, torch.zeros_like(d1)).min()) == 1.0
    warped = torch.tensor([[[[0.1, 0.5, 0.3]]]])
    unwarped = torch.tensor([[[[0.2, 0.4, 0.3]]]])
    torch.testing.assert_close(static_mask(warped, unwarped), torch.tensor([[[[1.0, 0.0, 0.0]]]]))


def test_smoothness_analytic_and_edge_aware() -> None:
    h, w, c = 4, 6, 3
    disp = torch.ones(1, 1, h, w)
    disp[..., c:] = 3.0
    flat = torch.zeros(1, 1, h, w)
    mean = float(disp.mean())
    # one step of (3 − 1)/mean between columns c−1 and c, on every row; no vertical gradient
    expected = (2.0 / mean) * h / (h * (w - 1))
    assert float(smoothness_loss(disp, flat)) == pytest.approx(expected, rel=1e-6)
    assert float(smoothness_loss(2.5 * disp, flat)) == pytest.approx(expected, rel=1e-5)
    edge = flat.clone()
    edge[..., c:] = 0.8  # image edge at the depth edge: weight exp(-0.8)
    assert float(smoothness_loss(disp, edge)) == pytest.approx(expected * math.exp(-0.8), rel=1e-6)
    assert float(smoothness_loss(torch.full((1, 1, h, w), 2.0), torch.rand(1, 1, h, w))) == 0.0


def test_loss_zero_on_perfect_reconstruction_and_positive_on_perturbed_depth(
    params: LossParams,
) -> None:
    params = dataclasses.replace(params, padding_mode="border")
    tgt, refs, depth, poses, poses_inv, K = shifted_group()
    terms = compute_losses(tgt, refs, depth, [depth, depth], poses, poses_inv, K, params)
    assert terms.num_terms == 4 and terms.degenerate_terms == 0
    assert float(terms.total) == pytest.approx(0.0, abs=1e-5)
    assert terms.valid_fraction > 0.8

    wrong = [d * 1.4 for d in depth]  # target depth off by 40%: wrong shift, inconsistent depths
    bad = compute_losses(tgt, refs, wrong, [depth, depth], poses, poses_inv, K, params)
    assert float(bad.photometric) > 0.01
    assert float(bad.geometric) > 0.1
    assert float(bad.total) > float(terms.total) + 0.01


def test_mean_over_denominators_match_independent_computation(params: LossParams) -> None:
    tgt, refs, depth, poses, _, K = shifted_group()
    noisy = depth[0] * (1 + 0.2 * torch.rand_like(depth[0]))
    base = dataclasses.replace(params, with_mask=False)
    paper = pair_losses(tgt, refs[0], noisy, depth[0], poses[0], K, base)
    upstream = pair_losses(
        tgt,
        refs[0],
        noisy,
        depth[0],
        poses[0],
        K,
        dataclasses.replace(base, mean_over="masked_points"),
    )
    # independent recomputation from the geometry: V_p, M_sp, L_pe and G_diff maps
    from thermodepth.geometry import depth_consistency_warp

    warp = depth_consistency_warp(refs[0], noisy, depth[0], pose_vec2mat(poses[0]), K)
    pe = photometric_error(tgt, warp.ref_img_warped, base)
    m_sp = (pe < photometric_error(tgt, refs[0], base)).float()
    g = geometry_inconsistency(warp.tgt_depth_in_ref, warp.ref_depth_warped)
    v = warp.valid
    assert float(paper.valid_pixels) == float(v.sum())
    assert float(paper.reconstruction) == pytest.approx(float((pe * v * m_sp).sum() / v.sum()))
    assert float(paper.geometric) == pytest.approx(float((g * v).sum() / v.sum()))
    vm = v * m_sp
    assert float(upstream.reconstruction) == pytest.approx(float((pe * vm).sum() / vm.sum()))
    assert float(upstream.geometric) == pytest.approx(float((g * vm).sum() / vm.sum()))
    assert 0 < float(vm.sum()) < float(v.sum())


def test_degenerate_terms_are_counted_and_finite(params: LossParams) -> None:
    tgt, refs, depth, _, _, K = shifted_group()
    # translation moving every point out of view: V_p is empty for all 4 terms
    far = [tx_pose(1, 50.0), tx_pose(1, -50.0)]
    terms = compute_losses(tgt, refs, depth, [depth, depth], far, far[::-1], K, params)
    assert terms.degenerate_terms == terms.num_terms == 4
    assert terms.valid_pixels == 0 and terms.valid_fraction == 0.0
    assert math.isfinite(float(terms.total))
    # static camera on identical frames: the auto-mask removes every pixel
    same = compute_losses(tgt, [tgt, tgt], depth, [depth, depth], [tx_pose(1, 0.0)] * 2,
                          [tx_pose(1, 0.0)] * 2, K,
                          dataclasses.replace(params, mean_over="masked_points"))  # fmt: skip
    assert same.degenerate_terms == 4
    assert set(same.log_dict()) >= {"loss", "valid_fraction", "degenerate_terms"}


def test_num_scales_and_input_checks(params: LossParams) -> None:
    tgt, refs, depth, poses, poses_inv, K = shifted_group()
    two = dataclasses.replace(params, num_scales=2, padding_mode="border")
    terms = compute_losses(tgt, refs, depth, [depth, depth], poses, poses_inv, K, two)
    assert terms.num_terms == 8
    assert float(terms.total) == pytest.approx(0.0, abs=1e-5)  # constant depth at every scale
    with pytest.raises(ValueError, match="poses"):
        compute_losses(tgt, refs, depth, [depth, depth], poses[:1], poses_inv, K, params)
    with pytest.raises(ValueError, match="num_scales"):
        compute_losses(tgt, refs, depth[:1], [depth, depth], poses, poses_inv, K, two)
    with pytest.raises(ValueError, match="tgt_depths"):
        compute_losses(tgt, refs, depth[1:], [depth, depth], poses, poses_inv, K, params)
    with pytest.raises(ValueError, match="num_scales"):
        dataclasses.replace(params, num_scales=5)


def test_gradcheck_losses_float64(params: LossParams) -> None:
    h, w = 6, 8
    p = dataclasses.replace(params, with_auto_mask=False, padding_mode="border")
    tgt, ref = (
        torch.rand(1, 1, h, w, dtype=torch.float64),
        torch.rand(1, 1, h, w, dtype=torch.float64),
    )
    tgt_depth = (torch.rand(1, 1, h, w, dtype=torch.float64) + 3).requires_grad_()
    ref_depth = (torch.rand(1, 1, h, w, dtype=torch.float64) + 3).requires_grad_()
    pose = (torch.randn(1, 6, dtype=torch.float64) * 0.01).requires_grad_()
    K = intrinsics(1, h, w, 6.0, torch.float64)

    def fn(tgt_depth, ref_depth, pose):
        terms = compute_losses(tgt, [ref], [tgt_depth], [[ref_depth]], [pose], [-pose], K, p)
        return terms.total

    assert torch.autograd.gradcheck(fn, (tgt_depth, ref_depth, pose), eps=1e-6, atol=1e-5)
    img = torch.rand(1, 1, h, w, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x: photometric_error(tgt, x, params), (img,), eps=1e-6)


def test_supervised_scale_invariant_log_loss(params: LossParams) -> None:
    gt = torch.rand(2, 1, 8, 8) * 5 + 1
    gt[0, 0, :4] = 0.0  # no measurement
    pred = gt.clone()
    pred[gt == 0] = 123.0  # ignored
    assert float(scale_invariant_log_loss(pred.clamp(min=0.1), gt, 0.5)) == pytest.approx(
        0.0, abs=1e-6
    )
    c = 2.0
    scaled = torch.where(gt > 0, gt * c, torch.ones_like(gt))
    assert float(scale_invariant_log_loss(scaled, gt, 1.0)) == pytest.approx(0.0, abs=1e-5)
    assert float(scale_invariant_log_loss(scaled, gt, 0.5)) == pytest.approx(0.5 * math.log(c) ** 2)
    terms = supervised_loss([scaled], gt, params)
    assert terms.valid_pixels == 128 - 32 and terms.degenerate_terms == 0
    empty = supervised_loss([scaled], torch.zeros_like(gt), params)
    assert empty.degenerate_terms == 1 and float(empty.total) == 0.0
    # against numpy
    g, pr = gt[gt > 0].numpy().astype(np.float64), (scaled * 1.3 + 0.2)[gt > 0].numpy()
    d = np.log(pr) - np.log(g)
    expected = (d**2).mean() - 0.5 * d.mean() ** 2
    got = float(scale_invariant_log_loss(scaled * 1.3 + 0.2, gt, 0.5))
    assert got == pytest.approx(expected, rel=1e-5)
