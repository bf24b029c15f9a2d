"""The extract stage: resampling, speed subsampling, splits, validation, atomicity, passthrough."""

from __future__ import annotations

import json
import logging
import os
import re
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest

from conftest import default_K, fixture_poses, make_raw_vivid
from thermodepth import vivid
from thermodepth.camera import scale_intrinsics
from thermodepth.data import layout, splits
from thermodepth.data.extract import extract, read_frame_list, select_frames
from thermodepth.data.files import read_calibration_K
from thermodepth.data.preprocess import resize_thermal
from thermodepth.data.processed import load_sequence
from thermodepth.data.resample import resize_depth
from thermodepth.params import ExtractParams
from thermodepth.stage import run_stage

REPO = Path(__file__).resolve().parents[1]


def params(raw_root: Path, **kw: object) -> ExtractParams:
    base = ExtractParams(
        raw_root=str(raw_root),
        format="vivid",
        height=12,
        width=16,
        min_speed=0.15,
        protocol="default",
        well_lit_frames=None,
        workers=1,
    )
    return replace(base, **kw)  # type: ignore[arg-type]


def leftovers(parent: Path) -> list[str]:
    """Temporary directories atomic_dir would leave behind (``.<name>.*``)."""
    if not parent.exists():
        return []
    return sorted(p.name for p in parent.iterdir() if p.name.startswith("."))


# --- intrinsics and resampling ----------------------------------------------------------------


def _blob(h: int, w: int, u: float, v: float, sigma: float) -> np.ndarray:
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    g = np.exp(-((xx - u) ** 2 + (yy - v) ** 2) / (2 * sigma**2))
    return np.rint(1000 + 60000 * g).astype(np.uint16)


def _centroid(image: np.ndarray) -> tuple[float, float]:
    weight = image.astype(np.float64) - 1000
    yy, xx = np.mgrid[0 : image.shape[0], 0 : image.shape[1]]
    return float((weight * xx).sum() / weight.sum()), float((weight * yy).sum() / weight.sum())


@pytest.mark.parametrize("dst_hw", [(32, 40), (48, 60), (24, 24), (96, 120)])
def test_scaled_K_projects_where_resize_thermal_moves_the_point(dst_hw: tuple[int, int]) -> None:
    # A 3-D point projected with K lands on a bright blob; after resize_thermal, the blob's
    # centroid must be where K' projects the same point (pixel centres at integers).
    h, w = 64, 80
    K = np.array([[70.0, 0.0, 41.3], [0.0, 66.0, 30.6], [0.0, 0.0, 1.0]])
    X = np.array([0.21, -0.13, 2.0])
    u, v, _ = (K @ X) / X[2]
    image = _blob(h, w, u, v, sigma=4.0)
    resized = resize_thermal(image, *dst_hw)
    K2 = scale_intrinsics(K, (h, w), dst_hw)
    u2, v2, _ = (K2 @ X) / X[2]
    cu, cv = _centroid(resized)
    assert abs(cu - u2) < 0.03 and abs(cv - v2) < 0.03
    # The test discriminates the convention: plain cx·s (upstream) is off by 0.5 (s - 1).
    sx = dst_hw[1] / w
    if sx != 1:
        assert abs(cu - (K[0, 0] * sx * X[0] / X[2] + K[0, 2] * sx)) > 0.1


@pytest.mark.parametrize("dst_hw", [(12, 16), (8, 10), (9, 13), (48, 64), (30, 41)])
def test_resize_depth_never_makes_up_values(dst_hw: tuple[int, int]) -> None:
    rng = np.random.default_rng(1)
    depth = rng.uniform(1, 10, (24, 32)).astype(np.float32)
    depth[rng.random(depth.shape) < 0.4] = 0.0
    depth[:, :5] = 0.0  # a wide hole
    out = resize_depth(depth, *dst_hw)
    assert out.shape == dst_hw and out.dtype == np.float32
    # Every output value is an input value: nothing is averaged or interpolated.
    assert np.isin(out[out > 0], depth[depth > 0]).all()
    # A fully invalid region stays invalid (its output pixels' footprints are all zero).
    sx = dst_hw[1] / 32
    fully_inside_hole = int(np.floor(5 * sx - 1))  # output columns whose footprint ⊂ [0, 5)
    if fully_inside_hole > 0:
        assert (out[:, :fully_inside_hole] == 0).all()


