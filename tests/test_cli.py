"""Tests for the ``thermodepth infer`` console script: end-to-end on fabricated raw frames, and
one clear error line with a non-zero exit for every bad input."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from hardening_helpers import model_params, save_test_checkpoint
from thermodepth.checkpoint import load_model
from thermodepth.cli import main
from thermodepth.data.preprocess import raw_to_input, resize_thermal
from thermodepth.models import DepthPoseNet
from thermodepth.params import Params

H, W = 64, 96  # model resolution stored in the checkpoint
SCRIPT = Path(sys.executable).parent / "thermodepth"


def _params() -> Params:
    """The project's params with an ``H`` × ``W`` model (the checkpoint's resolution)."""
    return model_params(H, W)


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    torch.set_num_threads(1)
    return save_test_checkpoint(tmp_path_factory.mktemp("ckpt") / "best_depth.pt", _params())


def _frames(n: int = 3, shape: tuple[int, int] = (48, 60)) -> np.ndarray:
    """Fabricated raw frames: ambient ~ 7500 counts, a hot blob, noise (uint16, 14-bit range)."""
    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[: shape[0], : shape[1]]
    frames = []
    for i in range(n):
        blob = 3000 * np.exp(-((yy - 20) ** 2 + (xx - 15 - 3 * i) ** 2) / 40.0)
        frames.append(7500 + 40 * np.sin(xx / 5.0) + blob + rng.normal(0, 5, shape))
    return np.clip(np.stack(frames), 0, 2**14 - 1).astype(np.uint16)


def _run(capsys: pytest.CaptureFixture[str], *args: str | Path) -> tuple[int, str, str]:
    code = main(["infer", *map(str, args)])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def _check_outputs(
    out: Path, stems: list[str], checkpoint: Path, frames: np.ndarray, at_input: bool = True
) -> None:
    """Depth at the input's size (default) or the model's (``--resolution model``)."""
    assert sorted(p.stem for p in out.glob("*.npy")) == stems
    assert sorted(p.stem for p in out.glob("*.png")) == stems
    model, params = load_model(checkpoint, torch.device("cpu"))
    for stem, raw in zip(stems, frames, strict=True):
        depth = np.load(out / f"{stem}.npy", allow_pickle=False)
        h, w = raw.shape if at_input else (H, W)
        assert depth.shape == (h, w) and depth.dtype == np.float32
        # independent recomputation: the one preprocessing, one forward pass, 1 / disparity
        x = raw_to_input(
            resize_thermal(raw, H, W),
            params.model.input_mean,
            params.model.input_std,
            params.model.input_normalization,
            params.model.input_units,
        )
        with torch.no_grad():
            disparity = model(torch.from_numpy(x)[None, None])[0][0, 0].numpy()
        # back to the input's size: bilinear in disparity (half-pixel centres), then inverted
        expected = 1.0 / cv2.resize(disparity, (w, h), interpolation=cv2.INTER_LINEAR)
        np.testing.assert_allclose(depth, expected, rtol=1e-4)
        image = cv2.imread(str(out / f"{stem}.png"))
        assert image.shape == (h, 2 * w, 3)  # mapped input | colorized depth


@pytest.mark.slow
def test_infer_folder_of_16bit_pngs(
    checkpoint: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    frames = _frames()
    folder = tmp_path / "in"
    folder.mkdir()
    stems = ["000010", "000011", "000012"]
    for stem, frame in zip(stems, frames, strict=True):
        cv2.imwrite(str(folder / f"{stem}.png"), frame)
    code, out, err = _run(
        capsys,
        "--checkpoint",
        checkpoint,
        "--input",
        folder,
        "--output",
        tmp_path / "o",
        "--device",
        "cpu",
        "--batch-size",
        "2",
    )
    assert code == 0, err
    assert "3 frames at 48x60" in out and "frames/s" in out
    _check_outputs(tmp_path / "o", stems, checkpoint, frames)
    code, out, err = _run(
        capsys,
        "--checkpoint",
        checkpoint,
        "--input",
        folder,
        "--output",
        tmp_path / "o_model",
        "--device",
        "cpu",
        "--resolution",
        "model",
    )
    assert code == 0, err
    assert f"3 frames at {H}x{W}" in out
    _check_outputs(tmp_path / "o_model", stems, checkpoint, frames, at_input=False)


@pytest.mark.slow
def test_infer_npy_stack_and_16bit_video(
    checkpoint: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    frames = _frames(2, (64, 80))
    np.save(tmp_path / "stack.npy", frames)
    code, _, err = _run(
        capsys,
        "--checkpoint",
        checkpoint,
        "--input",
        tmp_path / "stack.npy",
        "--output",
        tmp_path / "o1",
        "--device",
        "cpu",
    )
    assert code == 0, err
    _check_outputs(tmp_path / "o1", ["000001", "000002"], checkpoint, frames)

    video = tmp_path / "clip.mkv"  # FFV1 gray16le: lossless 16-bit
    writer = cv2.VideoWriter(
        str(video),
        cv2.VideoWriter_fourcc(*"FFV1"),
        10,
        (80, 64),
        [cv2.VIDEOWRITER_PROP_DEPTH, cv2.CV_16U, cv2.VIDEOWRITER_PROP_IS_COLOR, 0],
    )
    if not writer.isOpened():
        pytest.skip("this OpenCV build cannot write 16-bit FFV1 video")
    for frame in frames:
        writer.write(frame)
    writer.release()
    code, _, err = _run(
        capsys,
        "--checkpoint",
        checkpoint,
        "--input",
        video,
        "--output",
        tmp_path / "o2",
        "--device",
        "cpu",
    )
    assert code == 0, err
    _check_outputs(tmp_path / "o2", ["000001", "000002"], checkpoint, frames)


def _bad_inputs(tmp: Path, checkpoint: Path) -> dict[str, tuple[Path, Path, str]]:
    """name → (checkpoint, input, expected message fragment)."""
    frames = _frames(2)
    eight = tmp / "eight"
    eight.mkdir()
    cv2.imwrite(str(eight / "000001.png"), (frames[0] // 64).astype(np.uint8))
    color = tmp / "color"
    color.mkdir()
    cv2.imwrite(str(color / "000001.png"), np.repeat(frames[0][:, :, None], 3, axis=2))
    empty = tmp / "empty"
    empty.mkdir()
    np.save(tmp / "float.npy", frames.astype(np.float32))
    np.save(tmp / "u8.npy", (frames // 64).astype(np.uint8))
    np.save(tmp / "4d.npy", frames[:, :, :, None, None])
    video8 = tmp / "clip8.avi"
    writer = cv2.VideoWriter(str(video8), cv2.VideoWriter_fourcc(*"MJPG"), 10, (60, 48))
    for frame in frames:
        writer.write(np.repeat((frame // 64).astype(np.uint8)[:, :, None], 3, axis=2))
    writer.release()
    (tmp / "broken.mp4").write_bytes(b"not a video")
    (tmp / "notes.txt").write_text("hello")
    good = tmp / "good"
    good.mkdir()
    cv2.imwrite(str(good / "000001.png"), frames[0])

    # another architecture: a thermodepth checkpoint whose weights are a ResNet-50's
    p50 = _params()
    p50 = dataclasses.replace(p50, model=dataclasses.replace(p50.model, encoder="resnet50"))
    resnet50 = DepthPoseNet(p50.model, load_pretrained=False)
    other = save_test_checkpoint(tmp / "resnet50.pt", _params(), model=resnet50)
    foreign = tmp / "foreign.pt"
    torch.save({"state_dict": {"w": torch.zeros(2)}}, foreign)
    return {
        "8-bit png": (checkpoint, eight, "uint8"),
        "colour png": (checkpoint, color, "3-channel"),
        "empty folder": (checkpoint, empty, "no .png frames"),
        "missing input": (checkpoint, tmp / "nowhere", "input not found"),
        "float npy": (checkpoint, tmp / "float.npy", "float32"),
        "8-bit npy": (checkpoint, tmp / "u8.npy", "uint8"),
        "5-D npy": (checkpoint, tmp / "4d.npy", "[N, H, W]"),
        "8-bit video": (checkpoint, video8, "uint8"),
        "broken video": (checkpoint, tmp / "broken.mp4", "cannot open video"),
        "unsupported file": (checkpoint, tmp / "notes.txt", "unsupported input"),
        "missing checkpoint": (tmp / "none.pt", good, "checkpoint not found"),
        "other architecture": (other, good, "architecture mismatch"),
        "foreign checkpoint": (foreign, good, "not a thermodepth checkpoint"),
    }


@pytest.mark.slow
def test_bad_inputs_give_one_line_and_exit_1(
    checkpoint: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cases = _bad_inputs(tmp_path, checkpoint)
    for name, (ckpt, source, fragment) in cases.items():
        out_dir = tmp_path / f"out_{name.replace(' ', '_')}"
        code, _, err = _run(
            capsys, "--checkpoint", ckpt, "--input", source, "--output", out_dir, "--device", "cpu"
        )
        assert code == 1, name
        lines = err.strip().splitlines()
        assert len(lines) == 1, f"{name}: {err!r}"
        assert lines[0].startswith("error: ") and fragment in lines[0], f"{name}: {lines[0]}"
        assert not list(out_dir.glob("*.npy")), name


def test_console_script_help_and_exit_code(checkpoint: Path, tmp_path: Path) -> None:
    help_text = subprocess.run(
        [str(SCRIPT), "infer", "--help"], capture_output=True, text=True, check=True
    ).stdout
    for fragment in ("--checkpoint", "--input", "--output", "16-bit", ".npy", "video"):
        assert fragment in help_text
    empty = tmp_path / "empty"
    empty.mkdir()
    proc = subprocess.run(
        [
            str(SCRIPT),
            "infer",
            "--checkpoint",
            str(checkpoint),
            "--input",
            str(empty),
            "--output",
            str(tmp_path / "o"),
        ],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 1
    assert proc.stderr.strip() == f"error: {empty}: no .png frames in this folder (nor .tif/.tiff)"


def _panning(n: int, shift: int, shape: tuple[int, int] = (48, 60)) -> np.ndarray:
    """Frames of a camera turning about its y axis: windows of one wide textured image,
    ``shift`` input pixels further right in each frame (a small pan is a shift)."""
    rng = np.random.default_rng(1)
    wide = cv2.GaussianBlur(rng.normal(0.0, 1.0, (shape[0], shape[1] + n * shift)), (0, 0), 2.0)
    wide = 7500 + 400 * wide / wide.std()
    frames = [wide[:, i * shift : i * shift + shape[1]] for i in range(n)]
    return np.clip(np.stack(frames), 0, 2**14 - 1).astype(np.uint16)


def test_infer_trajectory_streams_the_same_poses_and_sees_a_pan(
    checkpoint: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from thermodepth.cli import read_intrinsics
    from thermodepth.predict import chain_relative_poses, consecutive_relative_poses

    frames = _panning(7, 2)
    np.save(tmp_path / "pan.npy", frames)
    fx, fy, cx, cy = 50.0, 50.0, 29.5, 23.5  # at the input's 48 x 60
    code, out, err = _run(
        capsys,
        *("--checkpoint", checkpoint, "--input", tmp_path / "pan.npy"),
        *("--output", tmp_path / "o", "--device", "cpu", "--batch-size", "3", "--no-png"),
        *("--trajectory", "--intrinsics", fx, fy, cx, cy),
    )
    assert code == 0, err
    assert "trajectory of 6 steps (trajectory.txt)" in out
    relative = np.load(tmp_path / "o" / "relative_poses.npy", allow_pickle=False)
    assert relative.shape == (6, 4, 4) and relative.dtype == np.float64
    # batches of 3 frames give every consecutive pair once: the same poses as the whole stack
    model, params = load_model(checkpoint, torch.device("cpu"))
    K = read_intrinsics([str(v) for v in (fx, fy, cx, cy)])
    whole = consecutive_relative_poses(model, frames, params, batch_size=6, K=K)
    np.testing.assert_allclose(relative, whole, atol=1e-6)
    # KITTI rows of first_T_i: the identity first, then the chained relative poses
    rows = np.loadtxt(tmp_path / "o" / "trajectory.txt")
    assert rows.shape == (7, 12)
    np.testing.assert_allclose(rows[0].reshape(3, 4), np.eye(4)[:3], atol=1e-12)
    np.testing.assert_allclose(
        rows.reshape(7, 3, 4), chain_relative_poses(relative)[:, :3], rtol=1e-8, atol=1e-12
    )
    assert (tmp_path / "o" / "trajectory.png").stat().st_size > 0
    # the rotation (image alignment, with K scaled from the input to the network's size): a
    # 2-pixel pan at fx 50 is a turn of about 0.04 rad about the camera's y axis, every step
    angles = np.arccos(np.clip((np.trace(relative[:, :3, :3], axis1=1, axis2=2) - 1) / 2, -1, 1))
    np.testing.assert_allclose(angles, 2 / fx, rtol=0.15)
    about_y = np.abs(relative[:, 0, 2] - relative[:, 2, 0])  # 2 sin θ for a turn about y alone
    assert np.all(about_y > 0.9 * 2 * np.sin(angles))
    # a 3x3 K file is the same camera
    (tmp_path / "K.txt").write_text(f"{fx} 0 {cx}\n0 {fy} {cy}\n0 0 1\n")
    np.testing.assert_array_equal(read_intrinsics([str(tmp_path / "K.txt")]), K)


def test_infer_trajectory_refuses_what_it_cannot_do(
    checkpoint: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    np.save(tmp_path / "two.npy", _frames(2))
    np.save(tmp_path / "one.npy", _frames(1))
    mixed = tmp_path / "mixed"
    mixed.mkdir()
    cv2.imwrite(str(mixed / "000001.png"), _frames(1)[0])
    cv2.imwrite(str(mixed / "000002.png"), _frames(1, (40, 60))[0])
    (tmp_path / "K4.txt").write_text("1 0 0 0\n0 1 0 0\n0 0 1 0\n")
    (tmp_path / "Kskew.txt").write_text("50 0 30\n0.3 50 24\n0 0 1\n")
    k = ("--intrinsics", "50", "50", "30", "24")
    t = "--trajectory"
    cases = {
        "no intrinsics": ("two.npy", (t,), "needs the camera's --intrinsics"),
        "onnx engine": ("two.npy", (t, "--engine", "onnx", *k), "needs --engine torch"),
        "one frame": ("one.npy", (t, *k), "one frame; --trajectory needs at least 2"),
        "two sizes": ("mixed", (t, *k), "(frame 000002): 40x60 where the frames before are 48x60"),
        "three numbers": ("two.npy", (t, "--intrinsics", "50", "50", "30"), "FX FY CX CY"),
        "not numbers": ("two.npy", (t, "--intrinsics", "a", "b", "c", "d"), "not numbers"),
        "negative focal": ("two.npy", (t, "--intrinsics", "-5", "50", "30", "24"), "fx, fy > 0"),
        "tiny focal": ("two.npy", (t, "--intrinsics", "1e-300", "1e-300", "30", "24"), "focal"),
        "K of another size": (
            "two.npy",
            (t, "--intrinsics", "400", "400", "319.5", "255.5"),
            "principal point",
        ),
        "skewed K file": ("two.npy", (t, "--intrinsics", str(tmp_path / "Kskew.txt")), "pinhole"),
        "not a K file": ("two.npy", (t, "--intrinsics", str(tmp_path / "K4.txt")), "expected 3"),
        "missing K file": ("two.npy", (t, "--intrinsics", str(tmp_path / "no.txt")), "no.txt"),
        "K, no trajectory": ("two.npy", k, "--intrinsics is used by --trajectory only"),
    }
    for name, (source, extra, fragment) in cases.items():
        out_dir = tmp_path / f"out_{name.replace(' ', '_').replace(',', '')}"
        code, _, err = _run(
            capsys,
            *("--checkpoint", checkpoint, "--input", tmp_path / source, "--output", out_dir),
            *("--device", "cpu", "--no-png", *extra),
        )
        # one error line, the last (a frame of another size is found while the bar runs)
        lines = [line for line in err.strip().splitlines() if "infer (torch)" not in line]
        assert code == 1 and len(lines) == 1, f"{name}: {err!r}"
        assert lines[0].startswith("error: ") and fragment in lines[0], f"{name}: {lines[0]}"
        assert not out_dir.exists() or not any(out_dir.iterdir()), name  # nothing half-written
    # an earlier output stays as it was when a run into it fails on the way
    keep = tmp_path / "keep"
    assert _run(capsys, "--checkpoint", checkpoint, "--input", tmp_path / "two.npy",
                "--output", keep, "--device", "cpu", "--trajectory", *k)[0] == 0  # fmt: skip
    before = {f.name: f.read_bytes() for f in keep.iterdir()}
    code, _, err = _run(capsys, "--checkpoint", checkpoint, "--input", mixed, "--output", keep,
                        "--device", "cpu", "--batch-size", "1", "--trajectory", *k)  # fmt: skip
    assert code == 1 and "--trajectory needs frames of one size" in err
    assert {f.name: f.read_bytes() for f in keep.iterdir()} == before


def test_infer_trajectory_of_a_network_only_pose_needs_no_intrinsics(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """``model.pose_prior: none`` (the paper's pose): the network alone, no K; its poses are
    those of the pose network on every consecutive pair."""
    from thermodepth.predict import consecutive_relative_poses

    params = _params()
    params = dataclasses.replace(params, model=dataclasses.replace(params.model, pose_prior="none"))
    ckpt = save_test_checkpoint(tmp_path / "none.pt", params)
    frames = _panning(4, 2)
    np.save(tmp_path / "pan.npy", frames)
    code, out, err = _run(
        capsys,
        *("--checkpoint", ckpt, "--input", tmp_path / "pan.npy", "--output", tmp_path / "o"),
        *("--device", "cpu", "--batch-size", "2", "--no-png", "--trajectory"),
    )
    assert code == 0, err
    assert "trajectory of 3 steps" in out
    model, loaded = load_model(ckpt, torch.device("cpu"))
    whole = consecutive_relative_poses(model, frames, loaded, batch_size=3)
    relative = np.load(tmp_path / "o" / "relative_poses.npy", allow_pickle=False)
    np.testing.assert_allclose(relative, whole, atol=1e-6)
    assert not np.allclose(relative, np.eye(4))  # an untrained network's poses, not identities
