"""Classical two-view pose baseline of ``eval_pose``: ORB features and the essential matrix.

The paper's Table II compares with ORB-SLAM2 on thermal video. This is the closest classical
row that fits the 5-frame snippet protocol without a SLAM system: per consecutive frame pair,
OpenCV ORB keypoints (Rublee et al. 2011) on the *mapped* frames (the pair mapped as a group by
the model's own ``mapping`` method, so the baseline sees the same images as the loss),
brute-force Hamming matching with cross-check, a RANSAC essential matrix (Nistér's five-point
solver in ``cv2.findEssentialMat``) and ``cv2.recoverPose`` (cheirality check) for ``(i+1)_T_i``
with a unit-length translation. Monocular two-view geometry has no scale: every pair's step has
length 1 and the snippet's least-squares scale of the ATE (SfMLearner) fits one scale per
snippet, as for the networks.

**Failures.** A pair fails when fewer than :data:`MIN_MATCHES` cross-checked matches or fewer
than :data:`MIN_INLIERS` RANSAC inliers remain, no essential matrix is found, or no point lies
in front of both cameras.
A failed pair takes the last recovered pair's pose (the constant-velocity motion model that
ORB-SLAM's tracking also falls back on; the identity before the first success), and the share of
failed pairs is reported next to the ATE/RE (``failed_fraction``).

Example:
    >>> import numpy as np
    >>> K = np.array([[100.0, 0, 39.5], [0, 100.0, 31.5], [0, 0, 1]])
    >>> flat = np.full((3, 64, 80), 128, dtype=np.uint8)  # no texture: every pair fails
    >>> poses = orb_relative_poses(flat, K)
    >>> poses.failed.tolist(), bool((poses.relative == np.eye(4)).all())
    ([True, True], True)
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass

import cv2
import numpy as np

# ORB keypoints per frame; edge threshold and patch size 19 px (OpenCV's 31 discards a wide
# border of a 256×320 frame).
ORB_FEATURES = 1000
ORB_PATCH = 19
# A pair with fewer cross-checked matches, or fewer RANSAC inliers of the essential matrix, is a
# failure (scored by the last recovered pose).
MIN_MATCHES = 20
MIN_INLIERS = 12
# RANSAC: reprojection threshold (px, at the frames' resolution) and confidence.
RANSAC_THRESHOLD = 1.0
RANSAC_CONFIDENCE = 0.999


@dataclass(frozen=True)
class TwoViewPoses:
    """Consecutive relative poses of a sequence by :func:`orb_relative_poses`.

    Attributes:
        relative: float64 ``[N − 1, 4, 4]`` ``(i+1)_T_i`` (unit translation; where failed,
            the last recovered one).
        failed: bool ``[N − 1]``.
        matches: int ``[N − 1]`` cross-checked matches of each pair.
        inliers: int ``[N − 1]`` RANSAC inliers of the essential matrix.
    """

    relative: np.ndarray
    failed: np.ndarray
    matches: np.ndarray
    inliers: np.ndarray

    @property
    def failed_fraction(self) -> float:
        """Share of the pairs that failed (0 for no pairs)."""
        return float(self.failed.mean()) if self.failed.size else 0.0


def _features(orb: cv2.ORB, img: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
    """Keypoint positions ``[n, 2]`` (px) and descriptors ``[n, 32]`` (None when none)."""
    keypoints, descriptors = orb.detectAndCompute(img, None)
    points = np.array([k.pt for k in keypoints], dtype=np.float64).reshape(-1, 2)
    return points, descriptors


def pair_pose(
    img0: np.ndarray, img1: np.ndarray, K: np.ndarray, orb: cv2.ORB | None = None
) -> tuple[np.ndarray | None, int, int]:
    """``1_T_0`` of two uint8 frames ``[H, W]`` (None on failure), matches, inliers."""
    orb = orb if orb is not None else make_orb()
    p0, d0 = _features(orb, img0)
    p1, d1 = _features(orb, img1)
    if d0 is None or d1 is None:
        return None, 0, 0
    matcher = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True)
    matches = matcher.match(d0, d1)
    if len(matches) < MIN_MATCHES:
        return None, len(matches), 0
    a = p0[[m.queryIdx for m in matches]]
    b = p1[[m.trainIdx for m in matches]]
    try:
        E, mask = cv2.findEssentialMat(
            a, b, K, method=cv2.RANSAC, prob=RANSAC_CONFIDENCE, threshold=RANSAC_THRESHOLD
        )
    except cv2.error:  # the five-point solver's polynomial degenerates (e.g. no parallax)
        return None, len(matches), 0
    if E is None or E.shape[0] < 3:
        return None, len(matches), 0
    inliers = int(mask.sum())
    if inliers < MIN_INLIERS:
        return None, len(matches), inliers
    # Several solutions come stacked [3k, 3]: the first one is decomposed. recoverPose's count
    # only keeps points nearer than 50 baselines (far points of a short step drop out), so it
    # decides the decomposition, and the RANSAC inliers decide failure.
    in_front, R, t, _ = cv2.recoverPose(E[:3], a, b, K, mask=mask.copy())
    if in_front < 1:
        return None, len(matches), inliers
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t[:, 0]
    return T, len(matches), inliers


def make_orb() -> cv2.ORB:
    """The ORB detector of the baseline (fixed settings above)."""
    return cv2.ORB.create(nfeatures=ORB_FEATURES, edgeThreshold=ORB_PATCH, patchSize=ORB_PATCH)


def orb_relative_poses(frames: np.ndarray, K: np.ndarray) -> TwoViewPoses:
    """ORB + essential-matrix pose of every consecutive pair of ``frames``.

    Args:
        frames: uint8 ``[N, H, W]`` mapped frames in time order (``N >= 2``); pass each pair's
            own mapping as ``[2, H, W]`` groups through :func:`mapped_pair_poses` instead when
            the mapping is group-wise.
        K: ``[3, 3]`` intrinsics at ``H × W``.

    Returns:
        :class:`TwoViewPoses` of the ``N − 1`` pairs.
    """
    frames = np.asarray(frames)
    if frames.ndim != 3 or frames.dtype != np.uint8 or len(frames) < 2:
        raise ValueError(
            f"orb_relative_poses: expected uint8 frames [N >= 2, H, W], got {frames.dtype} "
            f"{frames.shape}"
        )
    return _collect(((frames[i], frames[i + 1]) for i in range(len(frames) - 1)), K)


def mapped_pair_poses(
    raws: np.ndarray, K: np.ndarray, mapper: Callable[[np.ndarray], np.ndarray]
) -> TwoViewPoses:
    """:func:`orb_relative_poses` with each consecutive raw pair mapped as its own group.

    Args:
        raws: uint16 ``[N, H, W]`` raw frames in time order.
        K: ``[3, 3]`` intrinsics at ``H × W``.
        mapper: callable raw group ``[2, H, W]`` → uint8 ``[2, H, W]`` (the training mapping,
            :class:`thermodepth.mapping.GroupMapping`).
    """
    raws = np.asarray(raws)
    if raws.ndim != 3 or len(raws) < 2:
        raise ValueError(f"mapped_pair_poses: expected raw frames [N >= 2, H, W], got {raws.shape}")

    mapped = (mapper(raws[i : i + 2]) for i in range(len(raws) - 1))
    return _collect(((m[0], m[1]) for m in mapped), K)


def _collect(pairs: Iterable[tuple[np.ndarray, np.ndarray]], K: np.ndarray) -> TwoViewPoses:
    """Pose, failure and counts of each ``(frame i, frame i+1)`` pair."""
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"two-view pose: K must be [3, 3], got {K.shape}")
    orb = make_orb()
    rel, failed, matches, inliers = [], [], [], []
    last = np.eye(4)  # the motion model of a failed pair: the last recovered pose
    for img0, img1 in pairs:
        T, n_match, n_in = pair_pose(img0, img1, K, orb)
        failed.append(T is None)
        last = last if T is None else T
        rel.append(last)
        matches.append(n_match)
        inliers.append(n_in)
    return TwoViewPoses(
        np.stack(rel), np.array(failed, dtype=bool), np.array(matches), np.array(inliers)
    )