def test_resize_depth_2x_picks_a_valid_sample_of_its_own_block() -> None:
    rng = np.random.default_rng(2)
    depth = rng.uniform(1, 10, (8, 12)).astype(np.float32)
    depth[rng.random(depth.shape) < 0.6] = 0.0
    depth[0:2, 0:2] = 0.0  # one fully invalid block
    out = resize_depth(depth, 4, 6)
    for i in range(4):
        for j in range(6):
            block = depth[2 * i : 2 * i + 2, 2 * j : 2 * j + 2]
            if (block == 0).all():
                assert out[i, j] == 0
            else:
                assert out[i, j] in block[block > 0]
    assert out[0, 0] == 0


def test_resize_depth_keeps_a_step_edge_sharp() -> None:
    # Linear/area interpolation would put 5.0 m between a 2 m and an 8 m surface.
    depth = np.full((16, 16), 2.0, np.float32)
    depth[:, 7:] = 8.0
    depth[::3, ::2] = 0.0
    for hw in [(8, 8), (5, 7), (32, 32)]:
        assert set(np.unique(resize_depth(depth, *hw)).tolist()) <= {0.0, 2.0, 8.0}
    # Invalid zeros do not spread: a 2x downsample of this pattern has no hole left.
    assert (resize_depth(depth, 8, 8) > 0).all()


# --- frame selection --------------------------------------------------------------------------


def test_select_frames_cumulative_speed_rule() -> None:
    # Binary fractions: sums are exact. Sum must *exceed* min_speed (strict, as upstream).
    assert select_frames(np.full(9, 0.125), 0.25).tolist() == [2, 5, 8]
    assert select_frames(np.full(4, 0.25), 0.25).tolist() == [1, 3]
    speeds = np.array([0.5, 0.0, 0.0625, 0.0625, 0.0625, 0.0625, 1.0])
    # 0.5 > .15 keep 0; then 0, .0625, .125, .1875 > .15 keep 4; .0625 no; 1.0625 keep 6
    assert select_frames(speeds, 0.15).tolist() == [0, 4, 6]
    assert select_frames(np.array([0.0, 0.3, 0.0, 0.1]), 0.0).tolist() == [1, 3]
    with pytest.raises(ValueError):
        select_frames(np.zeros((2, 2)), 0.1)


def test_extract_keeps_frames_by_speed_with_aligned_poses(tmp_path: Path) -> None:
    speeds = [0.125] * 9
    raw = make_raw_vivid(
        tmp_path / "raw",
        sequences=["indoor_robust_global", "indoor_robust_dark", "indoor_val1"],
        n_frames=9,
        speeds=speeds,
    )
    out = tmp_path / "processed"
    manifest = extract(raw, out, params(raw, min_speed=0.25))
    seq = load_sequence(out, "indoor_robust_global")
    assert seq.stems == ["000003", "000006", "000009"]
    raw_poses = np.loadtxt(raw / "indoor_robust_global" / layout.RAW_POSES).reshape(-1, 3, 4)
    np.testing.assert_allclose(seq.poses, raw_poses[[2, 5, 8]], rtol=1e-8, atol=1e-9)
    stats = manifest["sequences"]["indoor_robust_global"]
    assert stats["kept_frames"] == 3 and stats["source_frames"] == 9
    # Thermal = the one resize of the raw frame; depth at the same size, only input values.
    raw_png = raw / "indoor_robust_global" / layout.RAW_THERMAL_DIR / "000006.png"
    expect = resize_thermal(cv2.imread(str(raw_png), cv2.IMREAD_UNCHANGED), 12, 16)
    np.testing.assert_array_equal(seq.read_thermal(1), expect)
    raw_depth = np.load(raw / "indoor_robust_global" / layout.RAW_DEPTH_DIR / "000006.npy")
    depth = seq.read_depth(1)
    assert depth.shape == (12, 16) and np.isin(depth[depth > 0], raw_depth).all()
    np.testing.assert_allclose(seq.K, scale_intrinsics(default_K(24, 32), (24, 32), (12, 16)))
    assert seq.thermal_stack().shape == (3, 12, 16)


