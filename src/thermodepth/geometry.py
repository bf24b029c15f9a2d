"""Camera geometry for view synthesis: pose vectors, back-projection, projection, inverse warping.

Conventions (docs/architecture.md):

- Transforms are named by frames: ``ref_T_tgt`` maps points expressed in the *tgt* camera frame
  into the *ref* camera frame (``X_ref = R @ X_tgt + t``). Poses in files are camera-to-world
  (``world_T_cam``), so ``ref_T_tgt = inv(world_T_ref) @ world_T_tgt`` (:func:`relative_pose`).
- A pose vector is ``[tx, ty, tz, rx, ry, rz]``: translation, then Euler angles with
  ``R = Rx(rx) @ Ry(ry) @ Rz(rz)`` — SC-SfMLearner's ``pose_vec2mat``/``euler2mat``.
- Intrinsics, pixel centres, projection and the ``grid_sample`` normalization
  (``align_corners=True``) are :mod:`thermodepth.camera`'s: an identity pose reproduces the
  image exactly (upstream samples with ``align_corners=False``, half a pixel off; a deliberate
  deviation, kept whatever ``loss.out_of_view`` says; docs/upstream.md).
- Samples of points that are not valid (outside the ref image or behind its camera), i.e.
  ``out_of_view``: ``"blend"`` keeps what bilinear ``grid_sample`` gives there (up to one pixel
  beyond the border a blend of the border pixel and the padding, with a gradient w.r.t. the
  sampling coordinates, hence depth and pose); ``"zero"`` sets them to exactly 0 with no
  gradient, as upstream's ``cam2pixel`` does with zeros padding (it moves every normalized
  coordinate outside [-1, 1] to 2). Both leave V_p unchanged; the difference reaches the loss
  through the 3×3 SSIM windows of valid pixels next to invalid ones. V_p accepts
  ``VALID_TOLERANCE_PX`` beyond the outer pixel centres (upstream: strictly |coordinate| ≤ 1),
  so that identity-pose round-off keeps the border valid; measured effect on the official loss
  ~2e-6 relative in value, ≤1e-2 relative L2 in gradient (docs/upstream.md).

Device and dtype always follow the inputs.

Example:
    >>> import torch
    >>> K = torch.tensor([[[50.0, 0, 15.5], [0, 50.0, 11.5], [0, 0, 1]]])
    >>> img = torch.rand(1, 1, 24, 32)
    >>> depth = torch.full((1, 1, 24, 32), 5.0)
    >>> warped, valid = inverse_warp(img, depth, pose_vec2mat(torch.zeros(1, 6)), K)
    >>> bool(torch.allclose(warped, img, atol=1e-5)) and bool(valid.all())
    True
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn.functional as F
from torch import Tensor

from thermodepth.camera import (
    MIN_PROJECTED_DEPTH,
    backproject,
    pixel_grid,
    pixels_to_grid,
    project,
)
from thermodepth.shapes import check_shape

PaddingMode = Literal["zeros", "border"]
OutOfView = Literal["blend", "zero"]

# A projection counts as inside the image up to this many pixels beyond the outer pixel centres.
VALID_TOLERANCE_PX = 1e-3


def euler2mat(angles: Tensor) -> Tensor:
    """Rotation matrices from Euler angles, ``R = Rx @ Ry @ Rz`` (SC-SfMLearner ``euler2mat``).

    Args:
        angles: ``[B, 3]`` rotation about x, y, z in radians.

    Returns:
        ``[B, 3, 3]`` rotation matrices.
    """
    check_shape("angles", angles, (None, 3))
    x, y, z = angles.unbind(dim=1)
    zeros, ones = torch.zeros_like(x), torch.ones_like(x)
    cx, sx, cy, sy, cz, sz = x.cos(), x.sin(), y.cos(), y.sin(), z.cos(), z.sin()
    rx = torch.stack([ones, zeros, zeros, zeros, cx, -sx, zeros, sx, cx], dim=1).view(-1, 3, 3)
    ry = torch.stack([cy, zeros, sy, zeros, ones, zeros, -sy, zeros, cy], dim=1).view(-1, 3, 3)
    rz = torch.stack([cz, -sz, zeros, sz, cz, zeros, zeros, zeros, ones], dim=1).view(-1, 3, 3)
    return rx @ ry @ rz


def mat2euler(rot: Tensor) -> Tensor:
    """Inverse of :func:`euler2mat` for ``|ry| < π/2``.

    With ``R = Rx Ry Rz``: ``R[0,2] = sin ry``, ``R[0,1]/R[0,0] = -tan rz``,
    ``R[1,2]/R[2,2] = -tan rx``.

    Args:
        rot: ``[B, 3, 3]`` rotation matrices.

    Returns:
        ``[B, 3]`` Euler angles ``(rx, ry, rz)``.
    """
    check_shape("rot", rot, (None, 3, 3))
    ry = torch.asin(rot[:, 0, 2].clamp(-1.0, 1.0))
    rz = torch.atan2(-rot[:, 0, 1], rot[:, 0, 0])
    rx = torch.atan2(-rot[:, 1, 2], rot[:, 2, 2])
    return torch.stack([rx, ry, rz], dim=1)


def pose_vec2mat(pose_vec: Tensor) -> Tensor:
    """Homogeneous transform from a pose vector (translation, then Euler angles).

    Args:
        pose_vec: ``[B, 6]`` ``[tx, ty, tz, rx, ry, rz]`` (e.g. ``ref_T_tgt`` from the pose net).

    Returns:
        ``[B, 4, 4]`` transform ``[[R, t], [0, 1]]``.
    """
    check_shape("pose_vec", pose_vec, (None, 6))
    top = torch.cat([euler2mat(pose_vec[:, 3:]), pose_vec[:, :3].unsqueeze(-1)], dim=2)
    bottom = torch.zeros_like(top[:, :1, :])
    bottom[:, 0, 3] = 1.0
    return torch.cat([top, bottom], dim=1)


def _as_4x4(name: str, transform: Tensor) -> Tensor:
    """Accept ``[B, 3, 4]`` or ``[B, 4, 4]`` and return ``[B, 4, 4]``."""
    if transform.dim() != 3 or transform.shape[1:] not in ((3, 4), (4, 4)):
        raise ValueError(
            f"{name}: expected shape [B, 3, 4] or [B, 4, 4], got {list(transform.shape)}"
        )
    if transform.shape[1] == 4:
        return transform
    bottom = torch.zeros_like(transform[:, :1, :])
    bottom[:, 0, 3] = 1.0
    return torch.cat([transform, bottom], dim=1)


def mat2pose_vec(transform: Tensor) -> Tensor:
    """Pose vector of a rigid transform; inverse of :func:`pose_vec2mat` (for ``|ry| < π/2``).

    Args:
        transform: ``[B, 3, 4]`` or ``[B, 4, 4]``.

    Returns:
        ``[B, 6]`` ``[tx, ty, tz, rx, ry, rz]``.
    """
    transform = _as_4x4("transform", transform)
    return torch.cat([transform[:, :3, 3], mat2euler(transform[:, :3, :3])], dim=1)


def invert_transform(a_T_b: Tensor) -> Tensor:
    """Inverse of a rigid transform, ``b_T_a = [[Rᵀ, -Rᵀ t], [0, 1]]``.

    Args:
        a_T_b: ``[B, 3, 4]`` or ``[B, 4, 4]``.

    Returns:
        ``[B, 4, 4]``.
    """
    a_T_b = _as_4x4("a_T_b", a_T_b)
    rot_t = a_T_b[:, :3, :3].transpose(1, 2)
    top = torch.cat([rot_t, -rot_t @ a_T_b[:, :3, 3:]], dim=2)
    return torch.cat([top, a_T_b[:, 3:, :]], dim=1)


def invert_pose_vec(pose_vec: Tensor) -> Tensor:
    """Pose vector of the inverse transform: ``mat2pose_vec(invert_transform(pose_vec2mat(v)))``.

    Args:
        pose_vec: ``[B, 6]`` ``[tx, ty, tz, rx, ry, rz]`` of ``a_T_b``.

    Returns:
        ``[B, 6]`` of ``b_T_a`` (differentiable; for ``|ry| < π/2``).
    """
    return mat2pose_vec(invert_transform(pose_vec2mat(pose_vec)))


def relative_pose(world_T_tgt: Tensor, world_T_ref: Tensor) -> Tensor:
    """``ref_T_tgt = inv(world_T_ref) @ world_T_tgt`` from camera-to-world poses (as in files).

    Args:
        world_T_tgt: ``[B, 3, 4]`` or ``[B, 4, 4]`` target camera-to-world.
        world_T_ref: ``[B, 3, 4]`` or ``[B, 4, 4]`` reference camera-to-world.

    Returns:
        ``[B, 4, 4]`` transform mapping tgt-camera points into the ref camera frame.
    """
    return invert_transform(world_T_ref) @ _as_4x4("world_T_tgt", world_T_tgt)


def _valid_mask(grid: Tensor, z: Tensor, height: int, width: int) -> Tensor:
    """``[B, 1, H, W]`` float: inside the ref image (bilinear support), in front of its camera."""
    # Border pixels reprojected by an identity pose land at ±(1 + ε) from round-off; accept
    # VALID_TOLERANCE_PX of a pixel beyond the outer pixel centres (padding weight ≤ 1e-3).
    tol = pixel_grid(height, width, grid.device, grid.dtype).normalize * VALID_TOLERANCE_PX
    inside = (grid.abs() <= 1.0 + tol).all(dim=-1)
    return (inside.unsqueeze(1) & (z > MIN_PROJECTED_DEPTH)).to(z.dtype)


def _warp_grid(tgt_depth: Tensor, ref_T_tgt: Tensor, K: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Sampling grid ``[B, H, W, 2]``, validity ``[B, 1, H, W]``, ref-frame z of tgt points."""
    check_shape("tgt_depth", tgt_depth, (None, 1, None, None))
    b, _, h, w = tgt_depth.shape
    check_shape("K", K, (b, 3, 3))
    ref_T_tgt = _as_4x4("ref_T_tgt", ref_T_tgt)
    if ref_T_tgt.shape[0] != b:
        raise ValueError(f"ref_T_tgt: expected batch {b}, got {ref_T_tgt.shape[0]}")
    points = backproject(tgt_depth, torch.linalg.inv(K))
    pixels, z = project(points, K @ ref_T_tgt[:, :3, :])  # P = K [R | t]
    grid = pixels_to_grid(pixels, h, w)
    return grid, _valid_mask(grid, z, h, w), z


