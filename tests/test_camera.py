"""Tests for thermodepth.camera: intrinsics under resize/crop/flip, (back-)projection, the cached
pixel grid, and the warp's bit-identity with an independent recomputation of the grid."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from thermodepth.camera import (
    backproject,
    centred_intrinsics,
    crop_intrinsics,
    flip_intrinsics,
    pixel_grid,
    pixels_to_grid,
    project,
    project_points,
    scale_intrinsics,
    unit_depth_rays,
)
from thermodepth.geometry import depth_consistency_warp, pose_vec2mat

# A skewed, off-centre K: every entry the functions touch differs from the others.
K_SKEW = np.array([[60.0, 1.5, 27.3], [0.0, 58.0, 19.6], [0.0, 0.0, 1.0]])
POINTS = np.array([[0.3, -0.2, 2.0], [-1.0, 0.5, 4.0], [0.05, 0.7, 1.3]])


def _uv(K: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Independent pinhole projection ``(K X)[:2] / Z``: ``[P, 2]``."""
    proj = points @ K.T
    return proj[:, :2] / proj[:, 2:]


# --- intrinsics ------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("src", "dst"), [((48, 64), (24, 32)), ((40, 56), (64, 80)), ((7, 9), (5, 13))]
)
def test_scale_then_unscale_is_the_identity(src: tuple[int, int], dst: tuple[int, int]) -> None:
    back = scale_intrinsics(scale_intrinsics(K_SKEW, src, dst), dst, src)
    np.testing.assert_allclose(back, K_SKEW, rtol=0, atol=1e-12)


@pytest.mark.parametrize(("src", "dst"), [((48, 64), (24, 32)), ((40, 56), (64, 80))])
def test_scaled_K_moves_points_by_the_resize_pixel_map(
    src: tuple[int, int], dst: tuple[int, int]
) -> None:
    # Resizing maps u -> a (u + 1/2) - 1/2 (pixel centres at integers, OpenCV's map).
    a = np.array([dst[1] / src[1], dst[0] / src[0]])
    expected = a * (_uv(K_SKEW, POINTS) + 0.5) - 0.5
    np.testing.assert_allclose(_uv(scale_intrinsics(K_SKEW, src, dst), POINTS), expected)


def test_scale_intrinsics_analytic_and_focal() -> None:
    K = np.array([[100.0, 2.0, 31.5], [0.0, 90.0, 23.5], [0.0, 0.0, 1.0]])
    K2 = scale_intrinsics(K, (48, 64), (24, 16))
    np.testing.assert_allclose(K2[0], [25.0, 0.5, (31.5 + 0.5) * 0.25 - 0.5])
    np.testing.assert_allclose(K2[1], [0.0, 45.0, (23.5 + 0.5) * 0.5 - 0.5])
    np.testing.assert_array_equal(K2[2], [0, 0, 1])
    np.testing.assert_allclose(scale_intrinsics(K, (48, 64), (48, 64)), K)
    with pytest.raises(ValueError, match="3, 3"):
        scale_intrinsics(np.eye(4), (1, 1), (1, 1))
    with pytest.raises(ValueError, match="positive"):
        scale_intrinsics(K, (0, 64), (24, 16))


def test_crop_of_a_known_K() -> None:
    K = centred_intrinsics(10.0, 8, 12)  # principal point (5.5, 3.5)
    np.testing.assert_array_equal(
        crop_intrinsics(K, 2, 1), [[10.0, 0.0, 3.5], [0.0, 10.0, 2.5], [0.0, 0.0, 1.0]]
    )
    # Every point lands (x0, y0) pixels up-left of where it was.
    np.testing.assert_allclose(
        _uv(crop_intrinsics(K_SKEW, 3, 5), POINTS), _uv(K_SKEW, POINTS) - [3, 5], atol=1e-12
    )


def test_flip_twice_is_the_identity_and_mirrors_the_scene() -> None:
    np.testing.assert_array_equal(flip_intrinsics(flip_intrinsics(K_SKEW, 56), 56), K_SKEW)
    assert flip_intrinsics(K_SKEW, 56)[0, 2] == 55 - 27.3
    # Column u moves to W - 1 - u; the flipped image sees the mirrored scene (X -> -X).
    mirrored = POINTS * [-1.0, 1.0, 1.0]
    uv, uv_flip = _uv(K_SKEW, POINTS), _uv(flip_intrinsics(K_SKEW, 56), mirrored)
    np.testing.assert_allclose(uv_flip[:, 0], 55 - uv[:, 0], atol=1e-12)
    np.testing.assert_allclose(uv_flip[:, 1], uv[:, 1], atol=1e-12)