def test_sequence_with_too_few_kept_frames_is_skipped(tmp_path: Path, caplog) -> None:
    names = ["indoor_robust_global", "indoor_unstable_local", "indoor_robust_dark", "indoor_val1"]
    slow = [0.01] * 6  # 0.06 in total: nothing passes 0.15
    raw = make_raw_vivid(tmp_path / "raw", sequences=names, speeds={names[1]: slow})
    with caplog.at_level(logging.WARNING, logger="thermodepth.extract"):
        manifest = extract(raw, tmp_path / "p", params(raw))
    assert "indoor_unstable_local" in manifest["dropped"]
    assert not (tmp_path / "p" / "indoor_unstable_local").exists()
    assert "indoor_unstable_local" not in layout.read_split(tmp_path / "p", "train", "indoor")
    assert any("indoor_unstable_local" in r.getMessage() for r in caplog.records)


# --- splits and protocols ---------------------------------------------------------------------

ALL_VIVID = [n for s in vivid.SCENES for n in (*vivid.TRAIN[s], *vivid.TEST[s])]


def test_plan_default_protocol_uses_val_sequences() -> None:
    present = [*ALL_VIVID, "indoor_val2", "indoor_val10", "indoor_val1", "outdoor_val1"]
    plan, warns = splits.plan_splits(present, "default")
    assert plan["indoor"].val == ["indoor_val1", "indoor_val2", "indoor_val10"]
    assert plan["outdoor"].val == ["outdoor_val1"]
    assert plan["indoor"].train == list(vivid.TRAIN["indoor"])
    assert plan["outdoor"].test == ["outdoor_robust_night1", "outdoor_robust_night2"]
    assert not warns
    for s in plan.values():  # checkpoints are never chosen on test data
        assert not set(s.val) & set(s.test)


def test_plan_default_protocol_without_val_holds_out_a_training_sequence() -> None:
    plan, _ = splits.plan_splits(ALL_VIVID, "default")
    assert plan["indoor"].val == ["indoor_robust_local"]
    assert "indoor_robust_local" not in plan["indoor"].train
    assert len(plan["indoor"].train) == 4
    assert plan["outdoor"].val == ["outdoor_robust_day2"]
    assert plan["outdoor"].train == ["outdoor_robust_day1"]
    for s in plan.values():
        assert not set(s.val) & set(s.test) and not set(s.val) & set(s.train)
    # The preferred held-out sequence absent: the last present training sequence instead.
    present = [n for n in ALL_VIVID if n != "indoor_robust_local"]
    plan, _ = splits.plan_splits(present, "default")
    assert plan["indoor"].val == ["indoor_unstable_global"]
    with pytest.raises(ValueError, match="hold out"):
        splits.plan_splits(["outdoor_robust_day1", "outdoor_robust_night1"], "default")


def test_plan_paper_protocol_is_upstreams() -> None:
    plan, _ = splits.plan_splits([*ALL_VIVID, "indoor_val1", "outdoor_val1"], "paper")
    assert plan["indoor"].val == ["indoor_robust_dark", "indoor_aggresive_local"]
    assert plan["outdoor"].val == ["outdoor_robust_night1"]
    assert plan["indoor"].train == list(vivid.TRAIN["indoor"])
    assert plan["indoor"].test == list(vivid.TEST["indoor"])
    with pytest.raises(ValueError, match="paper"):
        splits.plan_splits(["outdoor_robust_day1", "outdoor_robust_night2"], "paper")


def test_plan_table1_groups() -> None:
    plan, _ = splits.plan_splits(ALL_VIVID, "default")
    g = plan["indoor"].groups
    assert g["indoor_lit"] == ["indoor_aggresive_local", "indoor_robust_varying"]
    assert g["indoor_dark"] == [
        "indoor_robust_dark",
        "indoor_unstable_dark",
        "indoor_aggresive_dark",
    ]
    assert plan["outdoor"].groups["outdoor_night"] == [
        "outdoor_robust_night1",
        "outdoor_robust_night2",
    ]
    plan, _ = splits.plan_splits(ALL_VIVID, "default", well_lit=True)
    assert plan["indoor"].groups["indoor_lit"] == ["indoor_aggresive_local", vivid.WELL_LIT_SEQ]
    assert "indoor_robust_varying" in plan["indoor"].test  # the full sequence stays in test_indoor