def inverse_warp(
    ref_img: Tensor,
    tgt_depth: Tensor,
    ref_T_tgt: Tensor,
    K: Tensor,
    padding_mode: PaddingMode = "zeros",
    out_of_view: OutOfView = "blend",
) -> tuple[Tensor, Tensor]:
    """Synthesize the tgt view from the ref image (Zhou et al. inverse warping), bilinear.

    Each tgt pixel is back-projected with its depth, moved into the ref frame by ``ref_T_tgt``,
    projected with ``K`` and the ref image is sampled there.

    Args:
        ref_img: ``[B, C, H, W]``.
        tgt_depth: ``[B, 1, H, W]`` z-depth of the tgt view.
        ref_T_tgt: ``[B, 4, 4]`` or ``[B, 3, 4]``.
        K: ``[B, 3, 3]`` intrinsics at this resolution (same camera for both views).
        padding_mode: ``grid_sample`` padding outside the ref image.
        out_of_view: ``"blend"`` | ``"zero"`` (samples of invalid points exactly 0, no
            gradient; upstream), see the module doc.

    Returns:
        ``warped`` ``[B, C, H, W]`` (ref image seen from tgt) and ``valid`` ``[B, 1, H, W]``
        (1 where the tgt point projects inside the ref image and in front of its camera).
    """
    warp = depth_consistency_warp(ref_img, tgt_depth, None, ref_T_tgt, K, padding_mode, out_of_view)
    return warp.ref_img_warped, warp.valid


