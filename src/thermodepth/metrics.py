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

The fitted scale ``s`` is unconstrained, so it can be negative: a prediction that moves
*backwards* is flipped onto the GT and scores an ATE near 0 (measured: an inverted trajectory
scores 0.0003 against 0.026 for a static camera on indoor_val1). :func:`fit_snippet` therefore also
returns ``s`` and the ATE with ``s`` constrained to ``>= 0`` (a reversed snippet then scores no
better than no motion at all), and :func:`snippet_summary` the fraction of negative scales.

Full trajectories: :func:`umeyama_alignment` (Umeyama 1991, Sim(3) or SE(3)) and
:func:`align_trajectory`.

Baselines that a learned model must beat (computed from GT of the *training* split only):

* :func:`layout_prior` — the per-row median of the training GT depth, an image-free depth map
  scored through :func:`depth_errors` like the network (per-image median scaling);
* :func:`mean_rigid_motion` — the mean consecutive-frame relative pose of the training split,
  the step of the constant-velocity pose baseline (see :mod:`thermodepth.predict`).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from typing import NamedTuple, Protocol

import cv2
import numpy as np

from thermodepth.metric_keys import DEPTH_METRIC_KEYS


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


class SnippetFit(NamedTuple):
    """Errors of one snippet (:func:`fit_snippet`)."""

    ate: float
    """``‖gt_t − s·pred_t‖_F / L`` with the least-squares scale ``s`` (SfMLearner's ATE)."""
    re: float
    """``Σ_i angle(gt_R_i · pred_R_i⁻¹) / L`` in radians."""
    scale: float
    """The fitted ``s``; negative when the predicted translations point against the GT."""
    ate_nonneg: float
    """The ATE with ``s`` constrained to ``>= 0``: equals :attr:`ate` when ``s >= 0``, else the
    ATE of ``s = 0`` (no motion, ``‖gt_t‖_F / L``), the best a reversed prediction may score."""


