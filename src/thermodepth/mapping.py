"""Temporal-consistent thermal mapping (paper Sec. IV): TCTR, LDE, the baselines, ``map_group``.

The network sees raw thermal counts; the *loss* sees a mapped version of each training group
``[I_{t-k}, I_t, I_{t+k}]``. The paper's mapping has two steps:

* **TCTR** (temporal consistent thermal radiation rearrangement, Eq. (1)–(2)),
  :func:`rearrange_group`: one histogram over the whole group, ``n_bins`` equal bins between the
  group's global ``t_min`` and ``t_max``; each bin ``[b_i, b_{i+1})`` (the last one closed, so
  ``t_max`` belongs to it) is stretched or squeezed to a width proportional to its sample count::

      x' = α_i · (x − b_i) / (b_{i+1} − b_i) + b'_i,   α_i = n_i / Σ_j n_j,   b'_i = Σ_{j<i} α_j

  Because ``n_i``, ``α_i`` and ``b'_i`` are shared by every frame of the group, the same raw value
  maps to the same output in every frame (the temporal consistency the photometric loss needs).
  The map is continuous and non-decreasing in ``x``; empty bins get ``α_i = 0`` and take no
  output range.
* **LDE** (local detail enhancement, Eq. (10)), :func:`enhance_local`: OpenCV CLAHE with clip
  limit ε on ``tile_grid × tile_grid`` tiles, per frame, on the 8-bit image.

:func:`map_group` is the fused hot path the cache stores (uint8). For integer raw input it builds
one lookup table over the group's value range ``[t_min, t_max]`` straight to 8 bits, so its cost
is one ``bincount`` + one gather over the pixels, independent of ``n_bins``.

Deviations from upstream (ThermalMonoDepth ``TensorThermalRearrange``), on purpose:

* Upstream skips a bin's offset increment when the bin is empty *in the current frame*, although
  the histogram counts the whole group; the same raw level can then map differently in two frames
  of one group. Eq. (2) has no such skip; we implement the equation (group-consistent).
* Upstream first clips/scales the group to its "local window" (mean of the per-frame minima and
  maxima, clipping the extremes of the other frames) and builds the histogram on that; Eq. (1)
  uses the group's global min–max, which we follow (``local_window`` is kept as a baseline).
* Upstream's bin masks are ``(b_i, b_{i+1}]`` while its ``torch.histc`` counts ``[b_i, b_{i+1})``;
  we use the paper's ``[b_i, b_{i+1})`` for both (the map is continuous, so this only decides
  which bin's count a value on an edge adds to).
* 8-bit conversion: upstream truncates ``(x·255).astype(uint8)``, which maps only ``x == 1`` to
  255 and biases every level down by half a step. We round to nearest (:func:`to_uint8`).

Baselines (``mapping.method``): ``raw`` (group min–max of the raw counts, the ablation's *Base*),
``local_window`` (Shin et al. 2021, "Shin(T)": clip to the mean per-frame min/max and scale),
``per_frame`` (per-frame min–max, a camera's normalized output; temporally inconsistent, kept to
demonstrate it), ``tctr`` (TCTR without LDE), ``tctr_lde`` (the paper).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np

from thermodepth.params import MappingParams

MappingMethod = Literal["tctr_lde", "tctr", "raw", "local_window", "per_frame"]

# Integer groups whose value range is at most this many levels use a lookup table over the range
# (14-bit raw counts: <= 16384 entries); wider ranges fall back to the per-pixel float path.
_MAX_LUT_SIZE = 1 << 20
# cv2.calcHist returns float32 counts: exact while a group has fewer pixels than this.
_MAX_EXACT_CALCHIST = 1 << 24


# --- validation and 8-bit conversion ----------------------------------------------------------
def _check_group(frames: np.ndarray, name: str) -> np.ndarray:
    """Validate a group ``[K, H, W]`` of real, finite values; return it as an ndarray."""
    frames = np.asarray(frames)
    if frames.ndim != 3:
        raise ValueError(f"{name}: expected a group [K, H, W], got shape {frames.shape}")
    if frames.size == 0:
        raise ValueError(f"{name}: empty group, shape {frames.shape}")
    if frames.dtype == np.bool_ or not (
        np.issubdtype(frames.dtype, np.integer) or np.issubdtype(frames.dtype, np.floating)
    ):
        raise ValueError(f"{name}: expected real (integer or float) values, got {frames.dtype}")
    if np.issubdtype(frames.dtype, np.floating) and not np.isfinite(frames).all():
        raise ValueError(f"{name}: group contains NaN or inf")
    return frames


def _check_unit_image(image: np.ndarray, name: str) -> np.ndarray:
    image = np.asarray(image)
    if image.ndim != 2:
        raise ValueError(f"{name}: expected an image [H, W], got shape {image.shape}")
    if image.size == 0:
        raise ValueError(f"{name}: empty image, shape {image.shape}")
    if not np.issubdtype(image.dtype, np.floating):
        raise ValueError(f"{name}: expected a float image in [0, 1], got {image.dtype}")
    if not np.isfinite(image).all():
        raise ValueError(f"{name}: image contains NaN or inf")
    return image


def to_uint8(image: np.ndarray) -> np.ndarray:
    """8-bit version of a [0, 1] image (any shape): ``rint(clip(x, 0, 1) · 255)`` as uint8.

    Round to nearest, not upstream's truncation (see the module docstring).
    """
    scaled = np.clip(np.asarray(image, dtype=np.float32), 0.0, 1.0) * np.float32(255.0)
    return np.rint(scaled).astype(np.uint8)


# --- TCTR, Eq. (1)-(2) --------------------------------------------------------------------------
class _Rearrangement:
    """The per-group piecewise-linear map of Eq. (2): bin edges, α_i and b'_i of one group.

    Every output value goes through :meth:`apply`, so the lookup-table path and the per-pixel path
    are the same arithmetic (bit-identical results).
    """

    def __init__(self, t_min: float, t_max: float, n_bins: int) -> None:
        self.t_min = float(t_min)
        self.t_max = float(t_max)
        self.n_bins = n_bins
        # b_0 .. b_N: equal bins over the group's global [t_min, t_max] (Eq. (1)).
        self.edges = np.linspace(self.t_min, self.t_max, n_bins + 1, dtype=np.float64)
        self.width = (self.t_max - self.t_min) / n_bins
        self.alpha = np.zeros(n_bins, dtype=np.float64)
        self.offset = np.zeros(n_bins, dtype=np.float64)

    def bin_index(self, values: np.ndarray) -> np.ndarray:
        """Bin ``i`` with ``b_i <= x < b_{i+1}``; ``t_max`` goes to the last bin. Same shape."""
        # Searching only the interior edges makes the last bin closed and needs no clipping.
        return np.searchsorted(self.edges[1:-1], values, side="right")

    def set_counts(self, counts: np.ndarray) -> None:
        """α_i = n_i / Σ n_j and b'_i = Σ_{j<i} α_j from the group's histogram ``[n_bins]``."""
        counts = counts.astype(np.float64)
        self.alpha = counts / counts.sum()
        self.offset = np.concatenate(([0.0], np.cumsum(self.alpha)[:-1]))

    def apply(self, values: np.ndarray, bins: np.ndarray) -> np.ndarray:
        """Eq. (2) for float64 ``values`` in bins ``bins`` (same shape) → float32 in [0, 1]."""
        scale = self.alpha / self.width
        out = (values - self.edges[bins]) * scale[bins] + self.offset[bins]
        return np.clip(out, 0.0, 1.0).astype(np.float32)


def _check_n_bins(n_bins: int) -> None:
    if isinstance(n_bins, bool) or not isinstance(n_bins, int | np.integer) or n_bins < 1:
        raise ValueError(f"n_bins must be a positive integer, got {n_bins!r}")


def _level_counts(
    frames: np.ndarray, index: np.ndarray, t_min: int, t_max: int, base: int
) -> np.ndarray:
    """Pixel count of each integer level ``t_min .. t_max`` of the group, ``[t_max - t_min + 1]``.

    Returns float32 or int64 counts.
    """
    if frames.dtype in (np.uint8, np.uint16) and frames.size < _MAX_EXACT_CALCHIST:
        # OpenCV's histogram is ~3x faster than np.bincount on 16-bit input; with one bin per
        # level over [t_min, t_max + 1) its bin index is exact, and its float32 counts are exact
        # below 2**24 pixels.
        image = np.ascontiguousarray(frames).reshape(-1, frames.shape[-1])
        hist = cv2.calcHist([image], [0], None, [t_max - t_min + 1], [t_min, t_max + 1])
        return hist.ravel()
    return np.bincount(index.ravel(), minlength=t_max - base + 1)[t_min - base :]


def _level_table(frames: np.ndarray, n_bins: int) -> tuple[np.ndarray, np.ndarray] | None:
    """Eq. (2) at every integer level of a non-constant integer group, as a lookup table.

    Returns ``(table, index)`` with ``table[index]`` equal to the rearranged group: ``table``
    float32 ``[levels]``, ``index`` ``[K, H, W]``; ``None`` when the input is not integer or its
    range is too wide for a table. The histogram comes from one count per level, regrouped into
    the ``n_bins`` bins, so the cost is O(pixels + levels), independent of ``n_bins``.
    """
    if not np.issubdtype(frames.dtype, np.integer):
        return None
    t_min, t_max = int(frames.min()), int(frames.max())
    if t_min == t_max or t_max - t_min + 1 > _MAX_LUT_SIZE:
        return None
    if np.issubdtype(frames.dtype, np.unsignedinteger) and t_max + 1 <= _MAX_LUT_SIZE:
        # Unsigned raw counts index the table directly (entries below t_min are never read):
        # saves a full-size int64 subtraction, which costs as much as the gather itself.
        base, index = 0, frames
    else:
        base, index = t_min, frames.astype(np.int64) - t_min
    level_counts = _level_counts(frames, index, t_min, t_max, base)
    rearr = _Rearrangement(t_min, t_max, n_bins)
    levels = np.arange(t_min, t_max + 1, dtype=np.float64)
    level_bins = rearr.bin_index(levels)
    rearr.set_counts(np.bincount(level_bins, weights=level_counts, minlength=n_bins))
    table = np.zeros(t_max - base + 1, dtype=np.float32)
    table[t_min - base :] = rearr.apply(levels, level_bins)
    return table, index


def rearrange_group(frames: np.ndarray, n_bins: int) -> np.ndarray:
    """TCTR, Eq. (1)–(2), over one group of raw frames.

    Args:
        frames: ``[K, H, W]`` raw values (any integer or float dtype), one group.
        n_bins: number of equal histogram bins N_bin over the group's ``[t_min, t_max]``.

    Returns:
        float32 ``[K, H, W]`` in [0, 1]. The same raw value maps to the same output in every frame;
        a constant group maps to zeros.

    Example:
        >>> g = np.array([[[0, 1, 2, 9]]], dtype=np.uint16)  # bins [0,3) [3,6) [6,9]: n = 3, 0, 1
        >>> rearrange_group(g, 3).tolist()
        [[[0.0, 0.25, 0.5, 1.0]]]
    """
    frames = _check_group(frames, "rearrange_group")
    _check_n_bins(n_bins)
    t_min, t_max = frames.min(), frames.max()
    if t_min == t_max:
        return np.zeros(frames.shape, dtype=np.float32)
    level_table = _level_table(frames, n_bins)
    if level_table is not None:
        table, index = level_table
        return np.take(table, index)
    values = frames.astype(np.float64)
    rearr = _Rearrangement(float(t_min), float(t_max), n_bins)
    bins = rearr.bin_index(values)
    rearr.set_counts(np.bincount(bins.ravel(), minlength=n_bins))
    return rearr.apply(values, bins)


# --- LDE, Eq. (10) ------------------------------------------------------------------------------
def _clahe(clip_limit: float, tile_grid: int) -> cv2.CLAHE:
    if not clip_limit > 0:
        raise ValueError(f"clip_limit must be > 0, got {clip_limit!r}")
    if isinstance(tile_grid, bool) or not isinstance(tile_grid, int | np.integer) or tile_grid < 1:
        raise ValueError(f"tile_grid must be a positive integer, got {tile_grid!r}")
    return cv2.createCLAHE(clipLimit=float(clip_limit), tileGridSize=(int(tile_grid),) * 2)


def _enhance_uint8(images: np.ndarray, clip_limit: float, tile_grid: int) -> np.ndarray:
    """CLAHE per frame of uint8 ``[K, H, W]`` → uint8 ``[K, H, W]`` (a new array)."""
    _check_tiles(images.shape[-2:], tile_grid)
    clahe = _clahe(clip_limit, tile_grid)
    return np.stack([clahe.apply(np.ascontiguousarray(im)) for im in images])


def _check_tiles(shape: tuple[int, ...], tile_grid: int) -> None:
    # Every CLAHE tile must hold at least one pixel row and column; past that OpenCV pads the
    # image up to the grid and a grid of 1000 on 256x320 runs for minutes.
    if tile_grid > min(shape):
        raise ValueError(
            f"tile_grid {tile_grid} is larger than the {shape[0]}x{shape[1]} frame: CLAHE tiles "
            "must hold pixels (mapping.tile_grid)"
        )


def enhance_local(image: np.ndarray, clip_limit: float, tile_grid: int = 8) -> np.ndarray:
    """LDE: OpenCV CLAHE (clip limit ε, ``tile_grid``×``tile_grid`` tiles) on the 8-bit image.

    Args:
        image: float ``[H, W]`` in [0, 1] (e.g. one frame of :func:`rearrange_group`).
        clip_limit: CLAHE clip limit ε (paper: indoor 3, outdoor 2).
        tile_grid: tiles per side (paper: 8).

    Returns:
        float32 ``[H, W]`` in [0, 1] (multiples of 1/255).
    """
    image = _check_unit_image(image, "enhance_local")
    _check_tiles(image.shape, tile_grid)
    out = _clahe(clip_limit, tile_grid).apply(to_uint8(image))
    return out.astype(np.float32) / np.float32(255.0)


# --- the paper's full mapping (hot path) --------------------------------------------------------
def rearrange_group_uint8(frames: np.ndarray, n_bins: int) -> np.ndarray:
    """``to_uint8(rearrange_group(frames, n_bins))`` fused: uint8 ``[K, H, W]``.

    For integer input the lookup table goes straight to 8 bits (one uint8 gather per pixel).
    """
    frames = _check_group(frames, "rearrange_group_uint8")
    _check_n_bins(n_bins)
    level_table = _level_table(frames, n_bins)
    if level_table is None:
        return to_uint8(rearrange_group(frames, n_bins))
    table, index = level_table
    # np.take is ~2x faster than fancy indexing for a small table and a uint16 index array.
    return np.take(to_uint8(table), index)


def map_group(
    frames: np.ndarray, n_bins: int = 30, clip_limit: float = 2.0, tile_grid: int = 8
) -> np.ndarray:
    """The paper's mapping as the cache stores it: TCTR over the group, then LDE per frame.

    Args:
        frames: ``[K, H, W]`` raw values of one group (uint16 raw counts in the pipeline).
        n_bins: TCTR bins N_bin (paper: 30).
        clip_limit: CLAHE clip limit ε (paper: indoor 3, outdoor 2).
        tile_grid: CLAHE tiles per side (paper: 8).

    Returns:
        uint8 ``[K, H, W]``; equal to ``enhance_local(rearrange_group(frames)[k])`` · 255 per frame.
    """
    return _enhance_uint8(rearrange_group_uint8(frames, n_bins), clip_limit, tile_grid)


# --- baselines ------------------------------------------------------------------------------------
def _scale_to_window(
    frames: np.ndarray, lo: np.ndarray | np.float64, hi: np.ndarray | np.float64
) -> np.ndarray:
    """``clip((x − lo) / (hi − lo), 0, 1)`` as float32, zeros where ``hi == lo`` (broadcasting)."""
    values = frames.astype(np.float64)
    span = hi - lo
    safe = np.where(span > 0, span, 1.0)
    out = np.where(span > 0, (values - lo) / safe, 0.0)
    return np.clip(out, 0.0, 1.0).astype(np.float32)


def normalize_group(frames: np.ndarray) -> np.ndarray:
    """``raw`` baseline (*Base*): group min–max of the raw values → float32 ``[K, H, W]``."""
    frames = _check_group(frames, "normalize_group")
    return _scale_to_window(frames, np.float64(frames.min()), np.float64(frames.max()))


def normalize_local_window(frames: np.ndarray) -> np.ndarray:
    """``local_window`` baseline (Shin et al. 2021): window = mean per-frame min and max.

    Frames whose extremes lie outside the window are clipped to it (upstream
    ``ArrayToTensorWithLocalWindow`` with trust ratio 1). float32 ``[K, H, W]`` in [0, 1].
    """
    frames = _check_group(frames, "normalize_local_window")
    lo = frames.min(axis=(1, 2)).astype(np.float64).mean()
    hi = frames.max(axis=(1, 2)).astype(np.float64).mean()
    return _scale_to_window(frames, np.float64(lo), np.float64(hi))


def normalize_per_frame(frames: np.ndarray) -> np.ndarray:
    """``per_frame`` baseline: each frame's own min–max (temporally inconsistent by design)."""
    frames = _check_group(frames, "normalize_per_frame")
    lo = frames.min(axis=(1, 2), keepdims=True).astype(np.float64)
    hi = frames.max(axis=(1, 2), keepdims=True).astype(np.float64)
    return _scale_to_window(frames, lo, hi)


