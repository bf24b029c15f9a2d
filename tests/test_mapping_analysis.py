"""The mapping analysis (thermodepth.mapping_analysis, stage mapping_figure): analytic groups with
a known GT warp, numbers recomputed independently on a tiny synthetic run, the files written."""

from __future__ import annotations

import dataclasses
import json
import math
import struct
from pathlib import Path

import numpy as np
import pytest

from thermodepth.data.extract import select_frames
from thermodepth.mapping import METHODS, apply_method
from thermodepth.mapping_analysis import (
    TABLE_HEADER,
    GroupData,
    analyse,
    entropy_bits,
    make_groups,
    measure,
    near_ambient_gradient,
    results_table,
    summarize,
    tail_range_share,
    write_mapping_analysis,
)
from thermodepth.params import Params, load_params
from thermodepth.synth import render_sequence
from thermodepth.vivid import TEST, TRAIN

ROOT = Path(__file__).resolve().parents[1]
H, W, F, Z = 8, 16, 8.0, 2.0  # image, focal length (px), depth of the fronto-parallel plane (m)
SHIFT = 2  # px: the reference camera sits SHIFT * Z / F to the right of the target


def _plane_group(ref_shift: int) -> GroupData:
    """``[ref, tgt, tgt]`` looking at a plane at depth Z whose texture is a horizontal ramp.

    The first reference camera is translated by ``SHIFT·Z/F`` along x; ``ref_shift`` is the shift
    its *image* shows (SHIFT: consistent with the pose; 0: the image of an unmoved camera).
    """
    K = np.array([[F, 0.0, (W - 1) / 2], [0.0, F, (H - 1) / 2], [0.0, 0.0, 1.0]])
    u = np.arange(W)
    tgt = np.tile(4 * u + 20, (H, 1))  # 20 .. 80
    ref = np.tile(4 * (u + ref_shift) + 20, (H, 1))  # pixel u' shows what tgt shows at u'+shift
    frames = np.stack([ref, tgt, tgt]).astype(np.uint8)
    poses = np.tile(np.eye(4)[:3], (3, 1, 1))
    poses[0, 0, 3] = SHIFT * Z / F
    depth = np.full((3, H, W), Z, dtype=np.float32)
    return GroupData("plane", frames, depth, poses, K)


def test_warped_change_is_zero_when_the_images_follow_the_gt_motion() -> None:
    group = _plane_group(SHIFT)
    change, _, near, tail = measure(group, group.frames)
    assert change == pytest.approx(0.0, abs=1e-9)
    assert math.isnan(near)  # no temperature given
    assert tail == pytest.approx(tail_range_share(group.frames[1]))


def test_warped_change_is_the_mean_residual_over_the_range() -> None:
    """The reference image of a camera that did not move, with the pose saying it did: after
    the GT warp each valid pixel is off by the shift's 4·SHIFT levels, the other reference
    (the target itself) by 0. Valid: the first reference loses the SHIFT columns it cannot
    see; mean = 8·n_a / (n_a + n_b), over the group's range (88 − 20 → 80 − 20 here)."""
    group = _plane_group(0)
    change = measure(group, group.frames)[0]
    n_a, n_b = H * (W - SHIFT), H * W
    span = 80 - 20
    assert change == pytest.approx(4 * SHIFT * n_a / (n_a + n_b) / span, rel=1e-9)


def test_entropy_bits_analytic() -> None:
    assert entropy_bits(np.zeros((4, 4), np.uint8)) == 0.0
    assert entropy_bits(np.array([[0, 255], [0, 255]], np.uint8)) == pytest.approx(1.0)
    assert entropy_bits(np.arange(256, dtype=np.uint8).reshape(16, 16)) == pytest.approx(8.0)


