"""Rotation between two frames by direct image alignment (a pure-rotation homography).

For a camera that only rotates, every pixel moves by the homography ``H = K R K⁻¹`` whatever the
depth. Indoors the rotation dominates the image motion (a hand-held or robot yaw of ~0.1 rad per
training pair moves the 64×80 image by ~10 px, the translation's parallax by ~2 px), and a pose
network trained from scratch in a short budget does not learn it (docs/training.md, issue 11).
This module estimates ``ref_R_tgt`` of a frame pair without learning: a coarse-to-fine
Gauss-Newton (Lucas-Kanade) fit of the rotation homography that makes the reference image look
like the target, with Huber weights, on per-frame standardized images, started from the global
shift of a phase correlation. ``model.pose_prior: rotation_from_alignment`` (the default) takes
the pose's rotation from it and the translation from the pose network; ``rotation_alignment``
composes the network's whole pose after it (a residual rotation); Bian et al., "Unsupervised
depth learning in challenging indoor video: weak rectification to rescue" (2020), remove the
rotation of indoor pairs by a classical estimate for the same reason.

Conventions: ``ref_R_tgt`` maps tgt-camera rays into the ref camera (``geometry``'s
``ref_T_tgt`` with zero translation): tgt pixel ``p`` sees what ref pixel ``K R K⁻¹ p`` sees.
Pixel centres and ``K`` follow :mod:`thermodepth.camera`; sampling is ``grid_sample`` with
``align_corners=True`` as the warps use. No gradient flows through the estimate.

Example:
    >>> import torch
    >>> from thermodepth.geometry import euler2mat, inverse_warp, pose_vec2mat
    >>> K = torch.tensor([[[60.0, 0, 39.5], [0, 60.0, 31.5], [0, 0, 1]]])
    >>> y, x = torch.meshgrid(torch.arange(64.0), torch.arange(80.0), indexing="ij")
    >>> ref = (torch.sin(x / 5) + torch.cos(y / 4) + torch.sin((x + y) / 9))[None, None]
    >>> angles = torch.tensor([[0.02, -0.08, 0.01]])
    >>> rotation_only = pose_vec2mat(torch.cat([torch.zeros(1, 3), angles], dim=1))
    >>> tgt, _ = inverse_warp(ref, torch.ones(1, 1, 64, 80), rotation_only, K, "border")
    >>> est = estimate_rotation(tgt, ref, K)
    >>> bool((est - euler2mat(angles)).abs().max() < 2e-3)
    True
"""

from __future__ import annotations

from typing import Literal

import torch
import torch.nn.functional as F
from torch import Tensor

from thermodepth.camera import pixel_grid, pixels_to_grid
from thermodepth.shapes import check_shape

# Pyramid levels (each halves the resolution) and Gauss-Newton steps per level. Three levels
# bring a 10 px shift at 64×80 to 2.5 px at the coarsest, inside Lucas-Kanade's basin. At a
# larger frame the same motion is more pixels: ``"auto"`` halves as long as MIN_LEVEL_SIZE
# allows (coarsest level 8-15 px a side; 4 levels at 64×80, 6 at 256×320). Measured on indoor
# val at the training gap (docs/training.md "Rotation by image alignment at larger frames"):
# at 256×320, 3 levels leave a tail of failures (90th percentile error 0.115 rad) that "auto"
# removes (0.029 rad, as at 64×80); at 64×80 the two are a wash (median equal).
ALIGN_LEVELS = 3
ALIGN_STEPS = 6
AlignmentLevels = int | Literal["auto"]
# Huber threshold in units of the residuals' robust spread (1.4826 · MAD); 1.345: 95 % Gaussian
# efficiency.
HUBER_K = 1.345
# Levenberg damping added to the Gauss-Newton normal matrix (relative to its trace / 3).
DAMPING = 1e-4
# Frames smaller than this (px, per side) are not downsampled further.
MIN_LEVEL_SIZE = 8