def test_missing_sequences_and_scene_types(tmp_path: Path, caplog) -> None:
    names = ["indoor_robust_global", "indoor_robust_dark", "indoor_val1"]
    raw = make_raw_vivid(tmp_path / "raw", sequences=[*names, "notes_backup"])
    with caplog.at_level(logging.WARNING, logger="thermodepth.extract"):
        manifest = extract(raw, tmp_path / "p", params(raw))
    messages = [r.getMessage() for r in caplog.records]
    assert any("'indoor_unstable_local' not found" in m for m in messages)
    assert any("scene type 'outdoor'" in m and "skipped" in m for m in messages)
    assert any("notes_backup" in m and "ignored" in m for m in messages)
    assert manifest["warnings"] and not (tmp_path / "p" / "train_outdoor.txt").exists()
    assert layout.read_split(tmp_path / "p", "train", "indoor") == ["indoor_robust_global"]
    assert layout.read_split(tmp_path / "p", "test", "indoor_dark") == ["indoor_robust_dark"]
    assert layout.read_split(tmp_path / "p", "test", "indoor_lit") == []


@pytest.mark.parametrize(
    ("names", "lack"),
    [
        (["indoor_robust_global", "outdoor_robust_day1", "outdoor_robust_night1"], "no test"),
        (["indoor_robust_dark", "outdoor_robust_day1", "outdoor_robust_night1"], "no training"),
    ],
)
def test_scene_type_with_train_but_no_test_is_an_error(tmp_path: Path, names, lack) -> None:
    raw = make_raw_vivid(tmp_path / "raw", sequences=names, n_frames=3)
    with pytest.raises(ValueError, match=f"scene type 'indoor'.*{lack}"):
        extract(raw, tmp_path / "p", params(raw))
    assert not (tmp_path / "p").exists()


def test_well_lit_subset_sequence(tmp_path: Path) -> None:
    names = ["indoor_robust_global", "indoor_robust_varying", "indoor_val1"]
    speeds = {"indoor_robust_varying": [0.1] * 10}  # keeps frames 2, 4, 6, 8, 10
    raw = make_raw_vivid(tmp_path / "raw", sequences=names, n_frames=10, speeds=speeds)
    lit = tmp_path / "well_lit.txt"
    lit.write_text("2\n3\n4\n6\n9\n10\n")  # upstream's form: frame numbers
    assert read_frame_list(lit)[:2] == ["000002", "000003"]
    out = tmp_path / "p"
    extract(raw, out, params(raw, well_lit_frames=str(lit)))
    sub = load_sequence(out, vivid.WELL_LIT_SEQ)
    full = load_sequence(out, "indoor_robust_varying")
    assert full.stems == ["000002", "000004", "000006", "000008", "000010"]
    assert sub.stems == ["000002", "000004", "000006", "000010"]  # listed ∩ kept
    np.testing.assert_allclose(sub.poses, full.poses[[0, 1, 2, 4]])
    np.testing.assert_array_equal(sub.read_thermal(3), full.read_thermal(4))
    assert layout.read_split(out, "test", "indoor_lit") == [vivid.WELL_LIT_SEQ]
    assert "indoor_robust_varying" in layout.read_split(out, "test", "indoor")
    lit.write_text("2\n99\n")
    with pytest.raises(ValueError, match=r"well_lit.txt.*000099"):
        extract(raw, tmp_path / "q", params(raw, well_lit_frames=str(lit)))


# --- input validation -------------------------------------------------------------------------

SEQ = "indoor_robust_global"
FRAME = "000002"


def _thermal(root: Path) -> Path:
    return root / SEQ / layout.RAW_THERMAL_DIR / f"{FRAME}.png"


def _depth(root: Path) -> Path:
    return root / SEQ / layout.RAW_DEPTH_DIR / f"{FRAME}.npy"


def _set_depth(value: float | None, shape: tuple[int, int] = (24, 32)):
    def corrupt(root: Path) -> Path:
        d = np.full(shape, 3.0, np.float32)
        if value is not None:
            d[1, 1] = value
        np.save(_depth(root), d)
        return _depth(root)

    return corrupt


