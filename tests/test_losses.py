"""Tests for thermodepth.losses: SSIM, L_pe, masks, L_sm, compute_losses, supervised loss."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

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

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(autouse=True)
def _seed() -> None:
    torch.manual_seed(0)


@pytest.fixture
def params() -> LossParams:
    """The paper-faithful loss (Eq. 3-9 as written, with the static-pixel mask M_sp); the default
    params.yaml is the official code's signal with M_sp off, whose switches the tests below set
    explicitly where they test them."""
    return dataclasses.replace(
        load_params(ROOT / "params.yaml").loss,
        with_auto_mask=True,
        lambda_sm=0.1,
        mean_over="valid_points",
        image_normalization="unit",
        out_of_view="blend",
        smoothness="target_disparity",
        static_mask_ssim="as_pe",
    )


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


def upstream_switches(params: LossParams) -> LossParams:
    """Every loss-side switch on the official code's value (lambda_sm as its scripts)."""
    return dataclasses.replace(
        params,
        image_normalization="upstream",
        out_of_view="zero",
        smoothness="all_depth",
        static_mask_ssim="always",
        mean_over="masked_points",
        padding_mode="zeros",
        lambda_sm=0.01,
    )


def test_loss_image_normalization_reaches_l1_clamp_and_ssim(params: LossParams) -> None:
    # Constant images a (target), b (references), identity pose, equal depths: every pair term
    # is L_pe(a, b) on all pixels. Under "upstream" the terms see a' = (a − .45)/.225: here
    # |a' − b'| = 1.78 is clamped to 1, and SSIM's luminance term has means of opposite sign.
    a, b, h, w = 0.2, 0.6, 6, 8
    f64 = torch.float64
    tgt = torch.full((1, 1, h, w), a, dtype=f64)
    refs = [torch.full((1, 1, h, w), b, dtype=f64)] * 2
    depth = [torch.full((1, 1, h, w), 4.0, dtype=f64)]
    zero_pose = [torch.zeros(1, 6, dtype=f64)] * 2
    K = intrinsics(1, h, w, 10.0, f64)
    base = dataclasses.replace(params, with_auto_mask=False)  # identity: M_sp would be empty

    def expected_pe(x: float, y: float) -> float:
        s = (2 * x * y + SSIM_C1) / (x * x + y * y + SSIM_C1)
        dssim = min(max((1 - s) / 2, 0.0), 1.0)
        return base.ssim_weight * dssim + (1 - base.ssim_weight) * min(abs(x - y), 1.0)

    norm = lambda v: (v - 0.45) / 0.225  # noqa: E731
    for mode, want in (("unit", expected_pe(a, b)), ("upstream", expected_pe(norm(a), norm(b)))):
        p = dataclasses.replace(base, image_normalization=mode)
        terms = compute_losses(tgt, refs, depth, [depth, depth], zero_pose, zero_pose, K, p)
        assert float(terms.photometric) == pytest.approx(4 * want, rel=1e-9)
    assert abs(norm(a) - norm(b)) > 1.0  # the clamp did bind
    assert expected_pe(norm(a), norm(b)) > 2 * expected_pe(a, b)


def test_loss_image_normalization_reaches_smoothness_edges(params: LossParams) -> None:
    # A disparity step under an image step of 0.18: edge weight exp(−0.18) on [0, 1] images,
    # exp(−0.18 / 0.225) = exp(−0.8) on upstream's normalized ones.
    h, w, c = 4, 6, 3
    disp = torch.ones(1, 1, h, w)
    disp[..., c:] = 3.0
    img = torch.zeros(1, 1, h, w)
    img[..., c:] = 0.18
    flat = (2.0 / float(disp.mean())) / (w - 1)  # smoothness of the step without an edge
    depth = [1.0 / disp]
    pose = [torch.zeros(1, 6)]
    K = intrinsics(1, h, w, 10.0)
    for mode, weight in (("unit", math.exp(-0.18)), ("upstream", math.exp(-0.8))):
        p = dataclasses.replace(params, image_normalization=mode)
        terms = compute_losses(img, [img], depth, [depth], pose, pose, K, p)
        assert float(terms.smoothness) == pytest.approx(flat * weight, rel=1e-5)


