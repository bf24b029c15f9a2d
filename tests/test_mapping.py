"""TCTR (Eq. (1)–(2)), LDE (CLAHE), the baselines and the method registry of thermodepth.mapping.

Expected values of the hand-made groups are worked out in the comments from the equation:
edges ``b_i`` split ``[t_min, t_max]`` into equal bins ``[b_i, b_{i+1})`` (last one closed),
``α_i = n_i / Σ n``, ``b'_i = Σ_{j<i} α_j``, ``x' = α_i (x − b_i) / (b_{i+1} − b_i) + b'_i``.
"""

from __future__ import annotations

import typing

import cv2
import numpy as np
import pytest

from thermodepth.mapping import (
    METHODS,
    apply_method,
    apply_method_float,
    enhance_local,
    map_group,
    normalize_group,
    normalize_local_window,
    normalize_per_frame,
    rearrange_group,
    rearrange_group_uint8,
    to_uint8,
)
from thermodepth.params import MappingParams


def _reference_rearrange(frames: np.ndarray, n_bins: int) -> np.ndarray:
    """Eq. (1)–(2) written as a plain loop over bins (independent of the vectorized code)."""
    x = frames.astype(np.float64)
    t_min, t_max = x.min(), x.max()
    width = (t_max - t_min) / n_bins
    edges = [t_min + i * width for i in range(n_bins + 1)]
    out = np.zeros_like(x)
    masks = []
    for i in range(n_bins):
        upper = x <= t_max if i == n_bins - 1 else x < edges[i + 1]
        masks.append((x >= edges[i]) & upper)
    total = x.size
    offset = 0.0
    for i, mask in enumerate(masks):
        alpha = mask.sum() / total
        out[mask] = alpha * (x[mask] - edges[i]) / width + offset
        offset += alpha
    return out


def _realistic_group(rng: np.random.Generator, shape: tuple[int, int] = (24, 32)) -> np.ndarray:
    """uint16 group [3, H, W]: near-ambient texture, a hot object with a halo, a cold patch."""
    h, w = shape
    yy, xx = np.mgrid[0:h, 0:w]
    frames = []
    for k in range(3):
        base = 8000 + 15 * np.sin(xx / 3.0 + k) + rng.normal(0, 4, shape)
        halo = 3000 * np.exp(-((xx - 8 - 2 * k) ** 2 + (yy - 8) ** 2) / 20.0)
        img = base + halo
        img[18:22, 25:30] = 6000 + k
        frames.append(img)
    return np.clip(np.rint(frames), 0, 2**14 - 1).astype(np.uint16)


# --- Eq. (2) on hand-made groups ----------------------------------------------------------------
def test_eq2_uneven_bins_one_frame() -> None:
    # t = [0, 9], 3 bins [0,3) [3,6) [6,9]: n = (3, 0, 1), α = (3/4, 0, 1/4), b' = (0, 3/4, 3/4).
    # x=1: 3/4·1/3 = 1/4;  x=2: 1/2;  x=9 (last bin, closed): 1/4·1 + 3/4 = 1.
    group = np.array([[[0, 1, 2, 9]]], dtype=np.uint16)
    np.testing.assert_allclose(rearrange_group(group, 3), [[[0.0, 0.25, 0.5, 1.0]]], atol=1e-7)


def test_eq2_two_frame_group_exact() -> None:
    # Values {0, 2, 4, 8} and {3, 2, 6, 8}; t = [0, 8], 4 bins of width 2.
    # n = ([0,2): {0}, [2,4): {2,2,3}, [4,6): {4}, [6,8]: {6,8,8}) = (1, 3, 1, 3), Σ = 8.
    # α = (1, 3, 1, 3)/8, b' = (0, 1, 4, 5)/8.
    # x=2 → 1/8; x=3 → 3/8·1/2 + 1/8 = 5/16; x=4 → 4/8; x=6 → 5/8; x=8 → 3/8 + 5/8 = 1.
    group = np.array([[[0, 2], [4, 8]], [[3, 2], [6, 8]]], dtype=np.uint16)
    expected = [[[0.0, 0.125], [0.5, 1.0]], [[0.3125, 0.125], [0.625, 1.0]]]
    for dtype in (np.uint8, np.uint16, np.int32, np.float32, np.float64):
        out = rearrange_group(group.astype(dtype), 4)
        assert out.dtype == np.float32 and out.shape == (2, 2, 2)
        np.testing.assert_allclose(out, expected, atol=1e-7, err_msg=str(dtype))


