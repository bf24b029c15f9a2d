"""Depth and pose error metrics: the one implementation used by training validation and evaluation.

Depth (Eigen et al. 2014; conventions of the official SC-SfMLearner / ThermalMonoDepth / monodepth2
evaluation):

* a prediction of another size is resized to the GT size *in inverse depth* (bilinear on the
  disparity, as upstream resizes ``pred_disp`` before inverting);
* valid pixels are ``min_depth < gt < max_depth`` (0 = no measurement);
* per-image median scaling ``ratio = median(gt) / median(pred)`` over the valid pixels (monocular
  depth is up to scale), then the prediction is clamped to ``[min_depth, max_depth]``;
* ``abs_rel, sq_rel, rmse, rmse_log, a1, a2, a3`` over the valid pixels.

Pose (SfMLearner's ``compute_pose_error``, also in SC-SfMLearner's ``test_pose.py``): both snippets
are ``[L, 3, 4]`` poses relative to the snippet's first frame; the translation scale is the least
squares ``s = Σ gt·pred / Σ pred²``; ``ATE = ‖gt_t − s·pred_t‖_F / L`` (Frobenius norm over all
L translations, then divided by L, *not* a per-frame RMSE);
``RE = Σ_i angle(gt_R_i · pred_R_i⁻¹) / L`` — the angle is summed over all L frames (the first
one included, where it is 0) and divided by L.

Full trajectories: :func:`umeyama_alignment` (Umeyama 1991, Sim(3) or SE(3)) and
:func:`align_trajectory`.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping

import cv2
import numpy as np

DEPTH_METRIC_KEYS: tuple[str, ...] = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")
"""Eigen metrics in the paper's Table I column order (errors, then accuracies)."""


class NoValidPixelsError(ValueError):
    """The GT depth of an image has no pixel inside ``(min_depth, max_depth)``."""


def _as_float_array(name: str, value: object, ndim: int) -> np.ndarray:
    array = np.asarray(value, dtype=np.float64)
    if array.ndim != ndim:
        raise ValueError(f"{name}: expected {ndim} dimensions, got shape {array.shape}")
    if np.isnan(array).any():
        raise ValueError(f"{name}: contains NaN")
    return array


def resize_depth(depth: np.ndarray, height: int, width: int) -> np.ndarray:
    """Resize a positive depth map ``[h, w]`` to ``[height, width]`` in inverse depth.

    Upstream resizes the *disparity* bilinearly (``cv2.resize(pred_disp, (W, H))``) and inverts
    afterwards; interpolating depth directly would bias edges towards the far side.
    """
    depth = np.asarray(depth)
    if depth.ndim != 2:
        raise ValueError(f"resize_depth: expected [H, W], got shape {depth.shape}")
    if depth.shape == (height, width):
        return depth.astype(np.float64)
    disp = (1.0 / depth.astype(np.float64)).astype(np.float32)
    resized = cv2.resize(disp, (width, height), interpolation=cv2.INTER_LINEAR)
    return 1.0 / resized.astype(np.float64)


def depth_errors(
    gt: np.ndarray, pred: np.ndarray, min_depth: float, max_depth: float
) -> dict[str, float]:
    """Eigen depth errors of one image after median scaling.

    Args:
        gt: ``[H, W]`` GT z-depth in metres, 0 (or anything outside the range) = no measurement.
        pred: ``[h, w]`` predicted depth, strictly positive; resized to ``[H, W]`` in inverse
            depth when the sizes differ.
        min_depth, max_depth: the valid GT range (exclusive) and the clamp range of the scaled
            prediction (upstream: 1e-3 and 10 m indoor / 80 m outdoor).

    Returns:
        ``{"abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3", "ratio"}`` as floats;
        ``ratio`` is the median scaling factor ``median(gt) / median(pred)``.

    Raises:
        ValueError: bad shapes, NaN, non-positive prediction, bad range;
            :class:`NoValidPixelsError` when no GT pixel is valid.

    Example:
        >>> gt = np.full((4, 4), 2.0)
        >>> e = depth_errors(gt, np.full((4, 4), 1.0), 1e-3, 10.0)
        >>> e["abs_rel"], e["ratio"]
        (0.0, 2.0)
    """
    if not 0 <= min_depth < max_depth:
        raise ValueError(
            f"depth_errors: need 0 <= min_depth < max_depth, got {min_depth}, {max_depth}"
        )
    gt = _as_float_array("depth_errors: gt", gt, 2)
    pred = _as_float_array("depth_errors: pred", pred, 2)
    if not np.isfinite(pred).all() or (pred <= 0).any():
        raise ValueError("depth_errors: pred must be finite and > 0 everywhere")
    if pred.shape != gt.shape:
        pred = resize_depth(pred, gt.shape[0], gt.shape[1])
    valid = (gt > min_depth) & (gt < max_depth)
    if not valid.any():
        raise NoValidPixelsError(f"depth_errors: no GT pixel inside ({min_depth}, {max_depth}) m")
    gt_v = gt[valid]
    pred_v = pred[valid]
    ratio = float(np.median(gt_v) / np.median(pred_v))
    pred_v = np.clip(pred_v * ratio, min_depth, max_depth)

    thresh = np.maximum(gt_v / pred_v, pred_v / gt_v)
    diff = gt_v - pred_v
    return {
        "abs_rel": float(np.mean(np.abs(diff) / gt_v)),
        "sq_rel": float(np.mean(diff**2 / gt_v)),
        "rmse": float(np.sqrt(np.mean(diff**2))),
        "rmse_log": float(np.sqrt(np.mean((np.log(gt_v) - np.log(pred_v)) ** 2))),
        "a1": float(np.mean(thresh < 1.25)),
        "a2": float(np.mean(thresh < 1.25**2)),
        "a3": float(np.mean(thresh < 1.25**3)),
        "ratio": ratio,
    }


