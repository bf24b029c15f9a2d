"""Pinhole camera model: the pixel convention, intrinsics under resize / crop / flip, and
projection / back-projection (NumPy for data and synthesis, torch for the warps).

Pixel convention — written here once, everything else imports it:

- Pixel centres sit at integer coordinates: pixel ``(u, v)`` (column ``u``, row ``v``) covers
  ``[u − ½, u + ½] × [v − ½, v + ½]``; a ``W × H`` image spans ``[−½, W − ½] × [−½, H − ½]`` and
  its centre is ``((W − 1)/2, (H − 1)/2)``.
- Intrinsics ``K = [[fx, s, cx], [0, fy, cy], [0, 0, 1]]`` (pixels) project a camera-frame point
  ``(X, Y, Z)`` to ``u = (fx X + s Y)/Z + cx``, ``v = fy Y/Z + cy``; a pixel ``p = (u, v, 1)ᵀ``
  with z-depth ``D`` back-projects to ``D · K⁻¹ p`` (the ray ``K⁻¹ p`` has z-component 1).
- Each image operation maps pixel coordinates affinely and ``K`` follows it:

  - resize ``W × H → W′ × H′`` (``a = W′/W``, ``b = H′/H``): ``u′ = a (u + ½) − ½`` ⇒
    ``fx′ = a fx``, ``s′ = a s``, ``cx′ = a (cx + ½) − ½``, ``fy′ = b fy``,
    ``cy′ = b (cy + ½) − ½``;
  - crop with top-left pixel ``(x0, y0)``: ``u′ = u − x0`` ⇒ ``cx′ = cx − x0``, ``cy′ = cy − y0``;
  - horizontal flip of a ``W``-pixel image: ``u′ = W − 1 − u`` ⇒ ``cx′ = W − 1 − cx``, ``s′ = −s``.

  The resize map is OpenCV's ``resize`` (area and bilinear). The flip mirrors the scene
  (``X′ = −X``), which keeps ``fx`` positive and negates the skew.
- ``grid_sample`` coordinates (``align_corners=True``): ``x = 2u/(W − 1) − 1``,
  ``y = 2v/(H − 1) − 1``, so the outer pixel centres are exactly ±1 and an identity warp
  reproduces the image.

Upstream (ThermalMonoDepth) puts pixel *edges* at integers in places: its resize scales
``cx′ = a cx`` (0.25 px off at 640 → 320), its flip uses ``cx′ = W − cx``, and its warp
normalizes with ``2u/(W − 1) − 1`` but samples with ``align_corners=False`` (half a pixel off).
Deliberate deviations (docs/upstream.md).

Caching (torch): the pixel grid and the ``grid_sample`` normalization depend only on
``(H, W, device, dtype)``, not on ``K`` (which changes per sample under augmentation), so
:func:`pixel_grid` keeps them in a ``functools.lru_cache`` keyed on exactly that. A cache object
owned by the caller (monodepth2's ``BackprojectDepth`` buffers) would have to be threaded
through ``compute_losses → pair_losses → depth_consistency_warp``, all plain functions; the
bounded lru_cache (a few resolutions × devices, 3 values a pixel) keeps their signatures and
holds no mutable state of ours. The cached tensors are shared: never modify them in place.

Example:
    >>> K = centred_intrinsics(100.0, 48, 64)
    >>> K[:2, 2].tolist()
    [31.5, 23.5]
    >>> scale_intrinsics(K, (48, 64), (24, 32))[:2, 2].tolist()
    [15.5, 11.5]
    >>> flip_intrinsics(K, 64)[0, 2].item()
    31.5
    >>> u, v = project_points(K, np.array([0.0, 0.0, 5.0]))
    >>> float(u), float(v)
    (31.5, 23.5)
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from thermodepth.shapes import check_shape

if TYPE_CHECKING:  # torch is imported where a tensor is made (pixel_grid), not here:
    import torch  # the NumPy users (extract, synthesize) never load it
    from torch import Tensor

# --- intrinsics (NumPy, float64 [3, 3]) -------------------------------------------------------


def _pinhole(K: np.ndarray, where: str) -> np.ndarray:
    """A float64 copy of ``K`` after checking its shape ``[3, 3]``.

    The functions below edit the entries of a pinhole ``K`` (last row ``[0, 0, 1]``, ``K[1, 0]
    = 0``), which :func:`thermodepth.data.files.check_intrinsics` guarantees for every K read.
    """
    out = np.array(K, dtype=np.float64)
    if out.shape != (3, 3):
        raise ValueError(f"{where}: expected K [3, 3], got shape {out.shape}")
    return out


def centred_intrinsics(focal: float, height: int, width: int) -> np.ndarray:
    """float64 ``[3, 3]``: square pixels of ``focal`` px, no skew, principal point at the image
    centre ``((W − 1)/2, (H − 1)/2)``."""
    return np.array(
        [[focal, 0.0, (width - 1) / 2], [0.0, focal, (height - 1) / 2], [0.0, 0.0, 1.0]]
    )


def scale_intrinsics(K: np.ndarray, src_hw: tuple[int, int], dst_hw: tuple[int, int]) -> np.ndarray:
    """Intrinsics of an image resized from ``src_hw = (H, W)`` to ``dst_hw = (H′, W′)``.

    Row 0 (fx, skew, cx) scales by ``W′/W``, row 1 (fy, cy) by ``H′/H``, with the half-pixel
    shift of the integer-centre convention (module docstring).

    Args:
        K: ``[3, 3]`` pinhole intrinsics at ``src_hw``.

    Returns:
        float64 ``[3, 3]``.

    Example:
        >>> K = np.array([[100.0, 0, 31.5], [0, 100.0, 23.5], [0, 0, 1]])
        >>> scale_intrinsics(K, (48, 64), (24, 32)).tolist()
        [[50.0, 0.0, 15.5], [0.0, 50.0, 11.5], [0.0, 0.0, 1.0]]
    """
    out = _pinhole(K, "scale_intrinsics")
    (h, w), (h2, w2) = src_hw, dst_hw
    if min(h, w, h2, w2) <= 0:
        raise ValueError(f"scale_intrinsics: sizes must be positive, got {src_hw} → {dst_hw}")
    sx, sy = w2 / w, h2 / h
    out[0, 0] *= sx
    out[0, 1] *= sx
    out[1, 1] *= sy
    out[0, 2] = (out[0, 2] + 0.5) * sx - 0.5
    out[1, 2] = (out[1, 2] + 0.5) * sy - 0.5
    return out


def crop_intrinsics(K: np.ndarray, x0: int, y0: int) -> np.ndarray:
    """Intrinsics of the crop whose top-left pixel is ``(x0, y0)``: float64 ``[3, 3]``.

    Example:
        >>> crop_intrinsics(centred_intrinsics(10.0, 8, 8), 2, 1)[:2, 2].tolist()
        [1.5, 2.5]
    """
    out = _pinhole(K, "crop_intrinsics")
    out[0, 2] -= x0
    out[1, 2] -= y0
    return out


def flip_intrinsics(K: np.ndarray, width: int) -> np.ndarray:
    """Intrinsics after a horizontal flip of a ``width``-pixel image: float64 ``[3, 3]``.

    Column ``u`` moves to ``width − 1 − u``: ``cx′ = width − 1 − cx``; the skew changes sign
    (module docstring). Upstream's ``width − cx`` is half a pixel off.
    """
    out = _pinhole(K, "flip_intrinsics")
    out[0, 1] = -out[0, 1]
    out[0, 2] = (width - 1) - out[0, 2]
    return out


# --- projection (NumPy) ----------------------------------------------------------------------


def unit_depth_rays(K: np.ndarray, height: int, width: int) -> np.ndarray:
    """float64 ``[2, H, W]``: x and y of ``K⁻¹ (u, v, 1)ᵀ`` for every pixel centre (z = 1), so
    a ray parameter along them is the z-depth."""
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    y = (v - K[1, 2]) / K[1, 1]
    x = (u - K[0, 2] - K[0, 1] * y) / K[0, 0]
    return np.stack([x, y])


def project_points(K: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates ``(u, v)`` ``[...]`` of camera-frame points ``[..., 3]``.

    No check on ``Z``: points on or behind the camera plane give inf/NaN or mirrored pixels
    (callers mask them; wrap in ``np.errstate`` where ``Z`` can be 0).
    """
    X, Y, Z = points[..., 0], points[..., 1], points[..., 2]
    return (K[0, 0] * X + K[0, 1] * Y) / Z + K[0, 2], K[1, 1] * Y / Z + K[1, 2]


