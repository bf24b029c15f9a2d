"""Sensor value conventions (``model.input_units``, :mod:`thermodepth.data.units`): the fixed
normalization's full scale, the training input range stored at train time, and what ``thermodepth
infer`` refuses or warns about — a 16-bit centi-kelvin recording (27000–30000) and a Lepton-3-like
14-bit one (2900–3300) against a checkpoint trained on the default 14-bit counts (4200–10000)."""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
import torch

from hardening_helpers import model_params, save_test_checkpoint
from thermodepth.checkpoint import KEYS_ADDED, checkpoint_params, load_checkpoint
from thermodepth.cli import main
from thermodepth.data.preprocess import raw_to_input
from thermodepth.data.units import (
    InputCheck,
    InputRange,
    accepted_input,
    frame_range,
    to_centikelvin,
    training_input_range,
)
from thermodepth.engines import TorchEngine
from thermodepth.params import Params

H, W = 48, 64
# The range the default synthetic indoor training split gives (measured: p0.1 4196, p99.9 10077).
INDOOR_RANGE = InputRange("counts14", 64, 4196.0, 10077.0, 4274.0, 4364.0, 12000.0)


def _params(normalization: str = "fixed", units: str = "counts14") -> Params:
    p = model_params(H, W)
    model = dataclasses.replace(p.model, input_normalization=normalization, input_units=units)
    return dataclasses.replace(p, model=model)


def _checkpoint(folder: Path, normalization: str = "fixed", units: str = "counts14") -> Path:
    torch.set_num_threads(1)
    rng = dataclasses.replace(INDOOR_RANGE, units=units)
    if units == "centikelvin":  # a room at 291-302 K
        rng = dataclasses.replace(rng, low=29100.0, high=30200.0, maximum=33000.0)
    return save_test_checkpoint(
        folder / f"{normalization}_{units}.pt",
        _params(normalization, units),
        input_range=rng.to_dict(),
    )