def test_empty_bins_take_no_output_range() -> None:
    # t = [0, 10], 10 bins of width 1: n = (1, 1, 0, ..., 0, 2) → α = (1/4, 1/4, 0, ..., 1/2).
    # b'_2 = ... = b'_9 = 1/2: the seven empty bins between 1 and 9 are squeezed to nothing.
    group = np.array([[[0, 1, 9, 10]]], dtype=np.uint16)
    np.testing.assert_allclose(rearrange_group(group, 10), [[[0.0, 0.25, 0.5, 1.0]]], atol=1e-7)


def test_values_on_interior_edges_count_in_upper_bin() -> None:
    # t = [0, 6], 2 bins [0,3) [3,6]: 3 lies on the edge and belongs to the upper bin.
    # n = (1, 3) → α = (1/4, 3/4): x=3 → b'_1 = 1/4 (it would be 3/4 if counted in the lower bin).
    group = np.array([[[0, 3, 3, 6]]], dtype=np.uint16)
    np.testing.assert_allclose(rearrange_group(group, 2), [[[0.0, 0.25, 0.25, 1.0]]], atol=1e-7)


def test_float_values_on_exact_edges() -> None:
    # Dyadic edges 0, .25, .5, .75, 1 are exact in binary: n = (1, 1, 1, 3), α = (1, 1, 1, 3)/6,
    # b' = (0, 1, 2, 3)/6; every value sits on the left edge of its bin → x' = b'_i; t_max → 1.
    group = np.array([[[0.0, 0.25, 0.5], [0.75, 1.0, 1.0]]])
    expected = [[[0.0, 1 / 6, 2 / 6], [3 / 6, 1.0, 1.0]]]
    np.testing.assert_allclose(rearrange_group(group, 4), expected, atol=1e-7)


def test_two_values_map_to_zero_and_one() -> None:
    group = np.array([[[5, 5], [7, 5]], [[5, 7], [7, 7]]], dtype=np.uint16)
    out = rearrange_group(group, 30)
    np.testing.assert_array_equal(out, np.where(group == 5, 0.0, 1.0))


def test_mass_in_one_bin_gets_its_share_of_the_range() -> None:
    # Ten values in [0, 1) and one at t_max = 4, 4 bins of width 1: α_0 = 10/11, b'_3 = 10/11.
    # x in bin 0 → 10/11 · x; the outlier's bin keeps only 1/11 of the output range.
    values = np.array([*np.arange(10) / 10.0, 4.0])
    out = rearrange_group(values.reshape(1, 1, -1), 4).ravel()
    np.testing.assert_allclose(out[:10], 10 / 11 * values[:10], atol=1e-7)
    assert out[10] == pytest.approx(1.0)


def test_one_bin_is_min_max_normalization() -> None:
    group = _realistic_group(np.random.default_rng(1))
    np.testing.assert_allclose(rearrange_group(group, 1), normalize_group(group), atol=1e-6)


@pytest.mark.parametrize("dtype", [np.uint16, np.float32])
def test_constant_group_maps_to_zeros(dtype: type) -> None:
    group = np.full((3, 4, 5), 1234, dtype=dtype)
    out = rearrange_group(group, 30)
    assert out.dtype == np.float32 and not np.isnan(out).any()
    np.testing.assert_array_equal(out, 0.0)
    np.testing.assert_array_equal(rearrange_group_uint8(group, 30), 0)


# --- invariants ---------------------------------------------------------------------------------
@pytest.mark.parametrize("n_bins", [1, 7, 30, 40])
def test_matches_loop_reference_on_realistic_groups(n_bins: int) -> None:
    group = _realistic_group(np.random.default_rng(n_bins))
    expected = _reference_rearrange(group, n_bins)
    np.testing.assert_allclose(rearrange_group(group, n_bins), expected, atol=1e-6)
    noisy = group.astype(np.float64) + np.random.default_rng(0).uniform(0, 1, group.shape)
    np.testing.assert_allclose(rearrange_group(noisy, n_bins), _reference_rearrange(noisy, n_bins),
                               atol=1e-6)  # fmt: skip


