"""Tests for thermodepth.metrics: hand-computed cases, invariants, independent recomputations."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from thermodepth.metrics import (
    DEPTH_METRIC_KEYS,
    NoValidPixelsError,
    align_trajectory,
    depth_errors,
    fit_snippet,
    layout_prior,
    mean_depth_errors,
    mean_rigid_motion,
    pose_errors,
    project_to_rotation,
    resize_depth,
    rotation_angle,
    snippet_summary,
    umeyama_alignment,
)


def _rot(axis: tuple[float, float, float], angle: float) -> np.ndarray:
    vec = np.asarray(axis, dtype=np.float64)
    vec = vec / np.linalg.norm(vec) * angle
    rot, _ = cv2.Rodrigues(vec)
    return rot


def _pose(rot: np.ndarray, trans: tuple[float, float, float]) -> np.ndarray:
    return np.hstack([rot, np.asarray(trans, dtype=np.float64)[:, None]])


# --- depth ------------------------------------------------------------------------------------


def test_depth_errors_hand_computed() -> None:
    # valid GT [2, 4, 8] (0 is no measurement); pred [1, 2, 2] → ratio 4/2 = 2, scaled [2, 4, 4]
    gt = np.array([[2.0, 4.0], [0.0, 8.0]])
    pred = np.array([[1.0, 2.0], [5.0, 2.0]])
    e = depth_errors(gt, pred, 1e-3, 10.0)
    assert e["ratio"] == pytest.approx(2.0)
    assert e["abs_rel"] == pytest.approx((0 + 0 + 4 / 8) / 3)
    assert e["sq_rel"] == pytest.approx((16 / 8) / 3)
    assert e["rmse"] == pytest.approx(math.sqrt(16 / 3))
    assert e["rmse_log"] == pytest.approx(math.sqrt(math.log(2) ** 2 / 3))
    # ratios max(gt/pred, pred/gt) = [1, 1, 2]: 2 fails 1.25, 1.5625 and 1.953125
    assert (e["a1"], e["a2"], e["a3"]) == pytest.approx((2 / 3, 2 / 3, 2 / 3))
    assert set(e) == {*DEPTH_METRIC_KEYS, "ratio"}


def test_depth_errors_perfect_up_to_scale_is_zero() -> None:
    rng = np.random.default_rng(0)
    gt = rng.uniform(0.5, 9.0, size=(6, 7))
    e = depth_errors(gt, gt / 3.7, 1e-3, 10.0)
    assert e["ratio"] == pytest.approx(3.7)
    for key in ("abs_rel", "sq_rel", "rmse", "rmse_log"):
        assert e[key] == pytest.approx(0.0, abs=1e-12)
    assert (e["a1"], e["a2"], e["a3"]) == (1.0, 1.0, 1.0)


def test_depth_errors_valid_range_is_exclusive_and_clamps_prediction() -> None:
    # GT 10.0 equals max_depth → invalid; GT 12 above → invalid. Valid: [1, 3, 5].
    gt = np.array([[1.0, 3.0, 5.0, 10.0, 12.0]])
    pred = np.array([[1.0, 3.0, 500.0, 1.0, 1.0]])
    e = depth_errors(gt, pred, 1e-3, 10.0)
    assert e["ratio"] == pytest.approx(1.0)  # medians 3 and 3
    # 500 is clamped to 10: abs_rel = (10 - 5) / 5 / 3
    assert e["abs_rel"] == pytest.approx(1.0 / 3)
    assert e["rmse"] == pytest.approx(math.sqrt(25 / 3))


def test_resize_is_in_inverse_depth() -> None:
    # disparities [1, 3] upsampled ×2 with OpenCV's half-pixel bilinear: [1, 1.5, 2.5, 3]
    pred = np.array([[1.0, 1.0 / 3.0]])
    expected = 1.0 / np.array([[1.0, 1.5, 2.5, 3.0]])
    np.testing.assert_allclose(resize_depth(pred, 1, 4), expected, rtol=1e-6)
    # the metric uses that resize: a GT equal to it (up to scale) gives zero error
    e = depth_errors(expected * 2.0, pred, 1e-3, 10.0)
    assert e["abs_rel"] == pytest.approx(0.0, abs=1e-6)
    assert e["ratio"] == pytest.approx(2.0, rel=1e-6)


def test_depth_errors_independent_recomputation() -> None:
    rng = np.random.default_rng(1)
    gt = rng.uniform(0.0, 12.0, size=(8, 9))
    pred = rng.uniform(0.2, 4.0, size=(8, 9))
    e = depth_errors(gt, pred, 0.5, 10.0)
    # recompute pixel by pixel in plain Python
    pairs = [(g, p) for g, p in zip(gt.ravel(), pred.ravel(), strict=True) if 0.5 < g < 10.0]
    gts = sorted(g for g, _ in pairs)
    preds = sorted(p for _, p in pairs)
    n = len(pairs)

    def median(v: list[float]) -> float:
        return v[n // 2] if n % 2 else 0.5 * (v[n // 2 - 1] + v[n // 2])

    ratio = median(gts) / median(preds)
    scaled = [(g, min(max(p * ratio, 0.5), 10.0)) for g, p in pairs]
    assert e["ratio"] == pytest.approx(ratio)
    assert e["abs_rel"] == pytest.approx(sum(abs(g - p) / g for g, p in scaled) / n)
    assert e["sq_rel"] == pytest.approx(sum((g - p) ** 2 / g for g, p in scaled) / n)
    assert e["rmse"] == pytest.approx(math.sqrt(sum((g - p) ** 2 for g, p in scaled) / n))
    assert e["rmse_log"] == pytest.approx(
        math.sqrt(sum((math.log(g) - math.log(p)) ** 2 for g, p in scaled) / n)
    )
    assert e["a1"] == pytest.approx(sum(max(g / p, p / g) < 1.25 for g, p in scaled) / n)


@pytest.mark.parametrize(
    ("gt", "pred", "match"),
    [
        (np.ones((2, 2, 1)), np.ones((2, 2)), "dimensions"),
        (np.ones((2, 2)), np.array([[1.0, np.nan], [1.0, 1.0]]), "NaN"),
        (np.array([[1.0, np.nan], [1.0, 1.0]]), np.ones((2, 2)), "NaN"),
        (np.ones((2, 2)), np.array([[1.0, 0.0], [1.0, 1.0]]), "> 0"),
        (np.ones((2, 2)), np.array([[1.0, np.inf], [1.0, 1.0]]), "finite"),
    ],
)
def test_depth_errors_rejects_bad_input(gt: np.ndarray, pred: np.ndarray, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        depth_errors(gt, pred, 1e-3, 10.0)


def test_depth_errors_no_valid_pixels_and_bad_range() -> None:
    with pytest.raises(NoValidPixelsError):
        depth_errors(np.zeros((3, 3)), np.ones((3, 3)), 1e-3, 10.0)
    with pytest.raises(ValueError, match="min_depth"):
        depth_errors(np.ones((3, 3)), np.ones((3, 3)), 10.0, 1.0)


def test_mean_depth_errors_ratio_statistics() -> None:
    rows = [
        dict.fromkeys(DEPTH_METRIC_KEYS, float(i)) | {"ratio": r} for i, r in enumerate([1, 2, 4])
    ]
    out = mean_depth_errors(rows)
    assert out["abs_rel"] == pytest.approx(1.0)
    assert out["n_images"] == 3
    assert out["ratio_median"] == pytest.approx(2.0)
    # monodepth2: std(ratios / median) = std([0.5, 1, 2])
    assert out["ratio_std"] == pytest.approx(
        math.sqrt(((0.5 - 7 / 6) ** 2 + (1 - 7 / 6) ** 2 + (2 - 7 / 6) ** 2) / 3)
    )
    with pytest.raises(ValueError):
        mean_depth_errors([])


# --- pose -------------------------------------------------------------------------------------


def _random_snippet(rng: np.random.Generator, length: int) -> np.ndarray:
    poses = [_pose(np.eye(3), (0.0, 0.0, 0.0))]
    for _ in range(length - 1):
        rot = _rot(tuple(rng.normal(size=3)), rng.uniform(0.01, 0.3))
        poses.append(_pose(rot, tuple(rng.normal(size=3))))
    return np.stack(poses)


def test_pose_errors_perfect_up_to_scale_is_zero() -> None:
    gt = _random_snippet(np.random.default_rng(2), 5)
    pred = gt.copy()
    pred[:, :, 3] *= 0.013  # pose network translations have an arbitrary scale
    ate, re = pose_errors(gt, pred)
    assert ate == pytest.approx(0.0, abs=1e-12)
    assert re == pytest.approx(0.0, abs=1e-7)


def test_pose_errors_hand_computed_ate() -> None:
    eye = np.eye(3)
    # gt t1 = (2, 0, 0), pred t1 = (1, 1, 0): s = 2 / 2 = 1, residual (1, -1, 0), ‖·‖ = √2, L = 2
    gt = np.stack([_pose(eye, (0, 0, 0)), _pose(eye, (2, 0, 0))])
    pred = np.stack([_pose(eye, (0, 0, 0)), _pose(eye, (1, 1, 0))])
    ate, re = pose_errors(gt, pred)
    assert ate == pytest.approx(math.sqrt(2) / 2)
    assert re == pytest.approx(0.0)
    # orthogonal prediction: s = 0, ATE = ‖gt‖ / L
    pred[1, :, 3] = (0, 3, 0)
    assert pose_errors(gt, pred)[0] == pytest.approx(2 / 2)


def test_pose_errors_scale_is_least_squares() -> None:
    rng = np.random.default_rng(3)
    gt = _random_snippet(rng, 5)
    pred = _random_snippet(rng, 5)
    ate, _ = pose_errors(gt, pred)
    # independent: ATE(s) = ‖gt − s·pred‖ / L minimised over a fine grid of s
    grid = np.linspace(-3, 3, 60001)
    res = gt[None, :, :, 3] - grid[:, None, None] * pred[None, :, :, 3]
    best = np.sqrt((res**2).sum(axis=(1, 2))).min() / 5
    assert ate == pytest.approx(best, rel=1e-6)


def test_pose_errors_known_rotation_offsets() -> None:
    rng = np.random.default_rng(4)
    gt = _random_snippet(rng, 5)
    angles = [0.0, 0.1, 0.2, 0.05, 0.4]
    pred = gt.copy()
    for i, a in enumerate(angles):
        # pred_R = offsetᵀ · gt_R → gt_R · pred_R⁻¹ = gt_R · gt_Rᵀ · offset = offset (angle a)
        offset = _rot(tuple(rng.normal(size=3)), a)
        pred[i, :, :3] = offset.T @ gt[i, :, :3]
    _, re = pose_errors(gt, pred)
    # SfMLearner: sum of the angles over all L frames, divided by L
    assert re == pytest.approx(sum(angles) / 5, rel=1e-9)


def test_rotation_angle_matches_arccos_and_handles_pi() -> None:
    rng = np.random.default_rng(5)
    for _ in range(20):
        angle = rng.uniform(0.0, 3.0)
        rot = _rot(tuple(rng.normal(size=3)), angle)
        assert rotation_angle(rot) == pytest.approx(angle, abs=1e-9)
        independent = math.acos(max(-1.0, min(1.0, (np.trace(rot) - 1) / 2)))
        assert rotation_angle(rot) == pytest.approx(independent, abs=1e-6)
    assert rotation_angle(np.diag([1.0, -1.0, -1.0])) == pytest.approx(math.pi)


@pytest.mark.parametrize(
    ("gt", "pred", "match"),
    [
        (np.zeros((5, 4, 4)), np.zeros((5, 4, 4)), r"\[L, 3, 4\]"),
        (np.zeros((5, 3, 4)), np.zeros((4, 3, 4)), "differ"),
        (np.zeros((5, 3, 4)), np.full((5, 3, 4), np.nan), "NaN"),
        (np.zeros((3, 4)), np.zeros((3, 4)), "dimensions"),
    ],
)
def test_pose_errors_rejects_bad_input(gt: np.ndarray, pred: np.ndarray, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        pose_errors(gt, pred)


# --- trajectories -----------------------------------------------------------------------------


def test_umeyama_recovers_similarity() -> None:
    rng = np.random.default_rng(6)
    src = rng.normal(size=(30, 3))
    rot = _rot((0.3, -1.0, 0.5), 1.1)
    dst = 2.5 * src @ rot.T + np.array([1.0, -2.0, 3.0])
    s, r, t = umeyama_alignment(src, dst)
    assert s == pytest.approx(2.5)
    np.testing.assert_allclose(r, rot, atol=1e-10)
    np.testing.assert_allclose(t, [1.0, -2.0, 3.0], atol=1e-10)
    s1, _, _ = umeyama_alignment(src, dst, with_scale=False)
    assert s1 == 1.0


def test_umeyama_returns_a_rotation_for_mirrored_data() -> None:
    rng = np.random.default_rng(7)
    src = rng.normal(size=(20, 3))
    dst = src * np.array([1.0, 1.0, -1.0])  # a reflection: best proper rotation, det = +1
    _, r, _ = umeyama_alignment(src, dst)
    assert np.linalg.det(r) == pytest.approx(1.0)
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-10)


def test_align_trajectory_scale_and_sim3() -> None:
    rng = np.random.default_rng(8)
    gt = np.cumsum(rng.normal(size=(15, 3)), axis=0)
    scaled = (gt - gt[0]) * 0.1 + 7.0  # same shape, other scale and origin
    aligned, rmse = align_trajectory(gt, scaled, "scale")
    assert rmse == pytest.approx(0.0, abs=1e-10)
    np.testing.assert_allclose(aligned, gt, atol=1e-10)
    rot = _rot((1.0, 2.0, 3.0), 0.7)
    moved = 0.3 * gt @ rot.T + 4.0
    _, rmse_scale = align_trajectory(gt, moved, "scale")
    _, rmse_sim3 = align_trajectory(gt, moved, "sim3")
    assert rmse_sim3 == pytest.approx(0.0, abs=1e-9)
    assert rmse_scale > 0.1  # a rotated trajectory cannot be fixed by a scale alone
    with pytest.raises(ValueError, match="method"):
        align_trajectory(gt, moved, "affine")


# --- negative ATE scale -----------------------------------------------------------------------


def _snippet(translations: np.ndarray, angles: np.ndarray) -> np.ndarray:
    return np.stack(
        [_pose(_rot((0, 1, 0), a), tuple(t)) for t, a in zip(translations, angles, strict=True)]
    )


def test_fit_snippet_reversed_translation_has_negative_scale() -> None:
    t = np.array([[0.0, 0, 0], [0.1, 0, 0.2], [0.2, 0, 0.4], [0.3, 0, 0.6]])
    angles = np.array([0.0, 0.01, 0.02, 0.03])
    gt = _snippet(t, angles)
    reversed_ = _snippet(-0.5 * t, -angles)
    fit = fit_snippet(gt, reversed_)
    assert fit.scale == pytest.approx(-2.0)
    assert fit.ate == pytest.approx(0.0, abs=1e-12)  # the flip makes it "perfect" ...
    assert fit.ate_nonneg == pytest.approx(np.linalg.norm(t) / 4)  # ... not with s >= 0
    assert fit.re == pytest.approx(2 * angles.sum() / 4)  # rotation errors double
    assert pose_errors(gt, reversed_) == (fit.ate, fit.re)
    same = fit_snippet(gt, _snippet(3.0 * t, angles))
    assert same.scale == pytest.approx(1 / 3) and same.ate_nonneg == same.ate


def test_snippet_summary_counts_negative_scales() -> None:
    t = np.array([[0.0, 0, 0], [0.0, 0, 1.0], [0.0, 0, 2.0]])
    zero = np.zeros(3)
    gt = _snippet(t, zero)
    pairs = [(gt, _snippet(t, zero)), (gt, _snippet(-t, zero)), (gt, _snippet(0 * t, zero))]
    out = snippet_summary(pairs)
    assert out["n_snippets"] == 3
    assert out["negative_scale_fraction"] == pytest.approx(1 / 3)  # scale 0 is not negative
    assert out["ate_mean"] == pytest.approx((0 + 0 + math.sqrt(5) / 3) / 3)
    assert out["ate_nonneg_mean"] == pytest.approx(2 * math.sqrt(5) / 3 / 3)
    assert out["ate_std"] == pytest.approx(np.std([0, 0, math.sqrt(5) / 3]))
    assert snippet_summary([])["n_snippets"] == 0


# --- baselines --------------------------------------------------------------------------------


def test_mean_rigid_motion_is_the_chordal_mean() -> None:
    axis = (0.3, 1.0, -0.2)
    steps = np.tile(np.eye(4), (2, 1, 1))
    steps[0, :3, :3], steps[1, :3, :3] = _rot(axis, 0.10), _rot(axis, 0.04)
    steps[0, :3, 3], steps[1, :3, 3] = [1.0, 0.0, 2.0], [0.0, -1.0, 0.0]
    mean = mean_rigid_motion(steps)
    # about one axis the chordal mean is the rotation by the mean angle
    np.testing.assert_allclose(mean[:3, :3], _rot(axis, 0.07), atol=1e-12)
    np.testing.assert_allclose(mean[:3, 3], [0.5, -0.5, 1.0])
    np.testing.assert_allclose(mean[3], [0, 0, 0, 1])
    # it minimizes sum ‖R − R_i‖_F² among rotations: no nearby rotation does better
    cost = lambda r: sum(np.sum((r - s[:3, :3]) ** 2) for s in steps)  # noqa: E731
    rng = np.random.default_rng(0)
    for _ in range(20):
        other = _rot(tuple(rng.normal(size=3)), 0.01) @ mean[:3, :3]
        assert cost(other) > cost(mean[:3, :3])
    same = mean_rigid_motion(np.stack([steps[0], steps[0], steps[0]])[:, :3])
    np.testing.assert_allclose(same, steps[0], atol=1e-12)
    with pytest.raises(ValueError):
        mean_rigid_motion(np.zeros((0, 4, 4)))


def test_project_to_rotation_returns_a_proper_rotation() -> None:
    reflection = np.diag([1.0, 1.0, -1.0])
    rot = project_to_rotation(reflection + 1e-3)
    np.testing.assert_allclose(rot @ rot.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(rot) == pytest.approx(1.0)


class _Frames:
    def __init__(self, depths: np.ndarray) -> None:
        self.depths = depths

    def __len__(self) -> int:
        return len(self.depths)

    def read_depth(self, i: int) -> np.ndarray:
        return self.depths[i]


def test_layout_prior_equals_numpy_median_per_row() -> None:
    rng = np.random.default_rng(3)
    h, w = 9, 7
    # ties (values rounded to 0.5 m), 0 = no measurement, values beyond the cap, an empty row
    seqs = [_Frames(np.round(rng.uniform(0.0, 12.0, size=(n, h, w)) * 2) / 2) for n in (3, 4)]
    seqs[0].depths[:, 4] = 0.0
    seqs[1].depths[:, 4] = 11.0  # row 4: nothing valid anywhere
    seqs[1].depths[:, 0, :3] = 9.999  # just inside the cap
    stack = np.concatenate([s.depths for s in seqs])
    prior = layout_prior(seqs, 1e-3, 10.0)
    assert prior.shape == (h, w) and (prior == prior[:, :1]).all()
    expected = []
    for r in range(h):
        values = stack[:, r][(stack[:, r] > 1e-3) & (stack[:, r] < 10.0)]
        expected.append(np.median(values) if values.size else np.nan)
    expected = np.array(expected)
    assert np.isnan(expected[4])
    np.testing.assert_allclose(
        prior[[0, 1, 2, 3, 5, 6, 7, 8], 0], expected[[0, 1, 2, 3, 5, 6, 7, 8]]
    )
    assert prior[4, 0] == pytest.approx((expected[3] + expected[5]) / 2)  # interpolated


def test_layout_prior_hand_computed_and_errors() -> None:
    # row 0: [1, 2, 3, 100 (beyond cap)] -> 2; row 1: [4, 6, 0 (none), 8] -> 6
    seq = _Frames(np.array([[[1.0, 2.0], [4.0, 6.0]], [[3.0, 100.0], [0.0, 8.0]]]))
    np.testing.assert_allclose(layout_prior([seq], 1e-3, 10.0), [[2.0, 2.0], [6.0, 6.0]])
    # even count: the mean of the two middle values, as np.median
    np.testing.assert_allclose(layout_prior([seq], 1e-3, 200.0)[0], [2.5, 2.5])
    with pytest.raises(NoValidPixelsError):
        layout_prior([_Frames(np.zeros((2, 3, 3)))], 1e-3, 10.0)
    with pytest.raises(ValueError, match="one size"):
        layout_prior([_Frames(np.ones((1, 2, 2))), _Frames(np.ones((1, 3, 2)))], 1e-3, 10.0)
    with pytest.raises(ValueError, match="no GT depth frames"):
        layout_prior([_Frames(np.zeros((0, 2, 2)))], 1e-3, 10.0)


def test_sim3_alignment_of_a_static_prediction() -> None:
    gt = np.array([[0.0, 0, 0], [1.0, 0, 0], [2.0, 0, 0]])
    aligned, rmse = align_trajectory(gt, np.zeros((3, 3)), "sim3")
    np.testing.assert_allclose(aligned, np.tile([1.0, 0, 0], (3, 1)))
    assert rmse == pytest.approx(math.sqrt(2 / 3))
