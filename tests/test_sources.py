"""Readers of ``extract.format`` ms2 / vividpp / folder: fixtures written in each dataset's
layout, round trips into the processed layout (K scaling, poses, depth), one-line errors naming
the file, and the no-GT path through validation and evaluation."""

from __future__ import annotations

import dataclasses
import json
import math
import os
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from conftest import default_K, fixture_depth, fixture_poses, fixture_thermal, tiny_train_params
from thermodepth.camera import scale_intrinsics
from thermodepth.data import layout
from thermodepth.data.extract import extract
from thermodepth.data.files import read_npy_dict
from thermodepth.data.processed import load_sequence
from thermodepth.data.resample import resize_depth
from thermodepth.data.sources import motion_from_poses
from thermodepth.evaluation.depth import evaluate_depth
from thermodepth.evaluation.pose import evaluate_pose
from thermodepth.mapcache import open_cache, write_cache
from thermodepth.params import ExtractParams
from thermodepth.training.loop import TrainPaths, train
from thermodepth.training.validation import Validator

H, W = 24, 32  # source frames
OUT = (12, 16)  # processed size


def params(root: Path, fmt: str, **kw: object) -> ExtractParams:
    base = ExtractParams(
        raw_root=str(root),
        format=fmt,  # type: ignore[arg-type]
        height=OUT[0],
        width=OUT[1],
        min_speed=0.0,
        protocol="default",
        well_lit_frames=None,
        workers=1,
    )
    return replace(base, **kw)  # type: ignore[arg-type]


def _png(path: Path, image: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), image)


def _one_line(err: pytest.ExceptionInfo[ValueError], *must: str) -> str:
    line = str(err.value)
    assert "\n" not in line
    for text in must:
        assert text in line, line
    return line


# --- MS2 ---------------------------------------------------------------------------------------
MS2_SPLITS = {
    "train_list.txt": ["_s1", "_s2"],
    "val_list.txt": ["_s3"],
    "test_night_list.txt": ["_s4"],
}


def make_ms2(root: Path, n: int = 6, seed: int = 0) -> Path:
    """An MS² root in its devkit's layout: left thermal PNGs, calib.npy (pickled dict with
    K_thrL), depth_filtered uint16 PNGs (metres x 256), one 4x4 odometry text file per frame."""
    rng = np.random.default_rng(seed)
    K = default_K(H, W)
    for k, name in enumerate(sorted({s for v in MS2_SPLITS.values() for s in v})):
        seq = root / "sync_data" / name
        seq.mkdir(parents=True)
        np.save(seq / "calib.npy", {"K_thrL": K, "R_thrR": np.eye(3)}, allow_pickle=True)
        poses = fixture_poses(n, seed + k)
        poses[:, :, 3] = np.arange(n)[:, None] * [0.0, 0.0, 0.4]  # 0.4 m per frame, forward
        for i in range(n):
            stem = f"{i:06d}"
            _png(seq / "thr" / "img_left" / f"{stem}.png", fixture_thermal(H, W, rng))
            depth = np.round(fixture_depth(H, W, rng) * 256).astype(np.uint16)
            _png(root / "proj_depth" / name / "thr" / "depth_filtered" / f"{stem}.png", depth)
            pose = np.vstack([poses[i], [0.0, 0.0, 0.0, 1.0]])
            odom = root / "odom" / name / "thr" / f"{stem}.txt"
            odom.parent.mkdir(parents=True, exist_ok=True)
            np.savetxt(odom, pose)
    for list_name, names in MS2_SPLITS.items():
        (root / list_name).write_text("".join(f"{s}\n" for s in names))
    return root