def test_near_ambient_gradient_reads_only_the_near_ambient_pixels() -> None:
    """Columns 0–7: a ramp of 3 levels per column at ~293 K (the median); columns 8–11: a hot
    object (330 K) with a ramp of 9 levels per column. Near ambient are the interior columns
    1–7: gradient 3 in 1–6, and column 7's central difference spans the edge, (172 − 18) / 2."""
    h, w = 6, 12
    cols = np.arange(w)
    image = np.tile(np.where(cols < 8, 3 * cols, 100 + 9 * cols), (h, 1)).astype(np.uint8)
    temperature = np.tile(np.where(cols < 8, 293.0 + 0.1 * cols, 330.0), (h, 1))
    edge = (172 - 18) / 2
    expected = math.sqrt((6 * 3**2 + edge**2) / 7)
    assert near_ambient_gradient(image, temperature, band=3.0) == pytest.approx(expected)
    # a band that takes in the hot object too also averages its ramp (9) and the edge (col 8)
    wide = near_ambient_gradient(image, temperature, band=50.0)
    expected_wide = math.sqrt((6 * 3**2 + edge**2 + ((100 + 81 - 21) / 2) ** 2 + 2 * 9**2) / 10)
    assert wide == pytest.approx(expected_wide)
    # no pixel within 0.01 K of the median of a steep temperature ramp: NaN
    assert math.isnan(near_ambient_gradient(image, np.tile(10.0 * cols, (h, 1)), band=0.01))


def test_tail_range_share_analytic() -> None:
    """999 pixels spread 0..100 and one hot pixel at 255: the top 1 % (10 pixels) holds the
    jump from ~99 to 255, so the tails take ~61 % of the range; a uniform ramp ~2 %."""
    spread = np.append(np.linspace(0, 100, 999), 255.0)
    share = tail_range_share(spread)
    q_lo, q_hi = np.quantile(spread, [0.01, 0.99])
    assert share == pytest.approx(1 - (q_hi - q_lo) / 255.0)
    assert 0.55 < share < 0.65
    assert tail_range_share(np.linspace(0, 255, 1000)) == pytest.approx(0.02, abs=1e-3)
    assert math.isnan(tail_range_share(np.full((4, 4), 7)))


def test_results_table_recomputes_mean_worst_and_entropy() -> None:
    nan = float("nan")
    results = {
        "raw": {"indoor": [(0.01, 3.0, 2.0, 0.1), (nan, 5.0, nan, 0.2), (0.03, 4.0, 4.0, 0.3)]}
    }
    lines = results_table(results).splitlines()
    # NaN: no valid warp / no near-ambient pixel, left out of the means
    assert lines[2] == "| `raw` | indoor | 3 | 2.00 | 3.00 | 4.00 | 3.00 | 20.0 |"
    numbers = summarize(results)["raw"]["indoor"]  # the metrics file: the same, unrounded
    assert numbers == pytest.approx({
        "groups": 3, "warped_change_mean": 0.02, "warped_change_worst": 0.03,
        "entropy_bits": 4.0, "near_ambient_gradient": 3.0, "tail_share": 0.2,
    })  # fmt: skip


def _tiny_params() -> Params:
    params = load_params(ROOT / "params.yaml")
    synth = dataclasses.replace(params.synth, height=24, width=32)
    mapping = dataclasses.replace(params.mapping, interval=2)
    return dataclasses.replace(params, synth=synth, mapping=mapping)


def _entropy_by_unique(image: np.ndarray) -> float:
    _, counts = np.unique(image, return_counts=True)
    p = counts / image.size
    return float(-np.sum(p * np.log2(p)))