def test_intrinsics_functions_leave_their_input_alone() -> None:
    K = K_SKEW.copy()
    scale_intrinsics(K, (4, 4), (8, 8)), crop_intrinsics(K, 1, 1), flip_intrinsics(K, 9)
    np.testing.assert_array_equal(K, K_SKEW)


# --- projection (NumPy) ----------------------------------------------------------------------
def test_principal_point_projects_to_cx_cy() -> None:
    u, v = project_points(K_SKEW, np.array([0.0, 0.0, 3.0]))
    assert (float(u), float(v)) == (K_SKEW[0, 2], K_SKEW[1, 2])
    K = torch.from_numpy(K_SKEW)[None]
    P = torch.cat([K, torch.zeros(1, 3, 1, dtype=K.dtype)], dim=2)
    pixels, z = project(torch.tensor([0.0, 0.0, 3.0], dtype=K.dtype).view(1, 3, 1, 1), P)
    assert pixels.flatten().tolist() == pytest.approx(K_SKEW[:2, 2].tolist(), rel=1e-15)
    assert float(z) == 3.0


def test_numpy_projection_matches_K_X_over_Z() -> None:
    u, v = project_points(K_SKEW, POINTS)
    np.testing.assert_allclose(np.stack([u, v], axis=1), _uv(K_SKEW, POINTS), atol=1e-12)


def test_unit_depth_rays_are_K_inverse_p_and_project_back() -> None:
    h, w = 5, 7
    rays = unit_depth_rays(K_SKEW, h, w)
    v, u = np.mgrid[0:h, 0:w]
    pix = np.stack([u, v, np.ones_like(u)], axis=-1).astype(np.float64)  # [H, W, 3]
    expected = pix @ np.linalg.inv(K_SKEW).T  # z = 1
    np.testing.assert_allclose(np.moveaxis(rays, 0, -1), expected[..., :2], atol=1e-12)
    depth = np.linspace(0.5, 9.0, h * w).reshape(h, w)
    points = np.stack([rays[0], rays[1], np.ones((h, w))], axis=-1) * depth[..., None]
    pu, pv = project_points(K_SKEW, points)
    np.testing.assert_allclose(pu, u, atol=1e-12)
    np.testing.assert_allclose(pv, v, atol=1e-12)


