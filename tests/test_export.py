"""``thermodepth export --format onnx`` and ``infer --engine onnx``: the exported graph computes
what the eager model computes (both input normalizations, any batch and size), its metadata carries
the checkpoint's params, failures are one line, and a long video streams in bounded memory."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import onnx
import pytest
import torch

from hardening_helpers import model_params, save_test_checkpoint
from thermodepth import config
from thermodepth.checkpoint import load_model
from thermodepth.cli import main
from thermodepth.data.preprocess import raw_to_input
from thermodepth.data.units import InputRange
from thermodepth.engines import OnnxEngine, TorchEngine
from thermodepth.export import (
    META_PARAMS,
    ONNX_OPSET,
    export_onnx,
    normalize_raw,
    onnx_input_range,
    onnx_params,
    read_metadata,
)
from thermodepth.metrics import depth_errors
from thermodepth.params import Params, load_params
from thermodepth.synth import render_sequence

ROOT = Path(__file__).resolve().parents[1]
H, W = 64, 80  # model resolution of the test checkpoints (the default training resolution)


def _params(
    normalization: str = "fixed", h: int = H, w: int = W, units: str = "counts14"
) -> Params:
    p = model_params(h, w)
    return dataclasses.replace(
        p,
        model=dataclasses.replace(p.model, input_normalization=normalization, input_units=units),
    )


# a training input range as the train stage stores it (thermodepth.data.units.InputRange)
_RANGE = InputRange("counts14", 64, 4196.0, 10077.0, 4274.0, 4364.0, 12000.0)


@pytest.fixture(scope="module", params=["fixed", "robust"])
def exported(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> tuple:
    """(checkpoint, onnx file, normalization) for each input normalization."""
    torch.set_num_threads(1)
    folder = tmp_path_factory.mktemp(f"export_{request.param}")
    ckpt = save_test_checkpoint(
        folder / "best_depth.pt", _params(request.param), input_range=_RANGE.to_dict()
    )
    return ckpt, export_onnx(ckpt, folder / "depth.onnx"), request.param


@pytest.fixture(scope="module")
def synthetic_frames() -> np.ndarray:
    """Raw frames of the project's synthetic sensor: 2 indoor + 2 outdoor, uint16 [4, 64, 80]."""
    base = load_params(ROOT / "params.yaml").synth
    small = dataclasses.replace(base, height=H, width=W, workers=1)
    frames = [
        render_sequence(name, small, num_frames=2).frames
        for name in ("indoor_robust_global", "outdoor_robust_night1")
    ]
    return np.concatenate(frames)


def _eager_depth(ckpt: Path, raws: np.ndarray) -> np.ndarray:
    """Independent of the engines: numpy normalization, eager forward, 1 / finest disparity."""
    model, params = load_model(ckpt, torch.device("cpu"))
    m = params.model
    x = raw_to_input(raws, m.input_mean, m.input_std, m.input_normalization, m.input_units)
    with torch.no_grad():
        return 1.0 / model(torch.from_numpy(x)[:, None])[0][:, 0].numpy()


@pytest.mark.parametrize(
    ("normalization", "units", "offset"),
    [("fixed", "counts14", 0), ("robust", "counts14", 0), ("fixed", "centikelvin", 24000)],
)
def test_graph_normalization_equals_raw_to_input(
    normalization: str, units: str, offset: int
) -> None:
    rng = np.random.default_rng(1)
    raws = rng.integers(3000, 12000, (3, 24, 40)).astype(np.uint16) + np.uint16(offset)
    raws[1] = 7000 + offset  # a constant frame: the robust spread floor
    raws[2, :4] = 16000 + offset  # a hot object
    expected = raw_to_input(raws, 0.45, 0.225, normalization, units)  # type: ignore[arg-type]
    got = normalize_raw(
        torch.from_numpy(raws.astype(np.float32)),
        0.45,
        0.225,
        normalization,
        units,  # type: ignore[arg-type]
    )
    np.testing.assert_allclose(got.numpy(), expected, rtol=1e-6, atol=1e-6)
    if units == "centikelvin":  # the 16-bit full scale, not 2^14
        np.testing.assert_allclose(expected[1], (7000 + offset) / 2**16 / 0.225 - 2, rtol=1e-5)