# --- method registry (params: mapping.method) ---------------------------------------------------
MethodFn = Callable[[np.ndarray, int, float, int], np.ndarray]

METHODS: dict[str, MethodFn] = {
    "tctr_lde": lambda f, n, c, t: map_group(f, n, c, t),
    "tctr": lambda f, n, c, t: rearrange_group_uint8(f, n),
    "raw": lambda f, n, c, t: to_uint8(normalize_group(f)),
    "local_window": lambda f, n, c, t: to_uint8(normalize_local_window(f)),
    "per_frame": lambda f, n, c, t: to_uint8(normalize_per_frame(f)),
}
"""``mapping.method`` → function ``(frames [K,H,W], n_bins, clip_limit, tile_grid) -> uint8``.
Methods without LDE ignore ``clip_limit``/``tile_grid``; baselines also ignore ``n_bins``."""


def apply_method(
    frames: np.ndarray, method: str, n_bins: int, clip_limit: float, tile_grid: int
) -> np.ndarray:
    """Map one group with the method named by ``mapping.method``: uint8 ``[K, H, W]``.

    Raises:
        ValueError: unknown method, or an invalid group (see :func:`rearrange_group`).
    """
    try:
        fn = METHODS[method]
    except KeyError:
        raise ValueError(
            f"unknown mapping method {method!r} (known: {', '.join(METHODS)})"
        ) from None
    return fn(frames, n_bins, clip_limit, tile_grid)