def test_monotone_non_decreasing_in_the_raw_value() -> None:
    rng = np.random.default_rng(2)
    for group in (_realistic_group(rng), rng.lognormal(0, 2, (3, 16, 16))):
        order = np.argsort(group, axis=None, kind="stable")
        out = rearrange_group(group, 30).ravel()[order]
        assert np.all(np.diff(out.astype(np.float64)) >= 0)
        assert out[0] == 0.0 and out[-1] == pytest.approx(1.0)


def test_group_consistency_same_raw_value_same_output() -> None:
    # Frame 2 alone holds a hot object: in frame 0 and 1 many bins are empty. A per-frame empty-bin
    # skip (upstream) would shift the offsets of frames 0/1; Eq. (2) maps each level identically.
    rng = np.random.default_rng(3)
    group = rng.integers(8000, 8040, (3, 20, 20)).astype(np.uint16)
    group[2, :4, :4] = rng.integers(9000, 12000, (4, 4))
    for out in (rearrange_group(group, 30), rearrange_group_uint8(group, 30)):
        for value in np.unique(group):
            mapped = out[group == value]
            assert mapped.min() == mapped.max(), f"raw value {value} maps to several outputs"


def test_integer_table_path_equals_per_pixel_path() -> None:
    group = _realistic_group(np.random.default_rng(4))
    as_float = rearrange_group(group.astype(np.float64), 30)
    np.testing.assert_array_equal(rearrange_group(group, 30), as_float)
    np.testing.assert_array_equal(rearrange_group(group.astype(np.int64) - 9000, 30), as_float)
    np.testing.assert_array_equal(rearrange_group_uint8(group, 30), to_uint8(as_float))
    # A range too wide for a table (> 2**20 levels) takes the per-pixel path: same equation.
    wide = group.astype(np.int64) * 1000
    np.testing.assert_allclose(rearrange_group(wide, 30), _reference_rearrange(wide, 30), atol=1e-6)


@pytest.mark.parametrize(
    ("frames", "match"),
    [
        (np.zeros((4, 5)), "expected a group"),
        (np.zeros((1, 2, 4, 5)), "expected a group"),
        (np.zeros((0, 4, 5)), "empty group"),
        (np.array([[[1.0, np.nan]]]), "NaN or inf"),
        (np.array([[[1.0, np.inf]]]), "NaN or inf"),
        (np.ones((1, 2, 2), dtype=bool), "real"),
    ],
)
def test_invalid_groups_raise(frames: np.ndarray, match: str) -> None:
    for fn in (
        lambda f: rearrange_group(f, 30),
        lambda f: rearrange_group_uint8(f, 30),
        lambda f: map_group(f),
        normalize_group,
    ):
        with pytest.raises(ValueError, match=match):
            fn(frames)


def test_invalid_n_bins_raise() -> None:
    with pytest.raises(ValueError, match="n_bins"):
        rearrange_group(np.zeros((1, 2, 2)), 0)


# --- 8-bit conversion and LDE -------------------------------------------------------------------
def test_to_uint8_rounds_to_nearest() -> None:
    # 0.002·255 = 0.51 → 1 (truncation would give 0); 0.998·255 = 254.49 → 254; out of range clips.
    out = to_uint8(np.array([-0.1, 0.0, 0.0019, 0.002, 0.998, 1.0, 1.5]))
    np.testing.assert_array_equal(out, [0, 0, 0, 1, 254, 255, 255])
    assert out.dtype == np.uint8


@pytest.mark.parametrize(("clip", "tiles"), [(2.0, 8), (3.0, 4)])
def test_enhance_local_is_opencv_clahe(clip: float, tiles: int) -> None:
    image = np.random.default_rng(5).uniform(0.3, 0.5, (64, 80)).astype(np.float32)
    image[10:20, 10:20] = 0.95
    eight_bit = np.rint(image * 255).astype(np.uint8)
    expected = cv2.createCLAHE(clipLimit=clip, tileGridSize=(tiles, tiles)).apply(eight_bit)
    out = enhance_local(image, clip, tiles)
    assert out.dtype == np.float32 and out.shape == image.shape
    np.testing.assert_array_equal(np.rint(out * 255).astype(np.uint8), expected)
    assert not np.array_equal(expected, eight_bit)  # CLAHE did change the image


