"""Tests for thermodepth.geometry: analytic warps, pose round trips, masks, gradients."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from thermodepth.camera import backproject, project
from thermodepth.geometry import (
    depth_consistency_warp,
    euler2mat,
    inverse_warp,
    invert_pose_vec,
    invert_transform,
    mat2pose_vec,
    pose_vec2mat,
    relative_pose,
)

ROOT = Path(__file__).resolve().parents[1]


def intrinsics(batch: int, h: int, w: int, f: float = 50.0, dtype=torch.float32) -> torch.Tensor:
    K = torch.tensor([[f, 0.0, (w - 1) / 2], [0.0, f, (h - 1) / 2], [0.0, 0.0, 1.0]], dtype=dtype)
    return K.expand(batch, 3, 3).clone()


def translation(batch: int, tx: float = 0.0, ty: float = 0.0, tz: float = 0.0) -> torch.Tensor:
    vec = torch.zeros(batch, 6)
    vec[:, :3] = torch.tensor([tx, ty, tz])
    return pose_vec2mat(vec)


@pytest.fixture(autouse=True)
def _seed() -> None:
    torch.manual_seed(0)


def test_identity_pose_reproduces_image_with_any_depth() -> None:
    img = torch.rand(2, 3, 12, 16)
    depth = torch.rand(2, 1, 12, 16) * 10 + 0.5
    warped, valid = inverse_warp(img, depth, translation(2), intrinsics(2, 12, 16))
    torch.testing.assert_close(warped, img, atol=1e-5, rtol=0)
    assert valid.shape == (2, 1, 12, 16) and bool(valid.all())


@pytest.mark.parametrize("padding_mode", ["zeros", "border"])
def test_fronto_parallel_translation_shifts_by_f_t_over_z(padding_mode: str) -> None:
    # X_ref = X_tgt + t, so u_ref = u_tgt + f·tx/Z: here f=50, Z=5, tx=0.2 -> 2 px.
    f, z, tx, h, w = 50.0, 5.0, 0.2, 10, 16
    shift = round(f * tx / z)
    ref = torch.rand(1, 1, h, w)
    depth = torch.full((1, 1, h, w), z)
    warped, valid = inverse_warp(
        ref, depth, translation(1, tx=tx), intrinsics(1, h, w, f), padding_mode
    )
    torch.testing.assert_close(warped[..., : w - shift], ref[..., shift:], atol=1e-5, rtol=0)
    assert bool(valid[..., : w - shift].all())
    assert not bool(valid[..., w - shift :].any())


def test_vertical_subpixel_translation_interpolates_linear_ramp_exactly() -> None:
    # Bilinear sampling of a linear image is exact: warped(u, v) = ref(u, v + f·ty/Z).
    f, z, ty, h, w = 40.0, 4.0, 0.13, 12, 10
    v = torch.arange(h, dtype=torch.float32).view(1, 1, h, 1).expand(1, 1, h, w)
    ref = 0.05 * v + 0.1
    warped, valid = inverse_warp(
        ref, torch.full((1, 1, h, w), z), translation(1, ty=ty), intrinsics(1, h, w, f)
    )
    expected = 0.05 * (v + f * ty / z) + 0.1
    inside = valid.bool()
    torch.testing.assert_close(warped[inside], expected[inside], atol=1e-5, rtol=0)
    assert int(valid.sum()) == (h - math.ceil(f * ty / z)) * w


def test_projection_matches_independent_numpy() -> None:
    b, h, w = 2, 5, 7
    depth = torch.rand(b, 1, h, w) * 5 + 1
    K = intrinsics(b, h, w, f=30.0)
    vec = torch.randn(b, 6) * 0.1
    T = pose_vec2mat(vec)
    pixels, z = project(backproject(depth, torch.linalg.inv(K)), K @ T[:, :3])
    for i in range(b):
        Ki, Ti = K[i].numpy().astype(np.float64), T[i].numpy().astype(np.float64)
        for v, u in [(0, 0), (2, 3), (4, 6)]:
            p_tgt = float(depth[i, 0, v, u]) * np.linalg.inv(Ki) @ np.array([u, v, 1.0])
            p_ref = Ti[:3, :3] @ p_tgt + Ti[:3, 3]
            uv = (Ki @ p_ref)[:2] / p_ref[2]
            np.testing.assert_allclose(pixels[i, v, u].numpy(), uv, rtol=1e-4, atol=1e-4)
            np.testing.assert_allclose(float(z[i, 0, v, u]), p_ref[2], rtol=1e-5)


def test_euler2mat_is_rx_ry_rz_product() -> None:
    rx, ry, rz = 0.3, -0.5, 1.1
    cx, sx, cy, sy, cz, sz = (math.cos(rx), math.sin(rx), math.cos(ry), math.sin(ry),
                              math.cos(rz), math.sin(rz))  # fmt: skip
    Rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    Rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    R = euler2mat(torch.tensor([[rx, ry, rz]], dtype=torch.float64))[0].numpy()
    np.testing.assert_allclose(R, Rx @ Ry @ Rz, atol=1e-12)


def test_pose_vector_round_trip_and_rigidity() -> None:
    vec = torch.cat([torch.randn(16, 3), (torch.rand(16, 3) - 0.5) * 2.0], 1).double()
    T = pose_vec2mat(vec)
    torch.testing.assert_close(mat2pose_vec(T), vec, atol=1e-10, rtol=0)
    torch.testing.assert_close(mat2pose_vec(T[:, :3, :]), vec, atol=1e-10, rtol=0)
    R = T[:, :3, :3]
    eye = torch.eye(3, dtype=torch.float64).expand(16, 3, 3)
    torch.testing.assert_close(R @ R.transpose(1, 2), eye, atol=1e-12, rtol=0)
    torch.testing.assert_close(torch.linalg.det(R), torch.ones(16, dtype=torch.float64))
    torch.testing.assert_close(
        invert_transform(T) @ T, torch.eye(4, dtype=torch.float64).expand(16, 4, 4)
    )


def test_invert_pose_vec_is_the_inverse_transform() -> None:
    vec = torch.cat([torch.randn(8, 3), (torch.rand(8, 3) - 0.5) * 1.5], 1).double()
    inv = invert_pose_vec(vec)
    eye = torch.eye(4, dtype=torch.float64).expand(8, 4, 4)
    torch.testing.assert_close(pose_vec2mat(inv) @ pose_vec2mat(vec), eye, atol=1e-12, rtol=0)
    torch.testing.assert_close(invert_pose_vec(inv), vec, atol=1e-10, rtol=0)
    # pure translation: the inverse is the negated translation
    t = torch.tensor([[0.1, -0.2, 0.3, 0.0, 0.0, 0.0]], dtype=torch.float64)
    torch.testing.assert_close(invert_pose_vec(t), -t)


def test_relative_pose_maps_tgt_points_into_ref_frame() -> None:
    world_T_tgt = pose_vec2mat(torch.randn(3, 6).double())
    world_T_ref = pose_vec2mat(torch.randn(3, 6).double())[:, :3, :]  # 3x4 as in poses_T.txt
    ref_T_tgt = relative_pose(world_T_tgt, world_T_ref)
    p_tgt = torch.tensor([0.3, -1.0, 4.0, 1.0], dtype=torch.float64)
    p_world = world_T_tgt @ p_tgt
    # independent: solve world_T_ref · p_ref = p_world
    R, t = world_T_ref[:, :, :3], world_T_ref[:, :, 3]
    p_ref = torch.linalg.solve(R, (p_world[:, :3] - t).unsqueeze(-1)).squeeze(-1)
    torch.testing.assert_close((ref_T_tgt @ p_tgt)[:, :3], p_ref)


def test_points_behind_ref_camera_are_invalid() -> None:
    h, w = 6, 8
    depth = torch.full((1, 1, h, w), 2.0)
    depth[..., :, :4] = 8.0  # left half far, right half near
    # ref camera 5 m ahead of tgt along its optical axis: near points end up behind it
    _, valid = inverse_warp(torch.rand(1, 1, h, w), depth, translation(1, tz=-5.0),
                            intrinsics(1, h, w, f=2.0))  # fmt: skip
    assert not bool(valid[..., 4:].any())
    assert bool(valid[..., :4].any())


def test_depth_consistency_warp_of_consistent_plane() -> None:
    # Pure forward motion of a fronto-parallel plane: D'_t = Z + tz everywhere and the ref depth
    # map of the same plane is the constant Z + tz, so Eq. (6) is 0 wherever valid.
    h, w, z, tz = 8, 10, 4.0, 0.5
    tgt_depth = torch.full((2, 1, h, w), z)
    ref_depth = torch.full((2, 1, h, w), z + tz)
    warp = depth_consistency_warp(torch.rand(2, 1, h, w), tgt_depth, ref_depth,
                                  translation(2, tz=tz), intrinsics(2, h, w, f=20.0))  # fmt: skip
    inside = warp.valid.bool()
    assert bool(inside.all())  # moving away: the image shrinks towards the centre
    torch.testing.assert_close(warp.tgt_depth_in_ref, torch.full_like(tgt_depth, z + tz))
    assert warp.ref_depth_warped is not None
    torch.testing.assert_close(warp.ref_depth_warped, warp.tgt_depth_in_ref)


def test_dtype_and_shape_errors() -> None:
    img = torch.rand(1, 1, 4, 5, dtype=torch.float64)
    depth = torch.ones(1, 1, 4, 5, dtype=torch.float64)
    warped, valid = inverse_warp(img, depth, translation(1).double(), intrinsics(1, 4, 5).double())
    assert warped.dtype == valid.dtype == torch.float64
    with pytest.raises(ValueError, match="ref_img"):
        inverse_warp(img, depth[:, :, :3], translation(1).double(), intrinsics(1, 4, 5).double())
    with pytest.raises(ValueError, match="K"):
        inverse_warp(img, depth, translation(1).double(), intrinsics(2, 4, 5).double())
    with pytest.raises(ValueError, match="pose_vec"):
        pose_vec2mat(torch.zeros(1, 7))
    with pytest.raises(ValueError, match="ref_T_tgt"):
        inverse_warp(img, depth, torch.eye(3).double().unsqueeze(0), intrinsics(1, 4, 5).double())


def test_gradcheck_warp_float64() -> None:
    h, w = 4, 5
    img = torch.rand(1, 2, h, w, dtype=torch.float64, requires_grad=True)
    depth = (torch.rand(1, 1, h, w, dtype=torch.float64) + 2.0).requires_grad_()
    ref_depth = (torch.rand(1, 1, h, w, dtype=torch.float64) + 2.0).requires_grad_()
    vec = (torch.randn(1, 6, dtype=torch.float64) * 0.02).requires_grad_()
    K = intrinsics(1, h, w, f=5.0, dtype=torch.float64)

    def fn(img, depth, ref_depth, vec):
        warp = depth_consistency_warp(img, depth, ref_depth, pose_vec2mat(vec), K, "border")
        return warp.ref_img_warped, warp.tgt_depth_in_ref, warp.ref_depth_warped

    assert torch.autograd.gradcheck(fn, (img, depth, ref_depth, vec), eps=1e-6, atol=1e-5)


@pytest.mark.parametrize("name", ["indoor_robust_global", "outdoor_robust_day1"])
def test_gt_depth_and_pose_reconstruct_synthetic_frame(name: str) -> None:
    # The synthetic source renders exact z-depth and camera-to-world poses: through our
    # geometry, frame t+8 warped with depth(t) and ref_T_tgt = inv(world_T_ref) world_T_tgt
    # must reproduce frame t up to sensor noise, and its GT depth must agree (Eq. 6 ≈ 0).
    from thermodepth.params import load_params
    from thermodepth.synth import render_sequence

    synth = dataclasses.replace(load_params(ROOT / "params.yaml").synth, height=64, width=80)
    seq = render_sequence(name, synth, num_frames=9)
    frames = torch.from_numpy(seq.frames.astype(np.float64)).unsqueeze(1)
    frames = (frames - frames.min()) / (frames.max() - frames.min())  # a [0, 1] loss image
    depth = torch.from_numpy(seq.depth.astype(np.float64)).unsqueeze(1)
    world_T_cam = torch.from_numpy(seq.poses)
    K = torch.from_numpy(seq.K).unsqueeze(0)
    tgt, ref = 0, 8  # 0.4 s at the default 20 fps: enough motion to tell the conventions apart
    ref_T_tgt = relative_pose(world_T_cam[tgt : tgt + 1], world_T_cam[ref : ref + 1])

    def reconstruct(T: torch.Tensor):
        warp = depth_consistency_warp(
            frames[ref : ref + 1], depth[tgt : tgt + 1].clamp(min=1e-3), depth[ref : ref + 1], T, K
        )
        assert warp.ref_depth_warped is not None
        keep = warp.valid.bool() & (depth[tgt : tgt + 1] > 0) & (warp.ref_depth_warped > 0)
        err = (warp.ref_img_warped - frames[tgt : tgt + 1]).abs()[keep]
        g_diff = (warp.ref_depth_warped - warp.tgt_depth_in_ref).abs() / (
            warp.ref_depth_warped + warp.tgt_depth_in_ref
        )
        return err, g_diff[keep], keep

    err, g_diff, keep = reconstruct(ref_T_tgt)
    unwarped = (frames[ref] - frames[tgt]).abs()[keep[0]]
    wrong_err, wrong_g, _ = reconstruct(invert_transform(ref_T_tgt))  # the opposite convention
    assert float(keep.float().mean()) > 0.3
    # Mean, not median: on low-texture indoor walls most pixels differ by sensor noise alone,
    # warped or not; the edges and hot objects carry the misalignment (shared-space data).
    assert float(err.mean()) < 0.5 * float(unwarped.mean())
    assert float(err.median()) < 0.5 * float(wrong_err.median())
    assert float(g_diff.median()) < 1e-3  # GT depths agree once warped (scale-exact geometry)
    assert float(wrong_g.median()) > 10 * float(g_diff.median())


def test_out_of_view_zero_gives_exact_zeros_without_gradient() -> None:
    # x translation by 2.5 px: tgt columns u >= w - 3 project beyond the last ref pixel centre.
    # Column w - 3 lands half a pixel past it: "blend" mixes the border pixel with the zero
    # padding (0.5 · ref[w-1], with a coordinate gradient), "zero" (upstream) gives exactly 0.
    f, z, h, w = 40.0, 4.0, 6, 12
    ref = torch.rand(1, 1, h, w, dtype=torch.float64) + 0.5
    ref_depth = torch.rand(1, 1, h, w, dtype=torch.float64) + 3.0
    K = intrinsics(1, h, w, f, dtype=torch.float64)
    weights = torch.rand(1, 1, h, w, dtype=torch.float64)

    def run(mode: str):
        """The warp and the gradients (depth, pose) of a weighted sum over invalid samples."""
        depth = torch.full((1, 1, h, w), z, dtype=torch.float64, requires_grad=True)
        vec = torch.zeros(1, 6, dtype=torch.float64)
        vec[0, 0] = 2.5 * z / f
        vec.requires_grad_()
        warp = depth_consistency_warp(ref, depth, ref_depth, pose_vec2mat(vec), K, "zeros", mode)
        assert warp.ref_depth_warped is not None
        invalid = 1.0 - warp.valid
        out = ((warp.ref_img_warped + warp.ref_depth_warped) * weights * invalid).sum()
        return warp, *torch.autograd.grad(out, (depth, vec))

    blend, g_depth_blend, g_pose_blend = run("blend")
    zero, g_depth, g_pose = run("zero")
    invalid = ~zero.valid.bool()
    assert bool(invalid[..., w - 3 :].all()) and not bool(invalid[..., : w - 3].any())
    torch.testing.assert_close(zero.valid, blend.valid)  # V_p does not depend on the switch
    assert bool((zero.ref_img_warped[invalid] == 0).all())
    assert bool((zero.ref_depth_warped[invalid] == 0).all())  # type: ignore[index]
    torch.testing.assert_close(zero.ref_img_warped[~invalid], blend.ref_img_warped[~invalid])
    assert float(g_depth.abs().max()) == 0.0 and float(g_pose.abs().max()) == 0.0
    # the blend it replaces: half the border pixel, and a gradient
    torch.testing.assert_close(blend.ref_img_warped[..., w - 3], 0.5 * ref[..., w - 1])
    assert float(g_pose_blend[0, 0].abs()) > 1.0 and float(g_depth_blend.abs().max()) > 0.1
    with pytest.raises(ValueError, match="padding_mode"):
        depth_consistency_warp(
            ref, ref_depth, None, torch.eye(4).double()[None], K, "border", "zero"
        )