def test_onnx_depth_equals_eager_on_synthetic_frames(
    exported: tuple, synthetic_frames: np.ndarray
) -> None:
    ckpt, path, _ = exported
    expected = _eager_depth(ckpt, synthetic_frames)
    got = OnnxEngine(path, threads=1).predict(synthetic_frames)
    assert got.shape == synthetic_frames.shape and got.dtype == np.float32
    assert np.max(np.abs(got - expected) / expected) < 1e-4
    # and the torch engine is the same eager computation
    torch_depth = TorchEngine(ckpt, "cpu").predict(synthetic_frames)
    assert np.max(np.abs(torch_depth - expected) / expected) < 1e-6


def test_one_file_runs_any_batch_and_size(exported: tuple) -> None:
    """Dynamic axes: batch 1 and 3, and a size the graph was not traced at (48 x 72 is not a
    multiple of 32: the decoder's upsampling follows the skip sizes)."""
    ckpt, path, _ = exported
    engine = OnnxEngine(path, threads=1)
    rng = np.random.default_rng(2)
    for shape in ((1, H, W), (3, 48, 72)):
        raws = rng.integers(5000, 9000, shape).astype(np.uint16)
        (got,) = engine.session.run(None, {"raw": raws})  # no resizing: the graph itself
        expected = _eager_depth(ckpt, raws)
        assert got.shape == shape
        assert np.max(np.abs(got - expected) / expected) < 1e-4


def test_metadata_round_trip(exported: tuple) -> None:
    ckpt, path, normalization = exported
    proto = onnx.load(str(path))
    assert max(o.version for o in proto.opset_import if o.domain in ("", "ai.onnx")) >= 17
    assert ONNX_OPSET >= 17
    (inp,) = proto.graph.input
    assert inp.type.tensor_type.elem_type == onnx.TensorProto.UINT16
    dims = [d.dim_param for d in inp.type.tensor_type.shape.dim]
    assert dims == ["N", "H", "W"]  # all three dynamic
    _, params = load_model(ckpt, torch.device("cpu"))
    assert onnx_params(path) == params
    assert onnx_params(path).model.input_normalization == normalization
    meta = read_metadata(path)
    assert json.loads(meta[META_PARAMS]) == config.to_dict(params)
    assert meta["thermodepth.epoch"] == "1" and meta["thermodepth.checkpoint"] == ckpt.name
    # the training input range travels with the file: infer checks ONNX input against it too
    assert onnx_input_range(path) == _RANGE == TorchEngine(ckpt, "cpu", 1).input_range
    assert OnnxEngine(path, threads=1).input_range == _RANGE


def test_centikelvin_checkpoint_exports_its_full_scale(tmp_path: Path) -> None:
    """A model of model.input_units centikelvin: the graph divides by 2^16, as raw_to_input."""
    ckpt = save_test_checkpoint(tmp_path / "ck.pt", _params(units="centikelvin"))
    path = export_onnx(ckpt, tmp_path / "ck.onnx")
    assert onnx_input_range(path) is None  # a checkpoint without a stored range
    raws = np.random.default_rng(4).integers(28000, 31000, (2, H, W)).astype(np.uint16)
    (got,) = OnnxEngine(path, threads=1).session.run(None, {"raw": raws})
    expected = _eager_depth(ckpt, raws)
    assert np.max(np.abs(got - expected) / expected) < 1e-4
    # the same weights read as counts14 give another depth: the units are in the graph
    as_counts = save_test_checkpoint(tmp_path / "c14.pt", _params(units="counts14"))
    assert np.max(np.abs(_eager_depth(as_counts, raws) - expected) / expected) > 1e-3