def test_ms2_round_trip(tmp_path: Path) -> None:
    root = make_ms2(tmp_path / "ms2")
    manifest = extract(root, tmp_path / "p", params(root, "ms2"))
    out = tmp_path / "p"
    assert (out / "train_outdoor.txt").read_text().split() == ["_s1", "_s2"]
    assert (out / "val_outdoor.txt").read_text().split() == ["_s3"]
    assert (out / "test_outdoor.txt").read_text().split() == ["_s4"]
    # the night test list is Table I's outdoor night group
    assert (out / "test_outdoor_night.txt").read_text().split() == ["_s4"]
    seq = load_sequence(out, "_s2")
    assert len(seq) == 6 and seq.stems[0] == "000000" and seq.has_gt
    np.testing.assert_allclose(seq.K, scale_intrinsics(default_K(H, W), (H, W), OUT))
    odom = np.loadtxt(root / "odom" / "_s2" / "thr" / "000003.txt")
    np.testing.assert_allclose(seq.poses[3], odom[:3], atol=1e-9)
    stored = cv2.imread(
        str(root / "proj_depth" / "_s2" / "thr" / "depth_filtered" / "000003.png"),
        cv2.IMREAD_UNCHANGED,
    )
    np.testing.assert_array_equal(seq.read_depth(3), resize_depth(stored / 256.0, *OUT))
    assert manifest["source"]["layout"] == "ms2"
    assert manifest["sequences"]["_s1"]["ground_truth"] == {"depth": True, "poses": True}


def test_ms2_min_speed_is_odometry_distance(tmp_path: Path) -> None:
    """Without a velocity file the speed rule runs on the odometry steps (0.4 m per frame):
    0.5 m keeps every second frame."""
    root = make_ms2(tmp_path / "ms2")
    extract(root, tmp_path / "p", params(root, "ms2", min_speed=0.5))
    assert load_sequence(tmp_path / "p", "_s1").stems == ["000001", "000003", "000005"]


def test_motion_from_poses_is_the_step_length() -> None:
    poses = fixture_poses(4)
    poses[:, :, 3] = [[0, 0, 0], [3, 4, 0], [3, 4, 1], [3, 4, 1]]
    assert motion_from_poses(poses).tolist() == [5.0, 5.0, 1.0, 0.0]


@pytest.mark.parametrize(
    ("case", "blame"),
    [
        ("no_calib", "sync_data/_s1/calib.npy"),
        ("calib_without_K", "sync_data/_s1/calib.npy"),
        ("odom_12_values", "odom/_s1/thr/000002.txt"),
        ("depth_missing", "depth_filtered/000004.png"),
        ("depth_8bit", "depth_filtered/000001.png"),
        ("thermal_8bit", "img_left/000002.png"),
        ("frame_gap", "img_left/000003.png"),
        ("list_unknown_sequence", "val_list.txt"),
        ("no_train_list", "train_list.txt"),
    ],
)
def test_ms2_errors_are_one_line_naming_the_file(tmp_path: Path, case: str, blame: str) -> None:
    root = make_ms2(tmp_path / "ms2")
    seq = root / "sync_data" / "_s1"
    if case == "no_calib":
        (seq / "calib.npy").unlink()
    elif case == "calib_without_K":
        np.save(seq / "calib.npy", {"K_rgbL": np.eye(3)}, allow_pickle=True)
    elif case == "odom_12_values":
        np.savetxt(root / "odom" / "_s1" / "thr" / "000002.txt", fixture_poses(1)[0])
    elif case == "depth_missing":
        (root / "proj_depth" / "_s1" / "thr" / "depth_filtered" / "000004.png").unlink()
    elif case == "depth_8bit":
        path = root / "proj_depth" / "_s1" / "thr" / "depth_filtered" / "000001.png"
        _png(path, np.full((H, W), 9, np.uint8))
    elif case == "thermal_8bit":
        _png(seq / "thr" / "img_left" / "000002.png", np.full((H, W), 9, np.uint8))
    elif case == "frame_gap":
        (seq / "thr" / "img_left" / "000002.png").unlink()
    elif case == "list_unknown_sequence":
        (root / "val_list.txt").write_text("_s3\n_nope\n")
    elif case == "no_train_list":
        (root / "train_list.txt").unlink()
    with pytest.raises(ValueError) as err:
        extract(root, tmp_path / "p", params(root, "ms2"))
    _one_line(err, blame)
    assert not (tmp_path / "p").exists()


def test_ms2_calibration_pickle_cannot_run_code(tmp_path: Path) -> None:
    """calib.npy is a pickle: one naming anything but numpy arrays is refused, not run."""
    marker = tmp_path / "ran"

    class Payload:
        def __reduce__(self) -> tuple[object, tuple[str]]:
            return (os.system, (f"touch {marker}",))

    path = tmp_path / "calib.npy"
    np.save(path, np.array({"K_thrL": Payload()}, dtype=object), allow_pickle=True)
    with pytest.raises(ValueError, match="refusing to build"):
        read_npy_dict(path)
    assert not marker.exists()
    np.save(path, {"K_thrL": np.eye(3)}, allow_pickle=True)
    np.testing.assert_array_equal(read_npy_dict(path)["K_thrL"], np.eye(3))