def test_groups_are_the_kept_frames_interval_apart() -> None:
    params = _tiny_params()
    groups = make_groups("indoor_robust_dark", params.synth, params.mapping, 0.0, num_groups=2)
    assert params.mapping.sequence_length == 3
    seq = render_sequence("indoor_robust_dark", params.synth, num_frames=2 * 2 + 2)
    kept = select_frames(seq.speeds, 0.0)
    assert len(groups) == 2
    for g in groups:
        assert g.frames.shape == (3, 24, 32)
        # each frame is a kept frame of the sequence, the references interval (2) kept frames
        # before and after the target
        pos = [
            next(i for i, k in enumerate(kept) if np.array_equal(seq.frames[k], f))
            for f in g.frames
        ]
        assert np.diff(pos).tolist() == [2, 2]
        np.testing.assert_array_equal(g.poses, seq.poses[kept[pos]])


def test_analyse_numbers_match_an_independent_recomputation() -> None:
    params = _tiny_params()
    names = ("indoor_robust_dark", "outdoor_robust_night1")
    analysis = analyse(params, names, num_groups=2)
    assert list(analysis.results) == list(METHODS)
    m = params.mapping
    for method in METHODS:
        assert {s: len(v) for s, v in analysis.results[method].items()} == {
            "indoor": 2,
            "outdoor": 2,
        }
    for name, scene in zip(names, ("indoor", "outdoor"), strict=True):
        groups = make_groups(name, params.synth, m, params.extract.min_speed, num_groups=2)
        for i, group in enumerate(groups):
            for method in METHODS:
                mapped = apply_method(
                    group.frames, method, m.n_bins, m.clip_for(scene), m.tile_grid
                )
                change, ent, near, tail = analysis.results[method][scene][i]
                assert ent == pytest.approx(_entropy_by_unique(mapped[1]), abs=1e-12)
                assert math.isnan(change) or 0.0 <= change <= 1.0
                assert group.temperature is not None
                assert near == pytest.approx(
                    near_ambient_gradient(mapped[1], group.temperature[1]), nan_ok=True
                )
                assert tail == pytest.approx(tail_range_share(mapped[1]))
    # the figure shows the indoor group with the largest per-frame warped change
    indoor = [v[0] for v in analysis.results["per_frame"]["indoor"]]
    assert analysis.shown is not None and analysis.shown.name == "indoor_robust_dark"
    assert analysis.shown_clip == m.clip_for("indoor")
    groups = make_groups("indoor_robust_dark", params.synth, m, params.extract.min_speed, 2)
    np.testing.assert_array_equal(analysis.shown.frames, groups[int(np.nanargmax(indoor))].frames)


def _png_size(path: Path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    return struct.unpack(">II", data[16:24])


@pytest.mark.slow
def test_write_mapping_analysis_writes_the_figure_and_the_table(tmp_path: Path) -> None:
    params = _tiny_params()
    figure, table = tmp_path / "fig" / "mapping.png", tmp_path / "doc" / "mapping.md"
    metrics = tmp_path / "metrics" / "mapping.json"
    analysis = write_mapping_analysis(
        params, figure, table, ("indoor_robust_dark",), num_groups=1, metrics_path=metrics
    )
    assert json.loads(metrics.read_text()) == summarize(analysis.results)
    assert _png_size(figure) == (20 * 72, int(10.5 * 72))  # figsize 20 x 10.5 in at 72 dpi
    text = table.read_text()
    assert text == TABLE_HEADER + results_table(analysis.results) + "\n"
    assert text.count("| indoor | 1 |") == len(METHODS)


def test_without_an_indoor_sequence_nothing_is_written(tmp_path: Path) -> None:
    params = _tiny_params()
    figure, table = tmp_path / "m.png", tmp_path / "m.md"
    with pytest.raises(ValueError, match="no indoor sequence"):
        write_mapping_analysis(params, figure, table, ("outdoor_robust_night1",), num_groups=1)
    assert not figure.exists() and not table.exists()


def test_analysed_sequences_are_vivid_sequences() -> None:
    from thermodepth.mapping_analysis import ANALYSED_SEQUENCES

    known = {n for names in (*TRAIN.values(), *TEST.values()) for n in names}
    assert set(ANALYSED_SEQUENCES) <= known