def mean_depth_errors(errors: Iterable[Mapping[str, float]]) -> dict[str, float]:
    """Average per-image :func:`depth_errors` (upstream averages images, not pixels).

    Returns the mean of each Eigen metric, plus ``ratio_median`` and ``ratio_std`` — the scale
    consistency statistics of monodepth2's evaluation: ``std(ratios / median(ratios))`` (the
    spread relative to the median, so it is comparable across scene scales) — and ``n_images``.
    """
    rows = list(errors)
    if not rows:
        raise ValueError("mean_depth_errors: no images")
    out = {k: float(np.mean([r[k] for r in rows])) for k in DEPTH_METRIC_KEYS}
    ratios = np.array([r["ratio"] for r in rows], dtype=np.float64)
    med = float(np.median(ratios))
    out["ratio_median"] = med
    out["ratio_std"] = float(np.std(ratios / med))
    out["n_images"] = len(rows)
    return out


def rotation_angle(rot: np.ndarray) -> float:
    """Rotation angle (rad, in [0, π]) of a 3×3 rotation matrix.

    SfMLearner's formula: ``atan2(‖(R01−R10, R12−R21, R02−R20)‖, tr(R) − 1)`` — both arguments
    are twice sin θ and cos θ, and atan2 is accurate near 0 and π where ``arccos`` is not.
    """
    rot = np.asarray(rot, dtype=np.float64)
    if rot.shape != (3, 3):
        raise ValueError(f"rotation_angle: expected [3, 3], got shape {rot.shape}")
    s = np.linalg.norm([rot[0, 1] - rot[1, 0], rot[1, 2] - rot[2, 1], rot[0, 2] - rot[2, 0]])
    c = np.trace(rot) - 1.0
    return float(np.arctan2(s, c))


def _check_snippet(name: str, poses: object) -> np.ndarray:
    array = _as_float_array(name, poses, 3)
    if array.shape[1:] != (3, 4) or array.shape[0] < 1:
        raise ValueError(f"{name}: expected [L, 3, 4] poses, got shape {array.shape}")
    if not np.isfinite(array).all():
        raise ValueError(f"{name}: contains inf")
    return array


def pose_errors(gt: np.ndarray, pred: np.ndarray) -> tuple[float, float]:
    """ATE and RE of one snippet (SfMLearner's 5-frame evaluation).

    Args:
        gt: ``[L, 3, 4]`` GT poses relative to the snippet's first frame (``first_T_i``).
        pred: ``[L, 3, 4]`` predicted poses, same convention (scale arbitrary).

    Returns:
        ``(ate, re)``: ``ate = ‖gt_t − s·pred_t‖_F / L`` with the least-squares scale
        ``s = Σ gt_t·pred_t / Σ pred_t²`` (0 when the predicted translations are all zero);
        ``re = Σ_i angle(gt_R_i · pred_R_i⁻¹) / L`` in radians (summed over all L frames, as
        upstream, then divided by L).

    Example:
        >>> gt = np.tile(np.hstack([np.eye(3), np.zeros((3, 1))]), (2, 1, 1))
        >>> gt[1, 0, 3] = 1.0
        >>> pred = gt.copy(); pred[1, 0, 3] = 0.5
        >>> pose_errors(gt, pred)
        (0.0, 0.0)
    """
    gt = _check_snippet("pose_errors: gt", gt)
    pred = _check_snippet("pose_errors: pred", pred)
    if gt.shape != pred.shape:
        raise ValueError(f"pose_errors: gt {gt.shape} and pred {pred.shape} differ in shape")
    length = gt.shape[0]
    gt_t, pred_t = gt[:, :, 3], pred[:, :, 3]
    denom = float(np.sum(pred_t**2))
    # A prediction with no translation at all has no scale to fit; upstream would divide by 0.
    scale = float(np.sum(gt_t * pred_t)) / denom if denom > 0 else 0.0
    ate = float(np.linalg.norm((gt_t - scale * pred_t).reshape(-1))) / length
    re = sum(
        rotation_angle(g[:, :3] @ np.linalg.inv(p[:, :3])) for g, p in zip(gt, pred, strict=True)
    )
    return ate, float(re) / length