def standardize(img: Tensor) -> Tensor:
    """Per frame ``asinh((img − median) / IQR)``: ``[B, 1, H, W]`` → same shape.

    The alignment then does not depend on the camera's gain and offset, nor on the network's
    input normalization (both are affine in the raw counts); hot objects are compressed instead
    of dominating the fit.
    """
    check_shape("img", img, (None, 1, None, None))
    flat = img.flatten(1)
    levels = torch.tensor([0.25, 0.5, 0.75], dtype=img.dtype, device=img.device)
    q = torch.quantile(flat, levels, dim=1)
    spread = (q[2] - q[0]).clamp_min(1e-6 * (flat.abs().amax(dim=1) + 1e-12))
    out = torch.asinh((flat - q[1, :, None]) / spread[:, None])
    return out.view_as(img)


def _scaled_K(K: Tensor, factor: float) -> Tensor:
    """Intrinsics after area-downsampling by ``factor`` (``u′ = a (u + ½) − ½``, camera.py)."""
    out = K.clone()
    out[:, :2, :] *= factor
    out[:, 0, 2] += 0.5 * factor - 0.5
    out[:, 1, 2] += 0.5 * factor - 0.5
    out[:, 2, :] = K[:, 2, :]
    return out


def _rays(K: Tensor, height: int, width: int) -> Tensor:
    """``[B, 3, H·W]`` rays ``K⁻¹ (u, v, 1)ᵀ`` of every pixel centre (camera.pixel_grid)."""
    pix = pixel_grid(height, width, K.device, K.dtype).homogeneous.reshape(3, -1)
    return torch.linalg.inv(K) @ pix


def _sample(img: Tensor, u: Tensor, v: Tensor) -> Tensor:
    """Bilinear samples ``[B, C, N]`` of ``img [B, C, H, W]`` at pixel coordinates ``[B, N]``."""
    grid = pixels_to_grid(torch.stack([u, v], dim=-1)[:, None], *img.shape[-2:])
    return F.grid_sample(img, grid, mode="bilinear", padding_mode="border", align_corners=True)[
        :, :, 0
    ]


def _skew(x: Tensor) -> Tensor:
    """``[B, 3]`` → ``[B, 3, 3]`` cross-product matrices ``[x]×``."""
    z = torch.zeros_like(x[:, 0])
    return torch.stack(
        [z, -x[:, 2], x[:, 1], x[:, 2], z, -x[:, 0], -x[:, 1], x[:, 0], z], dim=1
    ).view(-1, 3, 3)


def _exp_so3(x: Tensor) -> Tensor:
    """Rodrigues: ``[B, 3]`` rotation vectors → ``[B, 3, 3]`` matrices ``exp([x]×)``."""
    theta = x.norm(dim=1)[:, None, None]
    small = theta < 1e-8
    safe = torch.where(small, torch.ones_like(theta), theta)
    a = torch.where(small, torch.ones_like(theta), torch.sin(safe) / safe)
    b = torch.where(small, torch.full_like(theta, 0.5), (1 - torch.cos(safe)) / safe**2)
    k = _skew(x)
    eye = torch.eye(3, dtype=x.dtype, device=x.device)
    return eye + a * k + b * (k @ k)