def _run(capsys: pytest.CaptureFixture[str], *args: object) -> tuple[int, str, str]:
    code = main([str(a) for a in args])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def test_export_cli_and_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    ckpt = save_test_checkpoint(tmp_path / "best_depth.pt", _params())
    out = tmp_path / "m" / "depth.onnx"
    code, stdout, err = _run(
        capsys, "export", "--checkpoint", ckpt, "--format", "onnx", "--output", out
    )
    assert code == 0, err
    assert "opset 17" in stdout and out.is_file()
    assert not [p for p in out.parent.iterdir() if p.name != out.name]  # no temporary left

    foreign = tmp_path / "foreign.pt"
    torch.save({"weights": torch.zeros(3)}, foreign)
    readonly = tmp_path / "ro"
    readonly.mkdir()
    readonly.chmod(0o555)
    cases = {
        "missing checkpoint": (tmp_path / "none.pt", tmp_path / "a.onnx", "checkpoint not found"),
        "foreign checkpoint": (foreign, tmp_path / "b.onnx", "not a thermodepth checkpoint"),
        "output is a folder": (ckpt, out.parent, "is a directory"),
        "output is the checkpoint": (ckpt, ckpt, "the output is the input"),
    }
    if os.geteuid() != 0:  # root writes into a read-only folder anyway
        cases["unwritable output"] = (ckpt, readonly / "c.onnx", "Permission denied")
    for name, (checkpoint, output, fragment) in cases.items():
        code, _, err = _run(capsys, "export", "--checkpoint", checkpoint, "--output", output)
        lines = err.strip().splitlines()
        assert code == 1, name
        assert len(lines) == 1 and lines[0].startswith("error: ") and fragment in lines[0], (
            name,
            err,
        )
    assert ckpt.is_file() and not (tmp_path / "a.onnx").exists()

    # a full disk: the write fails, the earlier file is left as it was
    before = out.read_bytes()
    code, _, err = _run(capsys, "export", "--checkpoint", ckpt, "--output", "/dev/full/x.onnx")
    assert code == 1 and err.startswith("error: ")
    assert out.read_bytes() == before

    # infer refuses an ONNX file that export did not write, and an .onnx with the torch engine
    other = tmp_path / "other.onnx"
    other.write_bytes(b"not a model")
    frames = tmp_path / "f.npy"
    np.save(frames, np.full((1, H, W), 7000, np.uint16))
    for engine, model, fragment in (
        ("onnx", other, "not an ONNX model"),
        ("torch", out, "needs --engine onnx"),
    ):
        code, _, err = _run(
            capsys, "infer", "--checkpoint", model, "--input", frames, "--output",
            tmp_path / f"o_{engine}", "--engine", engine,
        )  # fmt: skip
        assert code == 1 and fragment in err and len(err.strip().splitlines()) == 1, err