# --- ViViD++ -----------------------------------------------------------------------------------
# Decimal timestamps of unequal length: a natural sort puts 100.25 after 100.5 (25 > 5).
VIVIDPP_STAMPS = ["100.0", "100.25", "100.5", "100.75", "101.0"]


def _camchain(fu: float, width: int, height: int, topic: str = "/thermal/image_raw") -> str:
    return (
        "cam0:\n  camera_model: pinhole\n  intrinsics: [400.0, 400.0, 320.0, 256.0]\n"
        "  distortion_model: radtan\n  resolution: [640, 512]\n  rostopic: /rgb/image_raw\n"
        f"cam1:\n  camera_model: pinhole\n  intrinsics: [{fu}, {fu}, {width / 2}, {height / 2}]\n"
        f"  distortion_model: radtan\n  resolution: [{width}, {height}]\n  rostopic: {topic}\n"
    )


def make_vividpp(root: Path) -> tuple[Path, list[np.ndarray]]:
    """A ViViD++ tree extracted by its process_img.py: <system>/<seq>/ther/<timestamp>.png and
    the Kalibr camera chain of the handheld system. Returns the root and the frames in time
    order."""
    rng = np.random.default_rng(3)
    frames = [fixture_thermal(H, W, rng) for _ in VIVIDPP_STAMPS]
    for system, seq in (("handheld_indoor", "global_robust"), ("handheld_outdoor", "day1")):
        for stamp, image in zip(VIVIDPP_STAMPS, frames, strict=True):
            _png(root / system / seq / "ther" / f"{stamp}.png", image)
    calib = root / "calibration" / "handheld_results" / "camchain-handheld.yaml"
    calib.parent.mkdir(parents=True)
    calib.write_text(_camchain(30.0, W, H))
    return root, frames


def test_vividpp_round_trip_orders_by_timestamp(tmp_path: Path) -> None:
    root, frames = make_vividpp(tmp_path / "vpp")
    manifest = extract(root, tmp_path / "p", params(root, "vividpp"))
    out = tmp_path / "p"
    assert (out / "train_indoor.txt").read_text().split() == ["handheld_indoor_global_robust"]
    assert (out / "train_outdoor.txt").read_text().split() == ["handheld_outdoor_day1"]
    assert (out / "val_indoor.txt").read_text() == ""
    seq = load_sequence(out, "handheld_indoor_global_robust")
    assert seq.stems == ["000001", "000002", "000003", "000004", "000005"]
    for i, image in enumerate(frames):  # the i-th processed frame is the i-th in time
        expected = cv2.resize(image, OUT[::-1], interpolation=cv2.INTER_AREA)
        assert np.abs(seq.read_thermal(i).astype(int) - expected.astype(int)).max() <= 1
    K = np.array([[30.0, 0, W / 2], [0, 30.0, H / 2], [0, 0, 1]])
    np.testing.assert_allclose(seq.K, scale_intrinsics(K, (H, W), OUT))
    assert not seq.has_poses and not seq.has_depth() and not seq.has_gt
    assert not (seq.path / layout.PROC_DEPTH_DIR).exists()
    assert any("without GT" in w for w in manifest["warnings"])