def phase_correlation_shift(tgt: Tensor, ref: Tensor) -> Tensor:
    """Integer shift ``d`` ``[B, 2]`` (px, ``(du, dv)``) with ``tgt(p) ≈ ref(p + d)``.

    The peak of the whitened cross-power spectrum of the Hann-windowed frames (Kuglin & Hines
    1975): a global estimate that, unlike Lucas-Kanade, has no small-motion basin.
    """
    _, _, h, w = tgt.shape
    win = torch.outer(
        torch.hann_window(h, periodic=False, dtype=tgt.dtype, device=tgt.device),
        torch.hann_window(w, periodic=False, dtype=tgt.dtype, device=tgt.device),
    )
    ft = torch.fft.rfft2((tgt[:, 0] - tgt.mean(dim=(2, 3))[:, :, None]) * win)
    fr = torch.fft.rfft2((ref[:, 0] - ref.mean(dim=(2, 3))[:, :, None]) * win)
    cross = fr * ft.conj()
    corr = torch.fft.irfft2(cross / cross.abs().clamp_min(1e-12), s=(h, w))
    peak = corr.flatten(1).argmax(dim=1)
    dv, du = peak // w, peak % w
    dv = torch.where(dv > h // 2, dv - h, dv)
    du = torch.where(du > w // 2, du - w, du)
    return torch.stack([du, dv], dim=1).to(tgt.dtype)


def _level(tgt: Tensor, ref: Tensor, K: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """What one pyramid level's steps reuse: ``tgt [B, N]``, ref with its central-difference
    gradients ``[B, 3, H, W]``, the tgt rays ``K⁻¹ p`` ``[B, 3, N]`` and ``K``."""
    h, w = ref.shape[-2:]
    gx = torch.zeros_like(ref)
    gy = torch.zeros_like(ref)
    gx[..., 1:-1] = 0.5 * (ref[..., 2:] - ref[..., :-2])
    gy[..., 1:-1, :] = 0.5 * (ref[..., 2:, :] - ref[..., :-2, :])
    return tgt.flatten(1), torch.cat([ref, gx, gy], 1), _rays(K, h, w), K


def _gauss_newton_step(level: tuple[Tensor, Tensor, Tensor, Tensor], R: Tensor) -> Tensor:
    """One robust Gauss-Newton update of ``R`` ``[B, 3, 3]`` at one pyramid level."""
    tgt, stack, rays, K = level
    h, w = stack.shape[-2:]
    X = R @ rays  # [B, 3, N] rays in the ref camera
    z = X[:, 2].clamp_min(1e-6)
    xn, yn = X[:, 0] / z, X[:, 1] / z
    fx, s, fy = K[:, 0, 0, None], K[:, 0, 1, None], K[:, 1, 1, None]
    u = fx * xn + s * yn + K[:, 0, 2, None]
    v = fy * yn + K[:, 1, 2, None]
    sampled = _sample(stack, u, v)  # [B, 3, N]: ref, d/du, d/dv where the rays land
    r = sampled[:, 0] - tgt  # residual [B, N]
    inside = (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1) & (X[:, 2] > 1e-6)
    # a = dI/dX through the projection (skew kept); for R ← exp([δ]×) R, dX/dδ = −[X]×, so
    # dI/dδ = a · (−[X]× δ) = −a · (X × δ) = δ · (X × a).
    gu, gv = sampled[:, 1], sampled[:, 2]
    a0 = gu * fx / z
    a1 = (gu * s + gv * fy) / z
    a2 = -(gu * (fx * xn + s * yn) + gv * fy * yn) / z
    x0, x1, x2 = X[:, 0], X[:, 1], X[:, 2]
    J = torch.stack([x1 * a2 - x2 * a1, x2 * a0 - x0 * a2, x0 * a1 - x1 * a0], dim=-1)
    # Huber weights, scale from the inside residuals' median absolute value (1.4826 · MAD).
    absr = r.abs()
    count = inside.sum(dim=1)
    med = torch.where(inside, absr, torch.full_like(absr, float("nan"))).nanmedian(dim=1).values
    c = (HUBER_K * 1.4826 * torch.nan_to_num(med, nan=1.0)).clamp_min(1e-6)[:, None]
    wgt = inside.to(r.dtype) * torch.where(
        absr <= c, torch.ones_like(absr), c / absr.clamp_min(1e-12)
    )
    JW = J * wgt[..., None]
    H = JW.transpose(1, 2) @ J  # [B, 3, 3]
    g = (JW * r[..., None]).sum(dim=1)  # [B, 3]
    eye = torch.eye(3, dtype=H.dtype, device=H.device)
    H = H + DAMPING * (H.diagonal(dim1=1, dim2=2).sum(-1) / 3 + 1e-12)[:, None, None] * eye
    delta = -torch.linalg.solve(H, g[..., None])[..., 0]
    delta = torch.where((count >= 16)[:, None], delta, torch.zeros_like(delta))
    return _exp_so3(delta) @ R


def pyramid_levels(levels: AlignmentLevels, height: int, width: int) -> int:
    """The number of levels :func:`estimate_rotation` builds for a ``height × width`` frame.

    ``levels`` as given (``>= 1``), but never a level with a side below ``MIN_LEVEL_SIZE``;
    ``"auto"``: every level allowed by that rule.
    """
    if levels != "auto" and (isinstance(levels, bool) or not isinstance(levels, int) or levels < 1):
        raise ValueError(f"alignment levels: expected an integer >= 1 or 'auto', got {levels!r}")
    count, side = 1, min(height, width)
    while side >= 2 * MIN_LEVEL_SIZE and (levels == "auto" or count < levels):
        count, side = count + 1, side // 2
    return count


def shallow_pyramid_note(levels: AlignmentLevels, height: int, width: int) -> str | None:
    """A line for the user when ``levels`` stops the pyramid coarser than 16 px a side (the
    coarsest level of the 3 levels at 64×80 the default was measured at), else ``None``.

    At 256×320 three levels (coarsest 64×80) failed on about one indoor pair in ten, ``auto``
    did not (docs/training.md "Rotation by image alignment at larger frames").
    """
    # each level floors the side by half, as avg_pool2d does ("auto" always ends below 16 px)
    side = min(height, width) >> (pyramid_levels(levels, height, width) - 1)
    if side <= 2 * MIN_LEVEL_SIZE:
        return None
    return (
        f"model.alignment_levels {levels} stops the rotation alignment's pyramid at a "
        f"{side} px side for {height}×{width} frames; at frames above 64×80 'auto' is measured "
        'better (docs/training.md "Rotation by image alignment at larger frames")'
    )


@torch.no_grad()
def estimate_rotation(
    tgt: Tensor,
    ref: Tensor,
    K: Tensor,
    levels: AlignmentLevels = ALIGN_LEVELS,
    steps: int = ALIGN_STEPS,
) -> Tensor:
    """``ref_R_tgt`` ``[B, 3, 3]`` that best explains ``tgt`` as a rotated view of ``ref``.

    Args:
        tgt, ref: ``[B, 1, H, W]`` frames (any affine intensity scale: each is standardized
            per frame by :func:`standardize`).
        K: ``[B, 3, 3]`` intrinsics at ``H × W``.
        levels: pyramid levels, each a 2× area downsampling (``model.alignment_levels``);
            ``"auto"``: as many as keep the coarsest level at least MIN_LEVEL_SIZE a side.
            Either way a level is not made below that size.
        steps: Gauss-Newton steps per level.

    Returns:
        float32/float64 (the inputs' dtype) rotation matrices, identity where a level has too
        few overlapping pixels to fit.
    """
    check_shape("tgt", tgt, (None, 1, None, None))
    if tgt.shape != ref.shape:
        raise ValueError(f"tgt and ref differ in shape: {list(tgt.shape)} vs {list(ref.shape)}")
    check_shape("K", K, (tgt.shape[0], 3, 3))
    work = torch.float64
    t0, r0, K0 = standardize(tgt.to(work)), standardize(ref.to(work)), K.to(work)
    pyramid = [(t0, r0, K0)]
    for _ in range(pyramid_levels(levels, *tgt.shape[-2:]) - 1):  # none below MIN_LEVEL_SIZE
        t, r, k = pyramid[-1]
        pyramid.append((F.avg_pool2d(t, 2), F.avg_pool2d(r, 2), _scaled_K(k, 0.5)))
    # Start from the rotation of the global shift (centre ray: du = fx·ry, dv = −fy·rx).
    shift = phase_correlation_shift(t0, r0)
    init = torch.zeros(tgt.shape[0], 3, dtype=work, device=tgt.device)
    init[:, 1] = torch.atan(shift[:, 0] / K0[:, 0, 0])
    init[:, 0] = -torch.atan(shift[:, 1] / K0[:, 1, 1])
    R = _exp_so3(init)
    for t, r, k in reversed(pyramid):
        level = _level(t, r, k)
        for _ in range(steps):
            R = _gauss_newton_step(level, R)
    return R.to(tgt.dtype)