def test_enhance_local_validates() -> None:
    with pytest.raises(ValueError, match="expected an image"):
        enhance_local(np.zeros((2, 3, 4)), 2.0)
    with pytest.raises(ValueError, match="float image"):
        enhance_local(np.zeros((8, 8), dtype=np.uint8), 2.0)
    with pytest.raises(ValueError, match="clip_limit"):
        enhance_local(np.zeros((8, 8)), 0.0)


def test_map_group_is_tctr_then_clahe_per_frame() -> None:
    group = _realistic_group(np.random.default_rng(6), (48, 64))
    out = map_group(group, n_bins=30, clip_limit=3.0, tile_grid=4)
    assert out.dtype == np.uint8 and out.shape == group.shape
    clahe = cv2.createCLAHE(clipLimit=3.0, tileGridSize=(4, 4))
    rearranged = _reference_rearrange(group, 30)
    eight_bit = np.rint(np.clip(rearranged, 0, 1).astype(np.float32) * 255).astype(np.uint8)
    # The reference rounds from float64; allow the rare one-level tie flip before CLAHE.
    expected = np.stack([clahe.apply(im) for im in eight_bit])
    assert np.mean(out == expected) > 0.99
    tctr = rearrange_group(group, 30)
    for k in range(3):
        np.testing.assert_array_equal(out[k], np.rint(enhance_local(tctr[k], 3.0, 4) * 255))


# --- baselines and registry ---------------------------------------------------------------------
def test_baselines_by_hand() -> None:
    group = np.array([[[0, 10]], [[2, 6]]], dtype=np.uint16)
    np.testing.assert_allclose(normalize_group(group), [[[0, 1]], [[0.2, 0.6]]], atol=1e-7)
    np.testing.assert_allclose(normalize_per_frame(group), [[[0, 1]], [[0, 1]]], atol=1e-7)
    # Local window: lo = mean(0, 2) = 1, hi = mean(10, 6) = 8; frame 0 clips at both ends.
    np.testing.assert_allclose(
        normalize_local_window(group), [[[0, 1]], [[1 / 7, 5 / 7]]], atol=1e-7
    )
    np.testing.assert_array_equal(
        apply_method(group, "local_window", 30, 2.0, 8), [[[0, 255]], [[36, 182]]]
    )


def test_per_frame_is_inconsistent_where_tctr_is_not() -> None:
    # The same raw level 8010 in both frames; a hot pixel enters frame 1 only.
    group = np.array([[[8000, 8010, 8020, 8020]], [[8000, 8010, 8020, 9000]]], dtype=np.uint16)
    per_frame = apply_method(group, "per_frame", 30, 2.0, 8)
    tctr = apply_method(group, "tctr", 30, 2.0, 8)
    assert per_frame[0, 0, 1] != per_frame[1, 0, 1]
    assert tctr[0, 0, 1] == tctr[1, 0, 1]


def test_registry_covers_the_params_literal() -> None:
    hints = typing.get_type_hints(MappingParams)
    assert set(METHODS) == set(typing.get_args(hints["method"]))


def test_apply_method_dispatch() -> None:
    group = _realistic_group(np.random.default_rng(7), (32, 40))
    np.testing.assert_array_equal(
        apply_method(group, "tctr_lde", 20, 3.0, 4), map_group(group, 20, 3.0, 4)
    )
    np.testing.assert_array_equal(
        apply_method(group, "tctr", 20, 3.0, 4), to_uint8(rearrange_group(group, 20))
    )
    np.testing.assert_array_equal(
        apply_method(group, "raw", 20, 3.0, 4), to_uint8(normalize_group(group))
    )
    for name in METHODS:
        out = apply_method(group, name, 20, 3.0, 4)
        assert out.dtype == np.uint8 and out.shape == group.shape
        as_float = apply_method_float(group, name, 20, 3.0, 4)
        np.testing.assert_allclose(as_float * 255, out, atol=1e-4)
    with pytest.raises(ValueError, match="unknown mapping method"):
        apply_method(group, "histeq", 20, 3.0, 4)