# --- projection (torch) ----------------------------------------------------------------------
def test_project_of_backproject_is_the_pixel_in_float64() -> None:
    b, h, w = 2, 6, 9
    K = torch.from_numpy(np.stack([K_SKEW, centred_intrinsics(20.0, h, w)]))
    depth = torch.rand(b, 1, h, w, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    depth = depth * 8 + 0.5
    points = backproject(depth, torch.linalg.inv(K))
    torch.testing.assert_close(points[:, 2:], depth, rtol=1e-12, atol=1e-12)  # z-depth
    pixels, z = project(points, torch.cat([K, torch.zeros(b, 3, 1, dtype=K.dtype)], dim=2))
    v, u = np.mgrid[0:h, 0:w]
    expected = torch.from_numpy(np.stack([u, v], axis=-1).astype(np.float64)).expand(b, h, w, 2)
    torch.testing.assert_close(pixels, expected, rtol=0, atol=1e-12)
    torch.testing.assert_close(z, depth, rtol=1e-12, atol=1e-12)


def _independent_grid(h: int, w: int, dtype: torch.dtype) -> torch.Tensor:
    """``[3, H, W]`` (u, v, 1) from Python integers, not from meshgrid/arange."""
    rows = [[[float(u) for u in range(w)] for _ in range(h)]]
    rows.append([[float(v)] * w for v in range(h)])
    rows.append([[1.0] * w for _ in range(h)])
    return torch.tensor(rows, dtype=dtype)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_pixel_grid_equals_an_independent_grid_and_is_cached(dtype: torch.dtype) -> None:
    grid = pixel_grid(5, 7, torch.device("cpu"), dtype)
    assert torch.equal(grid.homogeneous, _independent_grid(5, 7, dtype))
    assert grid.homogeneous.dtype == dtype and grid.normalize.dtype == dtype
    assert grid.normalize.tolist() == pytest.approx([2 / 6, 2 / 4], abs=1e-7)
    assert pixel_grid(5, 7, torch.device("cpu"), dtype) is grid  # built once per key
    assert pixel_grid(5, 8, torch.device("cpu"), dtype) is not grid
    assert pixel_grid(1, 1, torch.device("cpu"), dtype).normalize.tolist() == [2.0, 2.0]


def test_pixels_to_grid_sends_outer_pixel_centres_to_plus_minus_one() -> None:
    h, w = 4, 6
    corners = torch.tensor([[[[0.0, 0.0], [w - 1.0, h - 1.0]]]])
    assert pixels_to_grid(corners, h, w).tolist() == [[[[-1.0, -1.0], [1.0, 1.0]]]]


def _reference_warp(
    ref_img: torch.Tensor, tgt_depth: torch.Tensor, ref_T_tgt: torch.Tensor, K: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """The warp's arithmetic written out with an independently built pixel grid (same ops, same
    order): back-project, K [R | t], normalize for align_corners=True, bilinear sampling."""
    b, _, h, w = tgt_depth.shape
    grid = _independent_grid(h, w, tgt_depth.dtype).view(1, 3, -1)
    points = (torch.linalg.inv(K) @ grid).view(b, 3, h, w) * tgt_depth
    P = K @ ref_T_tgt[:, :3, :]
    cam = P[:, :, :3] @ points.reshape(b, 3, -1) + P[:, :, 3:]
    uv = cam[:, :2] / cam[:, 2:3].clamp(min=1e-3)
    pixels = uv.transpose(1, 2).reshape(b, h, w, 2)
    scale = torch.tensor([2.0 / (w - 1), 2.0 / (h - 1)], dtype=tgt_depth.dtype)
    sample_grid = pixels * scale - 1.0
    warped = F.grid_sample(ref_img, sample_grid, "bilinear", "zeros", align_corners=True)
    return warped, cam[:, 2:3].reshape(b, 1, h, w).clamp(min=1e-3)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_warp_is_bit_identical_to_an_independent_recomputation(dtype: torch.dtype) -> None:
    gen = torch.Generator().manual_seed(3)
    b, h, w = 2, 12, 16
    ref_img = torch.rand(b, 1, h, w, generator=gen, dtype=dtype)
    depth = torch.rand(b, 1, h, w, generator=gen, dtype=dtype) * 5 + 1
    ref_T_tgt = pose_vec2mat(torch.randn(b, 6, generator=gen, dtype=dtype) * 0.05)
    K = torch.from_numpy(np.stack([K_SKEW, centred_intrinsics(14.0, h, w)])).to(dtype)
    expected_img, expected_z = _reference_warp(ref_img, depth, ref_T_tgt, K)
    for _ in range(2):  # the first call builds the cached grid, the second reuses it
        warp = depth_consistency_warp(ref_img, depth, None, ref_T_tgt, K)
        assert torch.equal(warp.ref_img_warped, expected_img)
        assert torch.equal(warp.tgt_depth_in_ref, expected_z)


def test_grid_made_under_inference_mode_serves_training() -> None:
    h, w = 9, 11  # a size no other test uses, so the grid is first built here
    K = torch.from_numpy(centred_intrinsics(12.0, h, w)).float()[None]
    with torch.inference_mode():
        backproject(torch.ones(1, 1, h, w), torch.linalg.inv(K))
    K_inv = torch.linalg.inv(K).requires_grad_()
    depth = torch.ones(1, 1, h, w, requires_grad=True)
    backproject(depth, K_inv).sum().backward()
    assert K_inv.grad is not None and depth.grad is not None


def test_numpy_users_do_not_import_torch() -> None:
    # extract and synthesize use the NumPy half of the camera module; torch is loaded lazily.
    code = (
        "import json, sys, thermodepth.camera, thermodepth.data.extract, thermodepth.synth; "
        "print(json.dumps('torch' in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True)
    assert json.loads(out.stdout) is False