def _bad_png(kind: str):
    def corrupt(root: Path) -> Path:
        p = _thermal(root)
        img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        if kind == "8bit":
            cv2.imwrite(str(p), (img >> 6).astype(np.uint8))
        elif kind == "3ch":
            cv2.imwrite(str(p), np.dstack([img] * 3))
        elif kind == "truncated":
            data = p.read_bytes()
            p.write_bytes(data[: len(data) // 2])
        else:
            p.write_bytes(b"\x89PNG\r\n\x1a\n" + os.urandom(64) + b"\x00\x00\x00\x00IEND\xaeB`\x82")
        return p

    return corrupt


def _poses(rows: int, cols: int):
    def corrupt(root: Path) -> Path:
        p = root / SEQ / layout.RAW_POSES
        np.savetxt(p, fixture_poses(rows).reshape(rows, 12)[:, :cols])
        return p

    return corrupt


def _velocity(values: list[float]):
    def corrupt(root: Path) -> Path:
        p = root / SEQ / layout.RAW_VELOCITY
        np.savetxt(p, np.asarray(values))
        return p

    return corrupt


def _calib(text: str | None):
    def corrupt(root: Path) -> Path:
        p = root / layout.RAW_CALIB
        if text is None:
            p.unlink()
        else:
            p.write_text(text)
        return p

    return corrupt


BAD_INPUTS = {
    "thermal 8-bit": (_bad_png("8bit"), "uint8.*normalized.*raw 16-bit"),
    "thermal 3-channel": (_bad_png("3ch"), "3-channel.*normalized"),
    "thermal truncated": (_bad_png("truncated"), "truncated PNG"),
    "thermal corrupt": (_bad_png("corrupt"), "corrupt PNG"),
    "depth NaN": (_set_depth(np.nan), "1 NaN"),
    "depth inf": (_set_depth(np.inf), "1 inf"),
    "depth negative": (_set_depth(-1.0), "negative"),
    "depth wrong shape": (_set_depth(None, (12, 32)), r"shape \(12, 32\), expected \(24, 32\)"),
    "poses 11 columns": (_poses(6, 11), "11 columns, expected 12"),
    "poses too few rows": (_poses(4, 12), "4 pose rows for 6 frames"),
    "velocity too short": (_velocity([0.2] * 5), "5 velocity values for 6 frames"),
    "velocity NaN": (_velocity([0.2, np.nan, 0.2, 0.2, 0.2, 0.2]), "NaN"),
    "calib no K": (_calib("K_RGB: 1 0 0 0 1 0 0 0 1\n"), "no 'K_Thermal'"),
    "calib 8 values": (_calib("K_Thermal: 1 0 0 0 1 0 0 0\n"), "8 values, expected 9"),
    "calib not numeric": (_calib("K_Thermal: [a, b, c]\n"), "not numeric"),
    "calib not pinhole": (_calib("K_Thermal: 0 0 1 0 1 0 0 0 1\n"), "not a pinhole"),
    "calib missing": (_calib(None), "calibration file not found"),
}


@pytest.mark.parametrize("case", list(BAD_INPUTS))
def test_bad_input_is_one_line_error_and_leaves_nothing(tmp_path: Path, capsys, case: str) -> None:
    corrupt, pattern = BAD_INPUTS[case]
    raw = make_raw_vivid(tmp_path / "raw", sequences=[SEQ, "indoor_robust_dark", "indoor_val1"])
    bad_file = corrupt(raw)
    out = tmp_path / "out" / "processed"
    with pytest.raises(SystemExit) as exc:
        run_stage(lambda: extract(raw, out, params(raw)))
    assert exc.value.code == 1
    stderr = capsys.readouterr().err  # also holds the tqdm bar
    errors = [ln for ln in stderr.splitlines() if ln.startswith("error:")]
    assert len(errors) == 1, stderr
    assert errors[0].startswith(f"error: {bad_file}: "), errors[0]
    assert re.search(pattern, errors[0]), errors[0]
    assert not out.exists() and leftovers(out.parent) == []


def test_missing_raw_root(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"nowhere: raw root not found"):
        extract(tmp_path / "nowhere", tmp_path / "p", params(tmp_path / "nowhere"))
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="neither a raw ViViD root"):
        extract(tmp_path / "empty", tmp_path / "p", params(tmp_path / "empty"))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["empty"]


@pytest.mark.parametrize(
    "text",
    [
        "K_Thermal: 10 0 4.5 0 11 3.5 0 0 1\ncalib_time: 09-Jan-2020 13:57:47\n",
        "K_Thermal: [10, 0, 4.5, 0, 11, 3.5, 0, 0, 1]\n",
        "K_Thermal:\n  - [10, 0, 4.5]\n  - [0, 11, 3.5]\n  - [0, 0, 1]\n",
        "%YAML:1.0\n---\nK_Thermal: !!opencv-matrix\n   rows: 3\n   cols: 3\n   dt: d\n"
        "   data: [ 10., 0., 4.5, 0., 11.,\n       3.5, 0., 0., 1. ]\n",
    ],
)
def test_calibration_formats(tmp_path: Path, text: str) -> None:
    p = tmp_path / "calib.yaml"
    p.write_text(text)
    K = read_calibration_K(p, "K_Thermal")
    np.testing.assert_array_equal(K, [[10, 0, 4.5], [0, 11, 3.5], [0, 0, 1]])


# --- atomicity --------------------------------------------------------------------------------


@pytest.mark.parametrize("workers", [1, 2])
@pytest.mark.slow
def test_failure_keeps_previous_output_and_leaves_no_temp(tmp_path: Path, workers: int) -> None:
    names = ["indoor_robust_global", "indoor_unstable_local", "indoor_robust_dark", "indoor_val1"]
    raw = make_raw_vivid(tmp_path / "raw", sequences=names, n_frames=4)
    out = tmp_path / "out" / "processed"
    extract(raw, out, params(raw))
    before = sorted(str(p.relative_to(out)) for p in out.rglob("*"))
    np.save(raw / "indoor_robust_dark" / layout.RAW_DEPTH_DIR / "000004.npy", np.full((3, 3), -1.0))
    with pytest.raises(ValueError, match="indoor_robust_dark"):
        extract(raw, out, params(raw, workers=workers))
    assert sorted(str(p.relative_to(out)) for p in out.rglob("*")) == before
    assert leftovers(out.parent) == []


# --- processed-root passthrough ---------------------------------------------------------------


def test_processed_root_passthrough_same_size_and_resized(tmp_path: Path) -> None:
    names = ["indoor_robust_global", "indoor_robust_dark", "indoor_val1"]
    raw = make_raw_vivid(tmp_path / "raw", sequences=names, n_frames=4)
    first = tmp_path / "first"
    extract(raw, first, params(raw))
    # Same size: files carried unchanged (linked or copied), splits rebuilt identically.
    second = tmp_path / "second"
    manifest = extract(first, second, params(first))
    assert manifest["source"]["layout"] == "processed"
    a, b = load_sequence(first, names[0]), load_sequence(second, names[0])
    assert a.stems == b.stems
    np.testing.assert_array_equal(a.thermal_stack(), b.thermal_stack())
    np.testing.assert_array_equal(a.read_depth(2), b.read_depth(2))
    np.testing.assert_allclose(a.poses, b.poses)
    np.testing.assert_allclose(a.K, b.K)
    for split in ("train", "val", "test", "test_indoor_dark"):
        stem = split if split.startswith("test_") else f"{split}_indoor"
        assert (first / f"{stem}.txt").read_text() == (second / f"{stem}.txt").read_text()
    # Another size: resampled with K scaled, no re-subsampling.
    third = tmp_path / "third"
    extract(first, third, params(first, height=6, width=8, min_speed=100.0))
    c = load_sequence(third, names[0])
    assert c.stems == a.stems and c.shape == (6, 8)
    np.testing.assert_allclose(c.K, scale_intrinsics(a.K, (12, 16), (6, 8)))
    np.testing.assert_array_equal(c.read_thermal(0), resize_thermal(a.read_thermal(0), 6, 8))


def test_processed_root_is_validated(tmp_path: Path) -> None:
    names = ["indoor_robust_global", "indoor_robust_dark", "indoor_val1"]
    raw = make_raw_vivid(tmp_path / "raw", sequences=names, n_frames=4)
    first = tmp_path / "first"
    extract(raw, first, params(raw))
    poses = first / "indoor_robust_dark" / layout.PROC_POSES
    poses.write_text("\n".join(poses.read_text().splitlines()[:3]) + "\n")
    with pytest.raises(ValueError, match=re.escape(f"{poses}: 3 pose rows for 4 frames")):
        extract(first, tmp_path / "second", params(first))
    assert not (tmp_path / "second").exists()


def test_upstream_well_lit_folder_is_recognized(tmp_path: Path) -> None:
    names = ["indoor_robust_global", "indoor_robust_varying", "indoor_val1"]
    raw = make_raw_vivid(tmp_path / "raw", sequences=names, n_frames=4)
    first = tmp_path / "first"
    extract(raw, first, params(raw))
    os.rename(first / "indoor_robust_varying", first / vivid.UPSTREAM_WELL_LIT_SEQ)
    extract(raw, tmp_path / "tmp", params(raw))  # regenerate the full varying sequence
    os.rename(tmp_path / "tmp" / "indoor_robust_varying", first / "indoor_robust_varying")
    out = tmp_path / "second"
    extract(first, out, params(first))
    assert layout.read_split(out, "test", "indoor_lit") == [vivid.WELL_LIT_SEQ]
    assert len(load_sequence(out, vivid.WELL_LIT_SEQ)) == 4
    # Our own output passed through again keeps its subset (our name this time).
    third = tmp_path / "third"
    extract(out, third, params(out))
    assert layout.read_split(third, "test", "indoor_lit") == [vivid.WELL_LIT_SEQ]
    assert not (third / vivid.UPSTREAM_WELL_LIT_SEQ).exists()


# --- the stage entry point --------------------------------------------------------------------


@pytest.mark.slow
def test_cli_success_and_failure(tmp_path: Path) -> None:
    raw = make_raw_vivid(
        tmp_path / "raw",
        sequences=["indoor_robust_global", "indoor_robust_dark", "indoor_val1"],
        n_frames=3,
    )
    params_yaml = tmp_path / "params.yaml"
    text = (REPO / "params.yaml").read_text()
    text = text.replace("  height: 256               # processed", "  height: 12  # processed")
    text = text.replace("  width: 320                # processed", "  width: 16  # processed")
    params_yaml.write_text(text)
    cmd = [
        sys.executable,
        str(REPO / "pipeline" / "extract.py"),
        str(raw),
        str(tmp_path / "p"),
        "--params",
        str(params_yaml),
    ]
    env = {**os.environ, "PYTHONWARNINGS": "ignore"}
    ok = subprocess.run(cmd, capture_output=True, text=True, env=env, check=False)
    assert ok.returncode == 0, ok.stderr
    assert "3 sequences, 9 of 9 frames kept" in ok.stdout
    assert "warning: extract: scene type 'outdoor'" in ok.stderr
    manifest = json.loads((tmp_path / "p" / "manifest.json").read_text())
    assert manifest["size"] == [12, 16]
    _bad_png("8bit")(raw)
    bad = subprocess.run(cmd, capture_output=True, text=True, env=env, check=False)
    assert bad.returncode == 1
    errors = [ln for ln in bad.stderr.splitlines() if ln.startswith("error:")]
    assert len(errors) == 1 and str(_thermal(raw)) in errors[0]
    assert (tmp_path / "p" / "manifest.json").is_file()  # the previous output is intact


def test_processed_root_with_full_resolution_depth(tmp_path: Path) -> None:
    # Upstream's preparation stores Depth_T unresized beside resized thermal frames.
    names = ["indoor_robust_global", "indoor_robust_dark", "indoor_val1"]
    raw = make_raw_vivid(tmp_path / "raw", sequences=names, n_frames=3)
    first = tmp_path / "first"
    extract(raw, first, params(raw))
    for name in names:
        for i in range(1, 4):
            src = raw / name / layout.RAW_DEPTH_DIR / f"{layout.frame_name(i)}.npy"
            np.save(first / name / layout.PROC_DEPTH_DIR / src.name, np.load(src))  # 24x32
    out = tmp_path / "second"
    extract(first, out, params(first))
    seq = load_sequence(out, names[0])
    raw_depth = np.load(raw / names[0] / layout.RAW_DEPTH_DIR / "000002.npy")
    np.testing.assert_array_equal(seq.read_depth(1), resize_depth(raw_depth, 12, 16))
    np.save(first / names[0] / layout.PROC_DEPTH_DIR / "000002.npy", np.ones((24, 24), np.float32))
    with pytest.raises(ValueError, match=r"000002\.npy: depth has shape"):
        extract(first, tmp_path / "third", params(first))
