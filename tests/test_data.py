"""Validated file readers and the processed-layout reader (thermodepth.data.files / .processed)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from conftest import make_processed_vivid
from thermodepth.data import layout
from thermodepth.data.files import read_depth_npy, read_poses, read_table, read_thermal_png
from thermodepth.data.processed import load_sequence, load_split


@pytest.fixture(scope="module")
def processed(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_processed_vivid(tmp_path_factory.mktemp("vivid"), n_frames=4, out_hw=(12, 16))


def test_load_sequence_reads_what_extract_wrote(processed: Path) -> None:
    seq = load_sequence(processed, "indoor_robust_global")
    assert len(seq) == 4 and seq.shape == (12, 16)
    assert seq.stems == ["000001", "000002", "000003", "000004"]
    assert seq.poses.shape == (4, 3, 4) and seq.K.shape == (3, 3)
    img = seq.read_thermal(2)
    assert img.dtype == np.uint16 and img.shape == (12, 16)
    np.testing.assert_array_equal(img, cv2.imread(str(seq.frames[2]), cv2.IMREAD_UNCHANGED))
    depth = seq.read_depth(2)
    assert depth.dtype == np.float32 and depth.shape == (12, 16) and (depth >= 0).all()
    stack = seq.thermal_stack()
    assert stack.shape == (4, 12, 16) and stack.dtype == np.uint16
    assert seq.thermal_stack() is stack and not stack.flags.writeable
    np.testing.assert_array_equal(stack[2], img)
    assert seq.has_depth()
    names = [s.name for s in load_split(processed, "val", "outdoor")]
    assert names == ["outdoor_val1"]


def _copy_seq(processed: Path, tmp_path: Path) -> Path:
    import shutil

    root = tmp_path / "copy"
    shutil.copytree(processed / "indoor_robust_global", root / "seq")
    return root


def test_load_sequence_validation(processed: Path, tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="processed sequence not found"):
        load_sequence(processed, "nope")
    root = _copy_seq(processed, tmp_path)
    seq_dir = root / "seq"
    poses = seq_dir / layout.PROC_POSES
    lines = poses.read_text().splitlines()
    poses.write_text("\n".join([*lines, lines[-1]]) + "\n")
    with pytest.raises(ValueError, match="5 pose rows for 4 frames"):
        load_sequence(root, "seq")
    poses.write_text("\n".join(lines) + "\n")
    (seq_dir / layout.PROC_CAM).write_text("1 0 0\n0 1 0\n")
    with pytest.raises(ValueError, match=r"cam_T\.txt: intrinsics must have 3 rows"):
        load_sequence(root, "seq")
    np.savetxt(seq_dir / layout.PROC_CAM, np.eye(3))
    cv2.imwrite(str(seq_dir / layout.PROC_THERMAL_DIR / "000003.png"), np.zeros((6, 8), np.uint16))
    seq = load_sequence(root, "seq")
    with pytest.raises(ValueError, match=r"000003.png: thermal frame has shape \(6, 8\)"):
        seq.read_thermal(2)
    with pytest.raises(ValueError, match=r"000003\.png"):
        seq.thermal_stack()
    (seq_dir / layout.PROC_DEPTH_DIR / "000004.npy").unlink()
    assert not seq.has_depth()
    with pytest.raises(ValueError, match=r"000004\.npy: depth file not found"):
        seq.read_depth(3)


def test_read_thermal_png_accepts_raw_16bit_only(tmp_path: Path) -> None:
    p = tmp_path / "a.png"
    img = np.arange(12, dtype=np.uint16).reshape(3, 4) * 1000
    cv2.imwrite(str(p), img)
    np.testing.assert_array_equal(read_thermal_png(p, (3, 4)), img)
    cv2.imwrite(str(p), np.zeros((3, 4, 4), np.uint16))
    with pytest.raises(ValueError, match="4-channel"):
        read_thermal_png(p)
    with pytest.raises(ValueError, match="cannot read"):
        read_thermal_png(tmp_path / "missing.png")


def test_read_depth_npy(tmp_path: Path) -> None:
    p = tmp_path / "d.npy"
    np.save(p, np.ones((3, 4, 1), np.float64))
    d = read_depth_npy(p, (3, 4))
    assert d.dtype == np.float32 and d.shape == (3, 4)
    np.save(p, np.ones((3, 4), np.int32))
    with pytest.raises(ValueError, match="float array"):
        read_depth_npy(p)
    p.write_bytes(b"not an npy")
    with pytest.raises(ValueError, match="cannot read depth"):
        read_depth_npy(p)


def test_read_poses_and_tables(tmp_path: Path) -> None:
    p = tmp_path / "poses.txt"
    rot = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # a proper rotation
    good = np.hstack([rot, np.ones((3, 1))]).reshape(1, 12)
    np.savetxt(p, np.vstack([good, good]))
    assert read_poses(p, 2).shape == (2, 3, 4)
    bad = good.copy()
    bad[0, 0] = 3.0
    np.savetxt(p, np.vstack([good, bad]))
    with pytest.raises(ValueError, match="row 2: the 3x3 block is not a rotation"):
        read_poses(p, 2)
    v = tmp_path / "v.txt"
    v.write_text("0.1 0.2 0.3\n")  # one line of N values
    np.testing.assert_allclose(read_table(v, 1, "velocity")[:, 0], [0.1, 0.2, 0.3])
    v.write_text("0.1\nfast\n")
    with pytest.raises(ValueError, match="line 2: non-numeric velocity"):
        read_table(v, 1, "velocity")


def test_robust_input_normalization_is_per_frame_and_gain_invariant() -> None:
    """``robust``: asinh((raw - median) / IQR) per frame, so a camera's gain and offset cancel."""
    from thermodepth.data.preprocess import raw_to_input

    rng = np.random.default_rng(0)
    frame = np.rint(4000 + rng.normal(0, 20, (24, 32))).astype(np.uint16)
    frame[:3, :3] = 9000  # a lamp: far out in the tail
    # Independent recomputation for one frame.
    med = np.median(frame.astype(np.float64))
    q75, q25 = np.percentile(frame.astype(np.float64), [75, 25])
    want = np.arcsinh((frame - med) / (q75 - q25))
    got = raw_to_input(frame, 0.45, 0.225, "robust", "counts14")
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
    assert got.dtype == np.float32
    # The ambient texture spans about +-1 and the lamp is compressed, not clipped.
    assert np.abs(got[3:, 3:]).max() < 3.5
    assert 4.0 < got[0, 0] < 7.0
    # Gain and offset of the sensor response cancel (what makes it camera independent).
    other = (frame.astype(np.int64) * 2 + 1234).astype(np.uint16)
    np.testing.assert_allclose(
        raw_to_input(other, 0.45, 0.225, "robust", "counts14"), got, atol=1e-5
    )
    # A stack is normalized frame by frame: frame 1 is unaffected by frame 0's offset.
    stack = np.stack([frame, frame + np.uint16(3000)])
    out = raw_to_input(stack, 0.45, 0.225, "robust", "counts14")
    np.testing.assert_allclose(out[0], out[1], atol=1e-6)
    # fixed is the paper's affine map, shared by all frames.
    fixed = raw_to_input(stack, 0.45, 0.225, "fixed", "counts14")
    np.testing.assert_allclose(fixed[1] - fixed[0], 3000 / 2**14 / 0.225, rtol=1e-4)
    with pytest.raises(ValueError, match="unknown input normalization"):
        raw_to_input(frame, 0.45, 0.225, "minmax", "counts14")  # type: ignore[arg-type]