@pytest.mark.parametrize(
    ("case", "blame"),
    [
        ("no_camchain", "calibration/handheld_results"),
        ("two_thermal_topics", "camchain-handheld.yaml"),
        ("size_mismatch", "camchain-handheld.yaml"),
        ("fisheye", "camchain-handheld.yaml"),
        ("bad_name", "global_robust/ther/frame_a.png"),
        ("duplicate_stamp", "global_robust/ther/100.50.png"),
        ("thermal_rgb", "global_robust/ther/100.5.png"),
    ],
)
def test_vividpp_errors_are_one_line_naming_the_file(tmp_path: Path, case: str, blame: str) -> None:
    root, _ = make_vividpp(tmp_path / "vpp")
    calib = root / "calibration" / "handheld_results" / "camchain-handheld.yaml"
    ther = root / "handheld_indoor" / "global_robust" / "ther"
    if case == "no_camchain":
        calib.unlink()
    elif case == "two_thermal_topics":
        calib.write_text(_camchain(30.0, W, H).replace("/rgb/image_raw", "/thermal2/image"))
    elif case == "size_mismatch":
        calib.write_text(_camchain(30.0, 2 * W, 2 * H))
    elif case == "fisheye":
        calib.write_text(_camchain(30.0, W, H).replace("pinhole", "omni"))
    elif case == "bad_name":
        _png(ther / "frame_a.png", fixture_thermal(H, W, np.random.default_rng(0)))
    elif case == "duplicate_stamp":
        _png(ther / "100.50.png", fixture_thermal(H, W, np.random.default_rng(0)))
    elif case == "thermal_rgb":
        _png(ther / "100.5.png", np.zeros((H, W, 3), np.uint8))
    with pytest.raises(ValueError) as err:
        extract(root, tmp_path / "p", params(root, "vividpp"))
    _one_line(err, blame)


# --- folder ------------------------------------------------------------------------------------
def make_folder(root: Path, names: tuple[str, ...] = ("outdoor_run1", "outdoor_val1")) -> Path:
    """Any camera's recordings: <scene>_<name>/<n>.png (16-bit, 1..8) + intrinsics.yaml."""
    rng = np.random.default_rng(5)
    for name in names:
        for i in range(1, 9):
            _png(root / name / f"{i}.png", fixture_thermal(H, W, rng))
    (root / "intrinsics.yaml").write_text(
        f"K: [[32.0, 0, 16.0], [0, 32.0, 12.0], [0, 0, 1]]\nheight: {H}\nwidth: {W}\n"
    )
    return root


def test_folder_round_trip(tmp_path: Path) -> None:
    root = make_folder(tmp_path / "cam")
    extract(root, tmp_path / "p", params(root, "folder"))
    out = tmp_path / "p"
    assert (out / "train_outdoor.txt").read_text().split() == ["outdoor_run1"]
    assert (out / "val_outdoor.txt").read_text().split() == ["outdoor_val1"]
    assert (out / "test_outdoor_night.txt").read_text() == ""  # eval says there is nothing
    seq = load_sequence(out, "outdoor_run1")
    assert seq.stems == [str(i) for i in range(1, 9)]
    K = np.array([[32.0, 0, 16.0], [0, 32.0, 12.0], [0, 0, 1]])
    np.testing.assert_allclose(seq.K, scale_intrinsics(K, (H, W), OUT))
    assert not seq.has_gt
    with pytest.raises(ValueError, match=r"poses_T.txt: this sequence has no GT poses"):
        _ = seq.poses


@pytest.mark.parametrize(
    ("case", "blame"),
    [
        ("no_intrinsics", "intrinsics.yaml: intrinsics file not found"),
        ("intrinsics_no_size", "intrinsics.yaml: needs keys K"),
        ("intrinsics_other_size", "intrinsics.yaml: intrinsics belong to 64x48"),
        ("no_scene_prefix", "run2: a folder sequence name starts with its scene type"),
        ("gap", "outdoor_run1/5.png: frame numbers are not consecutive"),
        ("8bit", "outdoor_run1/3.png: uint8 image"),
    ],
)
def test_folder_errors_are_one_line_naming_the_file(tmp_path: Path, case: str, blame: str) -> None:
    root = make_folder(tmp_path / "cam")
    if case == "no_intrinsics":
        (root / "intrinsics.yaml").unlink()
    elif case == "intrinsics_no_size":
        (root / "intrinsics.yaml").write_text("K: [[32.0, 0, 16.0], [0, 32.0, 12.0], [0, 0, 1]]\n")
    elif case == "intrinsics_other_size":
        text = (root / "intrinsics.yaml").read_text()
        (root / "intrinsics.yaml").write_text(
            text.replace(f"height: {H}", "height: 48").replace(f"width: {W}", "width: 64")
        )
    elif case == "no_scene_prefix":
        make_folder(root, ("run2",))
    elif case == "gap":
        (root / "outdoor_run1" / "4.png").unlink()
    elif case == "8bit":
        _png(root / "outdoor_run1" / "3.png", np.full((H, W), 7, np.uint8))
    with pytest.raises(ValueError) as err:
        extract(root, tmp_path / "p", params(root, "folder"))
    _one_line(err, blame)


