"""GT depth carried to the size of a resized image, consistent with
:func:`thermodepth.data.preprocess.resize_thermal` and
:func:`thermodepth.camera.scale_intrinsics`: the pixel mapping of a resize (pixel centres at
integers, ``u' = s (u + 0.5) - 0.5``) is :mod:`thermodepth.camera`'s.
"""

from __future__ import annotations

import numpy as np


def _axis_candidates(n_src: int, n_dst: int) -> list[np.ndarray]:
    """Source indices per output index, nearest first, within the output pixel's footprint.

    Returns ``k`` arrays of shape ``[n_dst]``: candidate ``j`` of output ``i`` is the ``j``-th
    closest source pixel centre to the output centre mapped back, ``c = (i + 0.5) / s - 0.5``,
    among those within the footprint half-width ``max(0.5 / s, 0.5)`` (one pixel when enlarging:
    plain nearest). Lists shorter than ``k`` are padded with their nearest candidate.
    """
    s = n_dst / n_src
    centre = (np.arange(n_dst) + 0.5) / s - 0.5
    half = max(0.5 / s, 0.5)
    reach = int(np.ceil(half)) + 1
    offsets = np.arange(-reach, reach + 1)
    cand = np.floor(centre)[:, None].astype(np.int64) + offsets[None, :]  # [n_dst, 2 reach + 1]
    dist = np.abs(cand - centre[:, None])
    # Exclude candidates outside the footprint or the image; a tie (centre halfway between
    # two source pixels) goes to the lower index, deterministically (stable sort).
    outside = (dist > half + 1e-9) | (cand < 0) | (cand >= n_src)
    nearest = np.clip(np.rint(centre - 1e-9), 0, n_src - 1).astype(np.int64)
    dist = np.where(outside, np.inf, dist)
    order = np.argsort(dist, axis=1, kind="stable")
    cand = np.take_along_axis(cand, order, axis=1)
    valid = np.take_along_axis(~outside, order, axis=1)
    k = max(1, int(valid.sum(axis=1).max()))
    cand = np.where(valid, cand, nearest[:, None])[:, :k]
    return [cand[:, j] for j in range(k)]


def resize_depth(depth: np.ndarray, height: int, width: int) -> np.ndarray:
    """Carry a GT depth map ``[H, W]`` (0 = no measurement) to ``[height, width]``.

    Masked nearest resampling: each output pixel takes the *valid* source sample closest to its
    centre among those its footprint covers (see :func:`_axis_candidates`), and 0 if the whole
    footprint is invalid. No two depths are ever averaged, so no value is made up across an
    invalid hole or a depth discontinuity; every output value is one of the input values.
    Geometry follows the same pixel mapping as ``resize_thermal`` and
    :func:`thermodepth.camera.scale_intrinsics`.

    Returns:
        float32 ``[height, width]``.
    """
    if depth.ndim != 2:
        raise ValueError(f"resize_depth: expected [H, W], got shape {depth.shape}")
    if height <= 0 or width <= 0:
        raise ValueError(f"resize_depth: size must be positive, got {(height, width)}")
    depth = np.asarray(depth, dtype=np.float32)
    h, w = depth.shape
    if (h, w) == (height, width):
        return depth.copy()
    rows = _axis_candidates(h, height)
    cols = _axis_candidates(w, width)
    # Visit 2-D candidates nearest first (by per-axis rank), filling only still-empty pixels.
    pairs = sorted(
        ((a, b) for a in range(len(rows)) for b in range(len(cols))),
        key=lambda ab: (ab[0] ** 2 + ab[1] ** 2, ab),
    )
    out = np.zeros((height, width), dtype=np.float32)
    filled = np.zeros((height, width), dtype=bool)
    for a, b in pairs:
        sample = depth[rows[a][:, None], cols[b][None, :]]
        take = ~filled & (sample > 0)
        out[take] = sample[take]
        filled |= take
        if filled.all():
            break
    return out