Mapper = Callable[[np.ndarray], np.ndarray]
"""On-the-fly mapping: raw group uint16 ``[L, H, W]`` → uint8 ``[L, H, W]``."""


@dataclass(frozen=True)
class GroupMapping:
    """The map stage's mapping of one scene type, as a :data:`Mapper`.

    Same function (:func:`apply_method`) and parameters as
    :func:`thermodepth.mapcache.write_cache`: ``mapping.method``, ``n_bins``, this scene's
    ``clip_limit`` and ``tile_grid``, so the two loss-image orders differ only in the order.
    """

    method: str
    n_bins: int
    clip_limit: float
    tile_grid: int

    @classmethod
    def from_params(cls, params: MappingParams, scene: str) -> GroupMapping:
        """The mapping of ``scene`` (``indoor``/``outdoor``) from the ``mapping`` section."""
        return cls(params.method, params.n_bins, params.clip_for(scene), params.tile_grid)

    def __call__(self, raw: np.ndarray) -> np.ndarray:
        """Raw group ``[L, H, W]`` (uint16) → mapped uint8 ``[L, H, W]``."""
        return apply_method(raw, self.method, self.n_bins, self.clip_limit, self.tile_grid)


def apply_method_float(
    frames: np.ndarray, method: str, n_bins: int, clip_limit: float, tile_grid: int
) -> np.ndarray:
    """:func:`apply_method` as float32 ``[K, H, W]`` in [0, 1] (multiples of 1/255)."""
    return apply_method(frames, method, n_bins, clip_limit, tile_grid).astype(np.float32) / 255.0