def test_vivid_only_options_are_refused_for_other_formats(tmp_path: Path) -> None:
    root = make_folder(tmp_path / "cam")
    with pytest.raises(ValueError, match="protocol 'paper' is ViViD's"):
        extract(root, tmp_path / "p", params(root, "folder", protocol="paper"))
    with pytest.raises(ValueError, match="well_lit_frames applies to format vivid only"):
        extract(root, tmp_path / "p", params(root, "folder", well_lit_frames="x.txt"))


# --- no GT downstream --------------------------------------------------------------------------
def test_validation_without_gt_is_skipped_with_nan_metrics(tmp_path: Path) -> None:
    root = make_folder(tmp_path / "cam")
    extract(root, tmp_path / "p", params(root, "folder"))
    p = tiny_train_params(batch_size=1, epoch_size=1, num_val_images=1)
    val = [load_sequence(tmp_path / "p", "outdoor_val1")]
    tr = [load_sequence(tmp_path / "p", "outdoor_run1")]
    validator = Validator(val, p, "outdoor", train_sequences=tr)
    assert validator.skipped is not None and "outdoor_val1" in validator.skipped
    metrics = validator.run(None)  # type: ignore[arg-type]  # never called without GT
    assert math.isnan(metrics["abs_rel"]) and math.isnan(metrics["pose_score"])
    assert metrics["n_images"] == 0
    verdicts = validator.verdicts(metrics)
    assert (
        not verdicts["beats_layout_prior"] and verdicts["validation_skipped"] == validator.skipped
    )


def test_eval_stages_skip_sequences_without_gt(tmp_path: Path) -> None:
    """No GT anywhere: both eval stages write why, with no numbers, and need no checkpoint."""
    root = make_folder(tmp_path / "cam", ("outdoor_run1", "outdoor_test1"))
    extract(root, tmp_path / "p", params(root, "folder"))
    (tmp_path / "p" / "test_outdoor.txt").write_text("outdoor_test1\n")
    (tmp_path / "p" / "test_outdoor_night.txt").write_text("outdoor_test1\n")
    p = tiny_train_params(batch_size=1, epoch_size=1, num_val_images=1)
    depth = evaluate_depth(
        tmp_path / "p", tmp_path / "nock", "outdoor", p, tmp_path / "d.json", tmp_path / "d.png"
    )
    assert "no test sequence with GT depth" in depth["skipped"]
    assert depth["without_gt"] == ["outdoor_test1"]
    pose = evaluate_pose(
        tmp_path / "p", tmp_path / "nock", "outdoor", p, tmp_path / "q.json", tmp_path / "q.png"
    )
    assert "GT poses" in pose["skipped"] and pose["without_gt"] == ["outdoor_test1"]
    assert json.loads((tmp_path / "q.json").read_text())["sequences"] == {}


def test_folder_source_trains_end_to_end_without_gt(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """extract → map → train on a folder source: training runs, validation is skipped, and
    last.pt is the only checkpoint (NaN never improves a best_*.pt)."""
    monkeypatch.setenv("THERMODEPTH_TRACKING", "off")
    root = make_folder(tmp_path / "cam")
    extract(root, tmp_path / "p", params(root, "folder", height=48, width=64))
    p = tiny_train_params(batch_size=1, epoch_size=1, num_val_images=1)
    p = dataclasses.replace(p, train=dataclasses.replace(p.train, epochs=1))
    cache = tmp_path / "mapped"
    write_cache(tmp_path / "p", cache, "outdoor", p.mapping)
    assert open_cache(cache).sequences_in("train") == ["outdoor_run1"]
    paths = TrainPaths(
        tmp_path / "p", cache, tmp_path / "ck", tmp_path / "t.json", tmp_path / "t.png"
    )
    torch.set_num_threads(1)
    result = train(paths, "outdoor", p, project_root=tmp_path, progress=False)
    assert result["epochs"] == 1 and math.isnan(result["final"]["abs_rel"])
    assert sorted(f.name for f in (tmp_path / "ck").glob("*.pt")) == ["last.pt"]
    supervised = dataclasses.replace(p, train=dataclasses.replace(p.train, mode="supervised"))
    with pytest.raises(Exception, match="supervised needs GT depth"):
        train(paths, "outdoor", supervised, project_root=tmp_path, progress=False)