def _numpy_edge_aware_smoothness(values: np.ndarray, img: np.ndarray) -> float:
    """Independent L_sm: mean-normalize per image, |∂x|·exp(−|∂x I|) + |∂y|·exp(−|∂y I|)."""
    v = values / (values.mean(axis=(2, 3), keepdims=True) + 1e-7)
    gx = np.abs(np.diff(v, axis=3)) * np.exp(-np.abs(np.diff(img, axis=3)).mean(1, keepdims=True))
    gy = np.abs(np.diff(v, axis=2)) * np.exp(-np.abs(np.diff(img, axis=2)).mean(1, keepdims=True))
    return float(gx.mean() + gy.mean())


def test_smoothness_all_depth_sums_depth_of_the_three_frames(params: LossParams) -> None:
    b, h, w = 2, 10, 12
    f64 = torch.float64
    imgs = [torch.rand(b, 1, h, w, dtype=f64) for _ in range(3)]
    depths = [(torch.rand(b, 1, h, w, dtype=f64) * 4 + 1).requires_grad_() for _ in range(3)]
    poses = [torch.randn(b, 6, dtype=f64) * 0.01 for _ in range(2)]
    K = intrinsics(b, h, w, 10.0, f64)

    def run(p: LossParams):
        return compute_losses(imgs[1], [imgs[0], imgs[2]], [depths[1]], [[depths[0]], [depths[2]]],
                              poses, [-q for q in poses], K, p)  # fmt: skip

    all_depth = dataclasses.replace(params, smoothness="all_depth")
    terms = run(all_depth)
    expected = sum(
        _numpy_edge_aware_smoothness(d.detach().numpy(), i.numpy())
        for d, i in zip(depths, imgs, strict=True)
    )
    assert float(terms.smoothness.detach()) == pytest.approx(expected, rel=1e-10)
    rest = terms.photometric + all_depth.lambda_gc * terms.geometric
    assert float((terms.total - rest).detach()) == pytest.approx(
        all_depth.lambda_sm * expected, rel=1e-9
    )
    grads = torch.autograd.grad(terms.smoothness, depths)
    assert all(float(g.abs().sum()) > 0 for g in grads)  # the references are smoothed too
    # paper Eq. (5): the target's disparity only; the references get no smoothness gradient
    paper = run(dataclasses.replace(params, smoothness="target_disparity"))
    expected_paper = _numpy_edge_aware_smoothness(1.0 / depths[1].detach().numpy(), imgs[1].numpy())
    assert float(paper.smoothness.detach()) == pytest.approx(expected_paper, rel=1e-10)
    grads = torch.autograd.grad(paper.smoothness, depths, allow_unused=True)
    assert grads[0] is None and grads[2] is None and float(grads[1].abs().sum()) > 0


def test_static_mask_ssim_always_uses_ssim_on_the_unwarped_side(params: LossParams) -> None:
    tgt, refs, depth, poses, _, K = shifted_group()
    noisy = depth[0] * (1 + 0.2 * torch.rand_like(depth[0]))
    base = dataclasses.replace(params, with_ssim=False, with_mask=False, mean_over="masked_points")
    from thermodepth.geometry import depth_consistency_warp

    warp = depth_consistency_warp(refs[0], noisy, depth[0], pose_vec2mat(poses[0]), K)
    l1 = (tgt - warp.ref_img_warped).abs()
    l1_unwarped = (tgt - refs[0]).abs()
    dssim_unwarped = ((1 - ssim(tgt, refs[0])) / 2).clamp(0, 1)
    pe_unwarped = base.ssim_weight * dssim_unwarped + (1 - base.ssim_weight) * l1_unwarped
    counts = {}
    for mode, reference in (("as_pe", l1_unwarped), ("always", pe_unwarped)):
        got = pair_losses(tgt, refs[0], noisy, depth[0], poses[0], K,
                          dataclasses.replace(base, static_mask_ssim=mode))  # fmt: skip
        mask = warp.valid * (l1 < reference).float()
        assert float(got.valid_pixels) == float(mask.sum())
        assert float(got.reconstruction) == pytest.approx(float((l1 * mask).sum() / mask.sum()))
        counts[mode] = float(mask.sum())
    assert counts["as_pe"] != counts["always"]
    # with SSIM on (the official recipe) the two values are the same computation
    with_ssim = dataclasses.replace(base, with_ssim=True)
    same = [pair_losses(tgt, refs[0], noisy, depth[0], poses[0], K,
                        dataclasses.replace(with_ssim, static_mask_ssim=m)).reconstruction
            for m in ("as_pe", "always")]  # fmt: skip
    assert float(same[0]) == float(same[1])