def fit_snippet(gt: np.ndarray, pred: np.ndarray) -> SnippetFit:
    """ATE, RE and the fitted scale of one snippet (SfMLearner's 5-frame evaluation).

    Args:
        gt: ``[L, 3, 4]`` GT poses relative to the snippet's first frame (``first_T_i``).
        pred: ``[L, 3, 4]`` predicted poses, same convention (scale arbitrary).

    Returns:
        :class:`SnippetFit`; the least-squares scale is ``s = Σ gt_t·pred_t / Σ pred_t²``
        (0 when the predicted translations are all zero).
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
    ate_nonneg = ate if scale >= 0 else float(np.linalg.norm(gt_t.reshape(-1))) / length
    re = sum(
        rotation_angle(g[:, :3] @ np.linalg.inv(p[:, :3])) for g, p in zip(gt, pred, strict=True)
    )
    return SnippetFit(ate, float(re) / length, scale, ate_nonneg)


def pose_errors(gt: np.ndarray, pred: np.ndarray) -> tuple[float, float]:
    """ATE and RE of one snippet (SfMLearner's 5-frame evaluation).

    Args:
        gt: ``[L, 3, 4]`` GT poses relative to the snippet's first frame (``first_T_i``).
        pred: ``[L, 3, 4]`` predicted poses, same convention (scale arbitrary).

    Returns:
        ``(ate, re)``: ``ate = ‖gt_t − s·pred_t‖_F / L`` with the least-squares scale
        ``s = Σ gt_t·pred_t / Σ pred_t²`` (0 when the predicted translations are all zero);
        ``re = Σ_i angle(gt_R_i · pred_R_i⁻¹) / L`` in radians (summed over all L frames, as
        upstream, then divided by L). :func:`fit_snippet` also returns ``s``.

    Example:
        >>> gt = np.tile(np.hstack([np.eye(3), np.zeros((3, 1))]), (2, 1, 1))
        >>> gt[1, 0, 3] = 1.0
        >>> pred = gt.copy(); pred[1, 0, 3] = 0.5
        >>> pose_errors(gt, pred)
        (0.0, 0.0)
    """
    fit = fit_snippet(gt, pred)
    return fit.ate, fit.re


def snippet_summary(pairs: Iterable[tuple[np.ndarray, np.ndarray]]) -> dict[str, float]:
    """Mean ± std of the snippet errors of ``(gt [L, 3, 4], pred [L, 3, 4])`` pairs.

    Returns:
        ``{"n_snippets", "ate_mean", "ate_std", "re_mean", "re_std", "ate_nonneg_mean",
        "negative_scale_fraction"}`` — std is the population std (upstream's
        ``errors.std(0)``); ``ate_nonneg_mean`` the mean :attr:`SnippetFit.ate_nonneg`;
        ``negative_scale_fraction`` the share of snippets whose fitted scale is ``< 0`` (their
        ATE was bought by flipping the prediction). NaN means when there is no snippet.
    """
    fits = [fit_snippet(gt, pred) for gt, pred in pairs]
    if not fits:
        nan = float("nan")
        keys = ("ate_mean", "ate_std", "re_mean", "re_std", "ate_nonneg_mean")
        return {"n_snippets": 0, **dict.fromkeys(keys, nan), "negative_scale_fraction": nan}
    ate = np.array([f.ate for f in fits])
    re = np.array([f.re for f in fits])
    return {
        "n_snippets": len(fits),
        "ate_mean": float(np.mean(ate)),
        "ate_std": float(np.std(ate)),
        "re_mean": float(np.mean(re)),
        "re_std": float(np.std(re)),
        "ate_nonneg_mean": float(np.mean([f.ate_nonneg for f in fits])),
        "negative_scale_fraction": float(np.mean([f.scale < 0 for f in fits])),
    }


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
    Umeyama Sim(3) fit over the whole trajectory (scale 0, every position at the GT centroid,
    when the prediction never moves).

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
        if np.allclose(pred, pred[0], rtol=0.0, atol=0.0):
            # a prediction that never moves has no shape to fit: the best similarity is scale 0,
            # every position at the GT centroid (as "scale" falls back to s = 0)
            aligned = np.broadcast_to(gt.mean(axis=0), gt.shape).copy()
        else:
            scale, rot, trans = umeyama_alignment(pred, gt, with_scale=True)
            aligned = scale * pred @ rot.T + trans
    else:
        raise ValueError(f"align_trajectory: method must be 'scale' or 'sim3', got {method!r}")
    rmse = float(np.sqrt(np.mean(np.sum((aligned - gt) ** 2, axis=1))))
    return aligned, rmse


# --- baselines --------------------------------------------------------------------------------
def project_to_rotation(matrix: np.ndarray) -> np.ndarray:
    """The rotation nearest to a 3×3 matrix in the Frobenius norm (SVD, determinant +1)."""
    matrix = np.asarray(matrix, dtype=np.float64)
    if matrix.shape != (3, 3):
        raise ValueError(f"project_to_rotation: expected [3, 3], got shape {matrix.shape}")
    u, _, vt = np.linalg.svd(matrix)
    sign = np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt)) or 1.0])
    return u @ sign @ vt


def mean_rigid_motion(transforms: np.ndarray) -> np.ndarray:
    """Mean of rigid transforms ``[M, 4, 4]`` (or ``[M, 3, 4]``) → ``[4, 4]``.

    Rotation: the chordal L2 mean (Hartley et al., "Rotation averaging", IJCV 2013), the rotation
    minimizing ``Σ_i ‖R − R_i‖_F²`` — the arithmetic mean of the matrices projected back onto
    SO(3). It is well defined for any set of rotations (a mean of Euler angles or of 6-vectors
    depends on the parametrization and wraps at ±π); for the small per-frame rotations of a
    video it agrees with the mean axis-angle vector to second order. Translation: the arithmetic
    mean of the ``t_i`` (each expressed in its own step's frame, as the relative poses are).

    Raises:
        ValueError: no transform, bad shape, NaN.
    """
    transforms = _as_float_array("mean_rigid_motion: transforms", transforms, 3)
    if transforms.shape[0] < 1 or transforms.shape[1:] not in ((3, 4), (4, 4)):
        raise ValueError(
            f"mean_rigid_motion: expected [M, 4, 4] or [M, 3, 4] with M >= 1, got "
            f"{transforms.shape}"
        )
    out = np.eye(4)
    out[:3, :3] = project_to_rotation(transforms[:, :3, :3].mean(axis=0))
    out[:3, 3] = transforms[:, :3, 3].mean(axis=0)
    return out


class DepthSource(Protocol):
    """What :func:`layout_prior` reads: a sequence of GT depth maps (e.g. a ProcessedSequence)."""

    def __len__(self) -> int: ...

    def read_depth(self, i: int) -> np.ndarray: ...


# Pass-1 histogram bins per row of :func:`layout_prior` (linear over the valid range). The result
# is exact whatever the number; it only bounds the values kept in pass 2 (those of ≤ 2 bins).
_PRIOR_BINS = 4096


def _valid_rows_values(
    depth: np.ndarray, shape: tuple[int, int] | None, min_depth: float, max_depth: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(row index, value, histogram bin) of the valid pixels of one GT map ``[H, W]``."""
    depth = np.asarray(depth)
    if depth.ndim != 2 or (shape is not None and depth.shape != shape):
        raise ValueError(
            f"layout_prior: GT depth maps must all be [H, W] of one size, got {depth.shape} "
            f"after {shape}"
        )
    rows, cols = np.nonzero((depth > min_depth) & (depth < max_depth))
    values = depth[rows, cols].astype(np.float64)
    bins = ((values - min_depth) / (max_depth - min_depth) * _PRIOR_BINS).astype(np.int64)
    return rows, values, np.clip(bins, 0, _PRIOR_BINS - 1)


def _depth_maps(sequences: Sequence[DepthSource]) -> Iterable[np.ndarray]:
    for seq in sequences:
        for i in range(len(seq)):
            yield seq.read_depth(i)


def layout_prior(
    sequences: Sequence[DepthSource], min_depth: float, max_depth: float
) -> np.ndarray:
    """The image-free depth baseline: the per-row median of the GT depth of ``sequences``.

    For each image row, the median over every frame and column of the valid GT pixels
    (``min_depth < gt < max_depth``, the validity rule of :func:`depth_errors`; 0 = no
    measurement), at the GT's own resolution (the evaluation resolution). It captures "floor
    near the bottom, far things at the horizon" and nothing about the image: a network that does
    not beat it has learned no image-dependent depth. A row without any valid pixel takes the
    value linearly interpolated between the nearest rows that have one (constant beyond the
    first/last). Scored like the network: per-image median scaling in :func:`depth_errors`.

    The median is exact (``np.median`` of all the row's valid values) without holding every
    frame in memory: pass 1 counts each row's values in :data:`_PRIOR_BINS` bins and finds the
    bins of the two middle order statistics; pass 2 keeps only the values of those bins.

    Args:
        sequences: the training split's sequences (``len`` and ``read_depth(i) -> [H, W]``).
        min_depth, max_depth: the valid GT range (the scene's eval caps).

    Returns:
        float64 ``[H, W]`` depth, constant along each row.

    Raises:
        NoValidPixelsError: no valid GT pixel in any frame; ValueError: no frame, maps of
            different sizes.

    Example:
        >>> class Seq:
        ...     def __len__(self): return 2
        ...     def read_depth(self, i): return np.array([[1.0, 0.0], [2.0, 4.0 + i]])
        >>> layout_prior([Seq()], 1e-3, 10.0)
        array([[1., 1.],
               [3., 3.]])
    """
    if not 0 <= min_depth < max_depth:
        raise ValueError(
            f"layout_prior: need 0 <= min_depth < max_depth, got {min_depth}, {max_depth}"
        )
    shape: tuple[int, int] | None = None
    counts = np.zeros(0, dtype=np.int64)
    for depth in _depth_maps(sequences):  # pass 1: per-row histograms [H, bins]
        rows, _, bins = _valid_rows_values(depth, shape, min_depth, max_depth)
        if shape is None:
            shape = depth.shape
            counts = np.zeros((shape[0], _PRIOR_BINS), dtype=np.int64)
        flat = np.bincount(rows * _PRIOR_BINS + bins, minlength=counts.size)
        counts += flat.reshape(counts.shape)
    if shape is None:
        raise ValueError("layout_prior: no GT depth frames")
    n = counts.sum(axis=1)  # [H] valid values per row
    if not n.any():
        raise NoValidPixelsError(f"layout_prior: no GT pixel inside ({min_depth}, {max_depth}) m")
    # 0-based ranks of the two middle values of each row (equal for odd n), and their bins
    ranks = np.stack([(n - 1) // 2, n // 2], axis=1)  # [H, 2]
    cum = np.cumsum(counts, axis=1)
    first_bin = (cum <= ranks[:, :1]).sum(axis=1)  # the first bin whose cumulative count > rank
    last_bin = (cum <= ranks[:, 1:]).sum(axis=1)
    before = np.where(first_bin > 0, cum[np.arange(shape[0]), np.maximum(first_bin - 1, 0)], 0)
    kept_rows, kept_values = [], []
    for depth in _depth_maps(sequences):  # pass 2: the values of the middle bins only
        rows, values, bins = _valid_rows_values(depth, shape, min_depth, max_depth)
        keep = (bins >= first_bin[rows]) & (bins <= last_bin[rows])
        kept_rows.append(rows[keep])
        kept_values.append(values[keep])
    rows, values = np.concatenate(kept_rows), np.concatenate(kept_values)
    order = np.lexsort((values, rows))  # by row, then by value
    rows, values = rows[order], values[order]
    has = np.flatnonzero(n > 0)
    start = np.searchsorted(rows, has)[:, None]  # each row's first kept value
    middle = values[start + ranks[has] - before[has, None]]  # [rows with GT, 2]
    filled = np.interp(np.arange(shape[0]), has, middle.mean(axis=1))
    return np.repeat(filled[:, None], shape[1], axis=1)
