"""The classical two-view pose baseline (thermodepth.evaluation.two_view) on rendered views of
a textured scene with known motion, and its failure rule."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from thermodepth.evaluation.two_view import (
    MIN_MATCHES,
    mapped_pair_poses,
    orb_relative_poses,
    pair_pose,
)
from thermodepth.geometry import inverse_warp

H, W = 256, 320
K = np.array([[300.0, 0.0, (W - 1) / 2], [0.0, 300.0, (H - 1) / 2], [0.0, 0.0, 1.0]])


def _pose(yaw: float, t: tuple[float, float, float]) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    T = np.eye(4)
    T[:3, :3] = [[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]]
    T[:3, 3] = t
    return T


def _scene(seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """A corner-rich texture ``[1, 1, H, W]`` (random blocks) and a blocky depth map."""
    rng = np.random.default_rng(seed)
    blocks = rng.integers(0, 256, size=(H // 8, W // 8)).astype(np.float32)
    img = np.kron(blocks, np.ones((8, 8), dtype=np.float32))
    # far from a plane (an essential matrix needs depth variation): random 2-8 m per 32 px block
    depth = np.kron(rng.uniform(2.0, 8.0, size=(H // 32, W // 32)), np.ones((32, 32)))
    return torch.from_numpy(img)[None, None], torch.from_numpy(depth.astype(np.float32))[None, None]


def _view(ref: torch.Tensor, depth: torch.Tensor, ref_T_tgt: np.ndarray) -> np.ndarray:
    """uint8 tgt view of ``ref`` (tgt depth ``depth``) under ``ref_T_tgt`` (geometry's warp)."""
    T = torch.from_numpy(ref_T_tgt).float()[None]
    Kt = torch.from_numpy(K).float()[None]
    warped, _ = inverse_warp(ref, depth, T, Kt, padding_mode="border")
    return warped[0, 0].clamp(0, 255).round().to(torch.uint8).numpy()


@pytest.mark.parametrize(
    "truth", [_pose(0.0, (0.2, 0.0, 0.0)), _pose(0.02, (0.0, 0.0, 0.3))], ids=["side", "forward"]
)
def test_recovers_rotation_and_translation_direction_of_a_rendered_pair(
    truth: np.ndarray,
) -> None:
    """1_T_0 of (frame 0 = the view rendered under ref_T_tgt = ``truth``, frame 1 = ref): the
    rotation to 0.01 rad and the unit translation's direction to 8° (ORB keypoints sit on
    integer pixels of their pyramid level: a few degrees are the method's, not the test's);
    the inverse or a transposed convention would be off by ~180° or 2× the yaw."""
    ref, depth = _scene()
    img1 = ref[0, 0].round().to(torch.uint8).numpy()
    img0 = _view(ref, depth, truth)
    T, matches, inliers = pair_pose(img0, img1, K)
    assert T is not None and matches >= MIN_MATCHES and inliers > 100
    angle = math.acos(np.clip((np.trace(T[:3, :3].T @ truth[:3, :3]) - 1) / 2, -1, 1))
    assert angle < 0.01, angle  # rad
    assert abs(np.linalg.norm(T[:3, 3]) - 1.0) < 1e-9
    direction = truth[:3, 3] / np.linalg.norm(truth[:3, 3])
    assert T[:3, 3] @ direction > math.cos(math.radians(8.0)), T[:3, 3]


def test_a_failed_pair_takes_the_last_recovered_pose() -> None:
    ref, depth = _scene(1)
    img0 = ref[0, 0].round().to(torch.uint8).numpy()
    tgt = _view(ref, depth, _pose(-0.02, (0.1, 0.02, 0.0)))
    flat = np.full((H, W), 90, dtype=np.uint8)  # no keypoints
    poses = orb_relative_poses(np.stack([tgt, img0, flat, flat]), K)
    assert poses.failed.tolist() == [False, True, True]
    assert poses.failed_fraction == 2 / 3
    np.testing.assert_array_equal(poses.relative[1], poses.relative[0])
    np.testing.assert_array_equal(poses.relative[2], poses.relative[0])
    assert poses.matches[1] == 0 and poses.inliers[0] > 0
    first_fails = orb_relative_poses(np.stack([flat, flat, tgt]), K)
    np.testing.assert_array_equal(first_fails.relative[0], np.eye(4))  # nothing recovered yet


def test_mapped_pair_poses_maps_each_pair_as_its_own_group() -> None:
    seen: list[tuple[int, ...]] = []

    def mapper(raw: np.ndarray) -> np.ndarray:
        seen.append(tuple(int(v) for v in raw[:, 0, 0]))
        return np.clip(raw // 64, 0, 255).astype(np.uint8)

    raws = np.stack([np.full((H, W), 1000 * (i + 1), dtype=np.uint16) for i in range(4)])
    poses = mapped_pair_poses(raws, K, mapper)
    assert seen == [(1000, 2000), (2000, 3000), (3000, 4000)]
    assert poses.relative.shape == (3, 4, 4) and poses.failed.all()  # flat frames