# --- projection (torch) ----------------------------------------------------------------------

# Points closer than this to the camera plane (metres) are not projectable; the division uses
# the same floor (SC-SfMLearner's cam2pixel clamps Z at 1e-3).
MIN_PROJECTED_DEPTH = 1e-3


@dataclass(frozen=True)
class PixelGrid:
    """The K-independent pieces of a warp at one resolution (see :func:`pixel_grid`).

    Attributes:
        homogeneous: ``[3, H, W]`` pixel centres ``(u, v, 1)``.
        normalize: ``[2]`` ``(2/(W − 1), 2/(H − 1))``: pixel → ``grid_sample`` coordinate scale
            (1 along an axis of a single pixel).
    """

    homogeneous: Tensor
    normalize: Tensor


@functools.lru_cache(maxsize=16)
def pixel_grid(height: int, width: int, device: torch.device, dtype: torch.dtype) -> PixelGrid:
    """The cached :class:`PixelGrid` of ``height × width`` on ``device`` in ``dtype``.

    Shared between calls (module docstring): read it, never write it. Built outside inference
    mode, so a grid first made under ``torch.inference_mode()`` still serves training.
    """
    import torch

    with torch.inference_mode(False):
        v, u = torch.meshgrid(
            torch.arange(height, device=device, dtype=dtype),
            torch.arange(width, device=device, dtype=dtype),
            indexing="ij",
        )
        homogeneous = torch.stack([u, v, torch.ones_like(u)], dim=0)
        normalize = torch.tensor(
            [2.0 / max(width - 1, 1), 2.0 / max(height - 1, 1)], device=device, dtype=dtype
        )
    return PixelGrid(homogeneous, normalize)