def test_upstream_switches_are_validated_and_differentiable(params: LossParams) -> None:
    with pytest.raises(ValueError, match="padding_mode"):
        dataclasses.replace(params, out_of_view="zero", padding_mode="border")
    h, w = 6, 8
    p = dataclasses.replace(upstream_switches(params), with_auto_mask=False)
    f64 = torch.float64
    tgt, ref = torch.rand(1, 1, h, w, dtype=f64), torch.rand(1, 1, h, w, dtype=f64)
    tgt_depth = (torch.rand(1, 1, h, w, dtype=f64) + 3).requires_grad_()
    ref_depth = (torch.rand(1, 1, h, w, dtype=f64) + 3).requires_grad_()
    pose = (torch.randn(1, 6, dtype=f64) * 0.01).requires_grad_()
    K = intrinsics(1, h, w, 6.0, f64)

    def fn(tgt_depth, ref_depth, pose):
        terms = compute_losses(tgt, [ref], [tgt_depth], [[ref_depth]], [pose], [-pose], K, p)
        return terms.total

    assert torch.autograd.gradcheck(fn, (tgt_depth, ref_depth, pose), eps=1e-6, atol=1e-5)


@pytest.mark.parametrize("mean_over", ["valid_points", "masked_points"])
def test_mean_count_over_shards_makes_their_mean_the_global_batch_loss(
    params: LossParams, mean_over: str
) -> None:
    """Data-parallel training: each shard divides its sums by the mean count over the shards
    (``count_reduce``), so the mean of the shards' losses and gradients is the one-batch masked
    mean; dividing by each shard's own count (the former DDP behaviour) is not."""
    p = dataclasses.replace(params, mean_over=mean_over)
    groups = [shifted_group(shift=s) for s in (1, 3)]  # other motion: other valid counts
    tgt = torch.cat([g[0] for g in groups])
    refs = [torch.cat([g[1][i] for g in groups]) for i in range(2)]
    depth0 = torch.cat([g[2][0] for g in groups]) * (1 + 0.2 * torch.rand(2, 1, 12, 32))
    poses = [torch.cat([g[3][i] for g in groups]) for i in range(2)]
    poses_inv = [torch.cat([g[4][i] for g in groups]) for i in range(2)]
    K = torch.cat([g[5] for g in groups])

    def losses(rows: slice, count_reduce=None):
        depth = depth0[rows].clone().requires_grad_(True)
        terms = compute_losses(tgt[rows], [r[rows] for r in refs], [depth], [[depth]] * 2,
                               [q[rows] for q in poses], [q[rows] for q in poses_inv],
                               K[rows], p, count_reduce)  # fmt: skip
        return terms, depth

    full, full_depth = losses(slice(0, 2))
    full.total.backward()
    shards = [slice(0, 1), slice(1, 2)]
    counts = []
    for rows in shards:  # first pass: each shard's per-term counts (what the all-reduce sums)
        losses(rows, lambda c: counts.append(c) or c)
    mean_count = (counts[0] + counts[1]) / 2
    assert not torch.equal(counts[0], counts[1])  # the shards do differ
    parts = [losses(rows, lambda c: mean_count) for rows in shards]
    for key in ("photometric", "geometric", "smoothness", "total"):
        mean = sum(getattr(t, key) for t, _ in parts) / 2
        torch.testing.assert_close(mean, getattr(full, key), rtol=1e-6, atol=0, msg=key)
    (sum(t.total for t, _ in parts) / 2).backward()
    grad = torch.cat([d.grad for _, d in parts])
    torch.testing.assert_close(grad, full_depth.grad, rtol=1e-5, atol=1e-9)
    own = [losses(rows)[0].photometric.detach() for rows in shards]  # each shard's own count
    gap = float(sum(own) / 2 - full.photometric.detach())
    assert abs(gap) > 1e-3 * float(full.photometric.detach())


def test_count_reduce_identity_changes_nothing(params: LossParams) -> None:
    tgt, refs, depth, poses, poses_inv, K = shifted_group()
    noisy = [depth[0] * (1 + 0.2 * torch.rand_like(depth[0]))]
    plain = compute_losses(tgt, refs, noisy, [noisy, noisy], poses, poses_inv, K, params)
    same = compute_losses(tgt, refs, noisy, [noisy, noisy], poses, poses_inv, K, params,
                          lambda c: c)  # fmt: skip
    torch.testing.assert_close(same.total, plain.total, rtol=1e-7, atol=0)