@pytest.fixture(scope="module")
def fixed_ckpt(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _checkpoint(tmp_path_factory.mktemp("fixed"))


@pytest.fixture(scope="module")
def robust_ckpt(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _checkpoint(tmp_path_factory.mktemp("robust"), "robust")


def _recording(low: float, high: float, n: int = 3, dtype: type = np.uint16) -> np.ndarray:
    """A fake recording spanning ``low``–``high``: a smooth scene, one hot blob, noise."""
    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[:H, :W]
    base = low + (high - low) * (0.3 + 0.2 * np.sin(xx / 7.0) * np.cos(yy / 5.0))
    blob = 0.45 * (high - low) * np.exp(-((yy - 20) ** 2 + (xx - 30) ** 2) / 30.0)
    frames = np.stack([base + blob + rng.normal(0, (high - low) * 0.01, (H, W)) for _ in range(n)])
    frames = np.clip(frames, low, high)
    return frames.astype(dtype) if dtype is not np.uint16 else np.rint(frames).astype(np.uint16)


def _infer(
    capsys: pytest.CaptureFixture[str], ckpt: Path, frames: np.ndarray, tmp: Path, *extra: str
) -> tuple[int, str, str]:
    tmp.mkdir(parents=True, exist_ok=True)
    stack = tmp / "frames.npy"
    np.save(stack, frames)
    args = ["infer", "--checkpoint", str(ckpt), "--input", str(stack), "--output", str(tmp / "o")]
    code = main([*args, "--no-png", "--device", "cpu", *extra])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def _errors(err: str) -> list[str]:
    return [ln for ln in err.splitlines() if ln.startswith("error:")]


def _warnings(err: str) -> list[str]:
    return [ln for ln in err.splitlines() if ln.startswith("warning:")]


# --- the convention itself --------------------------------------------------------------------


def test_fixed_normalization_divides_by_the_units_full_scale() -> None:
    raw = np.array([[8192, 16383]], dtype=np.uint16)
    np.testing.assert_allclose(
        raw_to_input(raw, 0.45, 0.225, "fixed", "counts14"), (raw / 2**14 - 0.45) / 0.225, 1e-6
    )
    ck = np.array([[29315, 30000]], dtype=np.uint16)
    got = raw_to_input(ck, 0.45, 0.225, "fixed", "centikelvin")
    np.testing.assert_allclose(got, (ck / 2**16 - 0.45) / 0.225, atol=1e-6)
    assert np.abs(got).max() < 0.1  # a room in 0.01 K sits where 14-bit counts sit in 2^14
    # robust ignores the units: the same frame in any units gives the same input
    np.testing.assert_array_equal(
        raw_to_input(ck, 0.45, 0.225, "robust", "centikelvin"),
        raw_to_input(ck, 0.45, 0.225, "robust", "counts14"),
    )


def test_old_checkpoints_mean_14bit_counts(tmp_path: Path) -> None:
    """A checkpoint written before model.input_units existed loads as counts14, the convention
    it was trained with, and has no stored range (infer then checks the convention only)."""
    assert KEYS_ADDED[("model", "input_units")] == "counts14"
    ckpt = save_test_checkpoint(tmp_path / "old.pt", _params())
    state = load_checkpoint(ckpt)
    del state["params"]["model"]["input_units"]
    assert checkpoint_params(state, ckpt).model.input_units == "counts14"
    assert TorchEngine(ckpt, "cpu", 1).input_range is None


def test_accepted_input_matrix() -> None:
    assert accepted_input("counts14", "fixed", "counts14") is None
    assert accepted_input("counts14", "robust", "centikelvin") is None  # rescaled per frame
    assert accepted_input("counts14", "robust", "kelvin") is None
    assert accepted_input("centikelvin", "fixed", "celsius") is None  # an exact conversion
    refusal = accepted_input("counts14", "fixed", "centikelvin")
    assert refusal is not None and "model.input_normalization: robust" in refusal
    assert "model.input_units: centikelvin" in refusal
    assert accepted_input("centikelvin", "fixed", "counts14") is not None


def test_float_temperatures_become_centikelvin() -> None:
    k = np.array([[293.15, 300.004]], dtype=np.float32)
    np.testing.assert_array_equal(to_centikelvin(k, "kelvin", "x"), [[29315, 30000]])
    np.testing.assert_array_equal(to_centikelvin(k - 273.15, "celsius", "x"), [[29315, 30000]])
    with pytest.raises(ValueError, match="--input-units celsius"):  # °C given as kelvin
        to_centikelvin(np.array([[-5.0, 25.0]]), "kelvin", "x")
    with pytest.raises(ValueError, match="non-finite"):
        to_centikelvin(np.array([[np.nan]]), "celsius", "x")


def test_training_input_range_statistics_and_unit_refusal() -> None:
    frames = [np.full((4, 5), 4000 + 100 * i, dtype=np.uint16) for i in range(10)]
    frames[3][0, 0] = 9000  # one hot pixel
    found = training_input_range([6, 4], lambda s, i: frames[6 * s + i], "counts14", max_frames=10)
    assert found.frames == 10 and found.maximum == 9000.0
    assert (found.median_low, found.median_high) == (4000.0, 4900.0)
    expected = np.percentile(np.concatenate([f.ravel() for f in frames]), [0.1, 99.9])
    np.testing.assert_allclose([found.low, found.high], expected)
    assert InputRange.from_dict(found.to_dict(), "x") == found
    # a spread sample: 3 of 10 frames, first and last included
    assert training_input_range([10], lambda s, i: frames[i], "counts14", max_frames=3).frames == 3
    tlinear = [np.full((4, 5), 29300, dtype=np.uint16)]
    with pytest.raises(ValueError, match=r"set model\.input_units: centikelvin"):
        training_input_range([1], lambda s, i: tlinear[i], "counts14")
    assert training_input_range([1], lambda s, i: tlinear[i], "centikelvin").low == 29300.0


def test_range_check_counts_frames_and_keeps_the_first_warning() -> None:
    check = InputCheck("counts14", "fixed", 0.225, None, INDOOR_RANGE, "ck.pt")
    dark = np.full((8, 8), 4060, dtype=np.uint16)  # the indoor dark test frames: 136 below
    check.frame(dark, "f1")
    assert check.warning is None and check.out_of_range == 0  # within the tolerance (184)
    lower = np.full((8, 8), 4196 - 226, dtype=np.uint16)  # lepton14 outdoors: 226-250 below
    check.frame(lower, "f2")
    assert check.out_of_range == 1 and check.warning is not None
    check.warning, check.out_of_range = None, 0
    lepton = _recording(2900, 3300)
    for i, frame in enumerate(lepton):
        check.frame(frame, f"lepton{i}")
    assert check.out_of_range == 3 and check.warning is not None
    assert check.warning.startswith("lepton0: frame median") and "below" in check.warning
    robust = InputCheck("counts14", "robust", 0.225, None, INDOOR_RANGE, "ck.pt")
    robust.frame(lepton[0], "x")
    assert robust.warning is None  # the robust normalization does not depend on the level


def test_frame_range_of_one_frame() -> None:
    r = frame_range([np.arange(1000, dtype=np.uint16).reshape(20, 50)], "counts16")
    assert (r.low, r.high) == pytest.approx((0.999, 998.001))
    assert r.median_low == r.median_high == 499.5


# --- thermodepth infer ------------------------------------------------------------------------


def test_infer_refuses_16bit_centikelvin_with_a_14bit_checkpoint(
    capsys: pytest.CaptureFixture[str], fixed_ckpt: Path, tmp_path: Path
) -> None:
    tlinear = _recording(27000, 30000)
    code, out, err = _infer(capsys, fixed_ckpt, tlinear, tmp_path)
    assert code == 1 and out == ""
    (line,) = _errors(err)
    assert re.search(r"values up to 29\d\d\d exceed the 14-bit range of counts14", line)
    assert "model.input_normalization: robust" in line and "model.input_units: centikelvin" in line
    assert not line.endswith("...")  # not cut by stage.MAX_MESSAGE_CHARS
    assert err.strip().splitlines() == [line]  # refused before the progress bar started
    assert not (tmp_path / "o").exists()
    # declaring the units does not help a fixed checkpoint: counts cannot become kelvin
    code, _, err = _infer(capsys, fixed_ckpt, tlinear, tmp_path, "--input-units", "centikelvin")
    assert code == 1
    (line,) = _errors(err)
    assert "fixed input normalization (raw / 2^14)" in line and "cannot be converted" in line


def test_infer_runs_centikelvin_on_a_robust_checkpoint_when_told(
    capsys: pytest.CaptureFixture[str], robust_ckpt: Path, tmp_path: Path
) -> None:
    tlinear = _recording(27000, 30000)
    code, _, err = _infer(capsys, robust_ckpt, tlinear, tmp_path)
    assert code == 1
    assert "pass --input-units centikelvin" in _errors(err)[0]
    code, out, err = _infer(capsys, robust_ckpt, tlinear, tmp_path, "--input-units", "centikelvin")
    assert code == 0, err
    assert _errors(err) == [] and _warnings(err) == []
    assert "depth for 3 frames" in out and len(list((tmp_path / "o").glob("*.npy"))) == 3


def test_infer_warns_once_for_a_lepton_recording_outside_the_training_range(
    capsys: pytest.CaptureFixture[str], fixed_ckpt: Path, tmp_path: Path
) -> None:
    lepton = _recording(2900, 3300)
    code, out, err = _infer(capsys, fixed_ckpt, lepton, tmp_path)
    assert code == 0, err  # a warning, not a refusal: the values are valid 14-bit counts
    (line,) = _warnings(err)
    assert "frame 000001" in line and "below the training input range 4196-10077" in line
    assert "model.input_normalization: robust" in line
    assert "3 frames outside the training input range" in out
    # frames at the training level: no warning
    indoor = _recording(4200, 9000)
    code, out, err = _infer(capsys, fixed_ckpt, indoor, tmp_path)
    assert code == 0 and _warnings(err) == [] and "outside" not in out


def test_infer_float_kelvin_equals_the_centikelvin_frames(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    ckpt = _checkpoint(tmp_path, "fixed", "centikelvin")
    ck = _recording(29200, 30100)
    code, _, err = _infer(capsys, ckpt, ck, tmp_path / "a")
    assert code == 0, err
    kelvin = ck.astype(np.float64) / 100.0
    code, _, err = _infer(capsys, ckpt, kelvin, tmp_path / "b", "--input-units", "kelvin")
    assert code == 0, err
    for a in sorted((tmp_path / "a" / "o").glob("*.npy")):
        np.testing.assert_array_equal(np.load(a), np.load(tmp_path / "b" / "o" / a.name))
    # a folder of float32 TIFFs in °C (a radiometric camera's export): the same depth
    tiffs = tmp_path / "tiffs"
    tiffs.mkdir()
    for i, frame in enumerate(kelvin - 273.15):
        assert cv2.imwrite(str(tiffs / f"{i + 1}.tiff"), frame.astype(np.float32))
    out = tmp_path / "t"
    args = ["--checkpoint", ckpt, "--input", tiffs, "--output", out, "--no-png", "--device", "cpu"]
    code = main(["infer", *map(str, args), "--input-units", "celsius"])
    assert code == 0, capsys.readouterr().err
    for i in (1, 2, 3):
        got, want = np.load(out / f"{i}.npy"), np.load(tmp_path / "a" / "o" / f"00000{i}.npy")
        np.testing.assert_array_equal(got, want)
    # float frames without units: refused, naming what to pass
    code, _, err = _infer(capsys, ckpt, kelvin, tmp_path / "c")
    assert code == 1 and "pass --input-units kelvin or celsius" in _errors(err)[0]
    # uint16 frames declared as float temperatures: refused
    code, _, err = _infer(capsys, ckpt, ck, tmp_path / "d", "--input-units", "celsius")
    assert code == 1 and "means float temperatures" in _errors(err)[0]


# --- the MLflow pyfunc model: the same checks as infer --------------------------------------


def _pyfunc(ckpt: Path) -> Any:  # serving imports mlflow: imported here only
    from types import SimpleNamespace

    from thermodepth.serving import CHECKPOINT_ARTIFACT, DepthModel

    model = DepthModel()
    model.load_context(SimpleNamespace(artifacts={CHECKPOINT_ARTIFACT: str(ckpt)}))
    return model


def test_pyfunc_model_refuses_and_warns_as_infer_does(
    fixed_ckpt: Path, caplog: pytest.LogCaptureFixture
) -> None:
    from thermodepth.checkpoint import load_model
    from thermodepth.predict import predict_depth

    model = _pyfunc(fixed_ckpt)
    with pytest.raises(ValueError, match=r"values up to 29\d\d\d exceed the 14-bit range") as err:
        model.predict(None, _recording(27000, 30000))
    assert "model.input_units: centikelvin" in str(err.value) and "\n" not in str(err.value)
    # a JSON request's int64 values: cast losslessly, then checked the same way
    with pytest.raises(ValueError, match="exceed the 14-bit range"):
        model.predict(None, _recording(27000, 30000).astype(np.int64))
    with pytest.raises(ValueError, match=r"expected frames \[N, H, W\]"):
        model.predict(None, np.zeros((1, 2, H, W), dtype=np.uint16))
    # a Lepton-like level: depth, and one warning per loaded model
    lepton = _recording(2900, 3300)
    with caplog.at_level("WARNING", logger="thermodepth.serving"):
        depth = model.predict(None, lepton)
        model.predict(None, lepton)
    (record,) = caplog.records
    assert "below the training input range 4196-10077" in record.getMessage()
    net, params = load_model(fixed_ckpt, torch.device("cpu"))
    np.testing.assert_array_equal(depth, predict_depth(net, lepton, params, 8))
    caplog.clear()
    with caplog.at_level("WARNING", logger="thermodepth.serving"):
        _pyfunc(fixed_ckpt).predict(None, _recording(4200, 9000))
    assert caplog.records == []