def umeyama_alignment(
    src: np.ndarray, dst: np.ndarray, with_scale: bool = True
) -> tuple[float, np.ndarray, np.ndarray]:
    """Least-squares similarity ``dst ≈ s · R @ src + t`` (Umeyama 1991, Sim(3) or SE(3)).

    Args:
        src: ``[N, 3]`` points (e.g. predicted camera positions).
        dst: ``[N, 3]`` corresponding points (e.g. GT camera positions).
        with_scale: estimate ``s`` (Sim(3)); ``False`` fixes ``s = 1`` (SE(3)).

    Returns:
        ``(s, R [3, 3], t [3])``.
    """
    src = _as_float_array("umeyama_alignment: src", src, 2)
    dst = _as_float_array("umeyama_alignment: dst", dst, 2)
    if src.shape != dst.shape or src.shape[1] != 3:
        raise ValueError(
            f"umeyama_alignment: expected two [N, 3] arrays, got {src.shape} and {dst.shape}"
        )
    if src.shape[0] < 2:
        raise ValueError("umeyama_alignment: need at least 2 points")
    mu_src, mu_dst = src.mean(axis=0), dst.mean(axis=0)
    src_c, dst_c = src - mu_src, dst - mu_dst
    var_src = float(np.mean(np.sum(src_c**2, axis=1)))
    cov = dst_c.T @ src_c / src.shape[0]  # Umeyama's Σ_xy, Eq. (38)
    u, d, vt = np.linalg.svd(cov)
    sign = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:  # reflection → flip the smallest axis, Eq. (39)
        sign[2, 2] = -1.0
    rot = u @ sign @ vt
    if with_scale:
        if var_src <= 0:
            raise ValueError("umeyama_alignment: src points are all identical (no scale)")
        scale = float(np.trace(np.diag(d) @ sign) / var_src)  # Eq. (42)
    else:
        scale = 1.0
    trans = mu_dst - scale * rot @ mu_src
    return scale, rot, trans


def align_trajectory(
    gt_positions: np.ndarray, pred_positions: np.ndarray, method: str
) -> tuple[np.ndarray, float]:
    """Align predicted camera positions ``[N, 3]`` to GT ``[N, 3]``.

    ``method``: ``"scale"`` — both start at their first position and only the least-squares scale
    is fitted (the monocular ambiguity, the same fit as :func:`pose_errors`); ``"sim3"`` — a
    Umeyama Sim(3) fit over the whole trajectory.

    Returns:
        ``(aligned [N, 3], rmse)`` where ``rmse`` is the root mean square position error in GT
        units after alignment.
    """
    gt = _as_float_array("align_trajectory: gt_positions", gt_positions, 2)
    pred = _as_float_array("align_trajectory: pred_positions", pred_positions, 2)
    if gt.shape != pred.shape or gt.shape[1] != 3:
        raise ValueError(
            f"align_trajectory: expected two [N, 3] arrays, got {gt.shape} and {pred.shape}"
        )
    if method == "scale":
        gt_rel, pred_rel = gt - gt[0], pred - pred[0]
        denom = float(np.sum(pred_rel**2))
        scale = float(np.sum(gt_rel * pred_rel)) / denom if denom > 0 else 0.0
        aligned = gt[0] + scale * pred_rel
    elif method == "sim3":
        scale, rot, trans = umeyama_alignment(pred, gt, with_scale=True)
        aligned = scale * pred @ rot.T + trans
    else:
        raise ValueError(f"align_trajectory: method must be 'scale' or 'sim3', got {method!r}")
    rmse = float(np.sqrt(np.mean(np.sum((aligned - gt) ** 2, axis=1))))
    return aligned, rmse