def test_infer_onnx_engine_equals_torch_engine(
    exported: tuple, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The whole command: same depth files from both engines, at the input's size."""
    ckpt, path, _ = exported
    rng = np.random.default_rng(3)
    frames = rng.integers(6000, 8000, (3, 96, 120)).astype(np.uint16)
    np.save(tmp_path / "f.npy", frames)
    outputs = {}
    for engine, model in (("torch", ckpt), ("onnx", path), ("onnx", ckpt)):
        out = tmp_path / f"o_{engine}_{model.suffix[1:]}"
        code, stdout, err = _run(
            capsys, "infer", "--checkpoint", model, "--input", tmp_path / "f.npy",
            "--output", out, "--engine", engine, "--threads", "1", "--device", "cpu",
        )  # fmt: skip
        assert code == 0, err
        assert f"3 frames at 96x120 ({engine} engine)" in stdout and "frames/s" in stdout
        outputs[out.name] = np.stack([np.load(out / f"00000{i}.npy") for i in (1, 2, 3)])
    reference = outputs.pop("o_torch_pt")
    assert reference.shape == frames.shape
    for depth in outputs.values():
        assert np.max(np.abs(depth - reference) / reference) < 1e-4


def _gray16_video(path: Path, frames: int, h: int = 64, w: int = 80) -> Path:
    writer = cv2.VideoWriter(
        str(path),
        cv2.VideoWriter_fourcc(*"FFV1"),
        30,
        (w, h),
        [cv2.VIDEOWRITER_PROP_DEPTH, cv2.CV_16U, cv2.VIDEOWRITER_PROP_IS_COLOR, 0],
    )
    if not writer.isOpened():
        pytest.skip("this OpenCV build cannot write 16-bit FFV1 video")
    yy, xx = np.mgrid[:h, :w]
    for i in range(frames):
        writer.write((7000 + 30 * np.sin((xx + i) / 4.0) + 10 * yy).astype(np.uint16))
    writer.release()
    return path


_PEAK_RSS = """
import resource, sys
from thermodepth.cli import main
code = main(sys.argv[1:])
print("peak_kib", resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)
sys.exit(code)
"""


def _peak_rss_kib(args: list[str]) -> int:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    done = subprocess.run(
        [sys.executable, "-c", _PEAK_RSS, *args], capture_output=True, text=True, env=env
    )
    assert done.returncode == 0, done.stderr[-2000:]
    return int(done.stdout.split("peak_kib")[-1])


@pytest.mark.slow
def test_long_video_streams_in_bounded_memory(tmp_path: Path) -> None:
    """Peak RSS of a 2000-frame gray16 video equals that of a 200-frame one (within 16 MiB),
    while holding the 2000 frames' inputs and outputs would take > 60 MiB; the side-by-side
    MP4 has every frame."""
    ckpt = save_test_checkpoint(tmp_path / "best_depth.pt", _params(h=40, w=48))
    h, w = 64, 80
    held = 2000 * h * w * (2 + 4 + 3 * 2)  # raw uint16 + depth float32 + side-by-side RGB
    assert held > 60 * 2**20
    peaks = {}
    for n in (200, 2000):
        video = _gray16_video(tmp_path / f"v{n}.mkv", n, h, w)
        out = tmp_path / f"o{n}"
        args = ["infer", "--checkpoint", str(ckpt), "--input", str(video), "--output", str(out)]
        peaks[n] = _peak_rss_kib([*args, "--device", "cpu", "--no-png", "--video"])
        assert len(list(out.glob("*.npy"))) == n
        cap = cv2.VideoCapture(str(out / "side_by_side.mp4"))
        assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == n
        ok, image = cap.read()
        cap.release()
        assert ok and image.shape == (h, 2 * w, 3)
    assert peaks[2000] - peaks[200] < 16 * 1024, peaks


@pytest.mark.slow
def test_int8_export_within_stated_tolerance(
    processed_vivid: Callable[..., Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """``--int8-calibration``: QDQ convolutions calibrated on the training split; on synthetic
    frames its depth stays within 2 % of the float model per pixel (median) and its AbsRel
    against the renderer's GT within 1 % relative (the tolerance docs/inference.md states)."""
    root = processed_vivid(n_frames=4, h=H, w=W)
    ckpt = save_test_checkpoint(tmp_path / "best_depth.pt", _params())
    out = tmp_path / "int8.onnx"
    code, stdout, err = _run(
        capsys, "export", "--checkpoint", ckpt, "--output", out,
        "--int8-calibration", root, "--calibration-frames", "8",
    )  # fmt: skip
    assert code == 0, err
    assert "int8" in stdout
    proto = onnx.load(str(out))
    assert sum(n.op_type == "QuantizeLinear" for n in proto.graph.node) > 10
    assert read_metadata(out)["thermodepth.quantization"].startswith("int8")
    assert onnx_params(out) == load_model(ckpt, torch.device("cpu"))[1]

    base = load_params(ROOT / "params.yaml").synth
    seq = render_sequence("indoor_robust_global", dataclasses.replace(base, height=H, width=W), 4)
    expected = _eager_depth(ckpt, seq.frames)
    got = OnnxEngine(out, threads=1).predict(seq.frames)
    assert np.median(np.abs(got - expected) / expected) < 0.02
    lo, cap = 0.1, 10.0
    abs_rel = [
        np.mean(
            [depth_errors(gt, d, lo, cap)["abs_rel"] for gt, d in zip(seq.depth, pred, strict=True)]
        )
        for pred in (expected, got)
    ]
    assert abs(abs_rel[1] / abs_rel[0] - 1) < 0.01, abs_rel