@dataclass(frozen=True)
class DepthWarp:
    """Result of :func:`depth_consistency_warp`; all maps are on the tgt pixel grid ``[H, W]``.

    Attributes:
        ref_img_warped: ``[B, C, H, W]`` ref image sampled at the projections of tgt pixels.
        valid: ``[B, 1, H, W]`` V_p, 1 where the projection lies inside the ref image and in
            front of its camera (float, same dtype as the inputs).
        tgt_depth_in_ref: ``[B, 1, H, W]`` D'_t of Eq. (6), z of the tgt points in the ref frame,
            floored at ``MIN_PROJECTED_DEPTH`` (as upstream) so that Eq. (6) never divides by 0.
        ref_depth_warped: ``[B, 1, H, W]`` D̃_t of Eq. (6), ref depth interpolated at the
            projections (``None`` when no ref depth was given).
    """

    ref_img_warped: Tensor
    valid: Tensor
    tgt_depth_in_ref: Tensor
    ref_depth_warped: Tensor | None


def depth_consistency_warp(
    ref_img: Tensor,
    tgt_depth: Tensor,
    ref_depth: Tensor | None,
    ref_T_tgt: Tensor,
    K: Tensor,
    padding_mode: PaddingMode = "zeros",
    out_of_view: OutOfView = "blend",
) -> DepthWarp:
    """Inverse warp of the ref image and ref depth onto the tgt grid, as SC-SfMLearner's
    ``inverse_warp2``: the inputs of Eq. (6), ``G_diff = |D̃_t − D'_t| / (D̃_t + D'_t)``.

    Args:
        ref_img: ``[B, C, H, W]``.
        tgt_depth: ``[B, 1, H, W]``.
        ref_depth: ``[B, 1, H, W]`` or ``None`` (image warp only).
        ref_T_tgt: ``[B, 4, 4]`` or ``[B, 3, 4]``.
        K: ``[B, 3, 3]``.
        padding_mode: ``grid_sample`` padding outside the ref image.
        out_of_view: ``"blend"`` | ``"zero"``: what the image and depth samples of invalid
            points are (module doc); ``"zero"`` needs ``padding_mode="zeros"`` (upstream does
            it only there).

    Returns:
        :class:`DepthWarp`.
    """
    check_shape("tgt_depth", tgt_depth, (None, 1, None, None))
    b, _, h, w = tgt_depth.shape
    check_shape("ref_img", ref_img, (b, None, h, w))
    if ref_depth is not None:
        check_shape("ref_depth", ref_depth, (b, 1, h, w))
    if out_of_view not in ("blend", "zero"):
        raise ValueError(f"out_of_view: expected 'blend' or 'zero', got {out_of_view!r}")
    if out_of_view == "zero" and padding_mode != "zeros":
        raise ValueError(f"out_of_view='zero' needs padding_mode='zeros', got {padding_mode!r}")
    grid, valid, z = _warp_grid(tgt_depth, ref_T_tgt, K)

    def sample_at_grid(src: Tensor) -> Tensor:
        out = F.grid_sample(
            src, grid, mode="bilinear", padding_mode=padding_mode, align_corners=True
        )
        if out_of_view == "zero":
            # where() passes no gradient to the discarded samples, so neither the coordinates
            # nor the depth and pose behind them get any from an invalid point.
            out = torch.where(
                valid.bool(), out, torch.zeros((), dtype=out.dtype, device=out.device)
            )
        return out

    warped = sample_at_grid(ref_img)
    ref_depth_warped = None if ref_depth is None else sample_at_grid(ref_depth)
    return DepthWarp(warped, valid, z.clamp(min=MIN_PROJECTED_DEPTH), ref_depth_warped)