def backproject(depth: Tensor, K_inv: Tensor) -> Tensor:
    """Back-project every pixel with its depth: ``X = D(p) · K⁻¹ p``.

    Args:
        depth: ``[B, 1, H, W]`` z-depth (metres).
        K_inv: ``[B, 3, 3]`` inverse intrinsics.

    Returns:
        ``[B, 3, H, W]`` points in that camera's frame.
    """
    check_shape("depth", depth, (None, 1, None, None))
    b, _, h, w = depth.shape
    check_shape("K_inv", K_inv, (b, 3, 3))
    grid = pixel_grid(h, w, depth.device, depth.dtype).homogeneous
    rays = (K_inv @ grid.view(1, 3, -1)).view(b, 3, h, w)
    return rays * depth


def project(points: Tensor, P: Tensor) -> tuple[Tensor, Tensor]:
    """Project points with a ``3 × 4`` camera matrix, e.g. ``P = K [R | t]``.

    Args:
        points: ``[B, 3, H, W]`` points (in the frame ``[R | t]`` maps from).
        P: ``[B, 3, 4]``.

    Returns:
        ``pixels`` ``[B, H, W, 2]`` image coordinates ``(u, v)`` in pixels, and ``z``
        ``[B, 1, H, W]`` depth in the camera frame (unclamped; the division uses
        ``max(z, MIN_PROJECTED_DEPTH)``).
    """
    check_shape("points", points, (None, 3, None, None))
    b, _, h, w = points.shape
    check_shape("P", P, (b, 3, 4))
    cam = P[:, :, :3] @ points.reshape(b, 3, -1) + P[:, :, 3:]  # [B, 3, HW]
    z = cam[:, 2:3]
    uv = cam[:, :2] / z.clamp(min=MIN_PROJECTED_DEPTH)
    return uv.transpose(1, 2).reshape(b, h, w, 2), z.reshape(b, 1, h, w)


def pixels_to_grid(pixels: Tensor, height: int, width: int) -> Tensor:
    """Pixel coordinates ``[B, *, *, 2]`` in an ``height × width`` image → ``grid_sample``
    coordinates for ``align_corners=True`` (module docstring)."""
    check_shape("pixels", pixels, (None, None, None, 2))
    return pixels * pixel_grid(height, width, pixels.device, pixels.dtype).normalize - 1.0
