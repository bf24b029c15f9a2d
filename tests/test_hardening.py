"""Hardening: nothing a user owns is ever destroyed, and every bad input is one clear line.

One test (or parametrized family) per failure case, each marked with its class —
``data_loss``, ``injection``, ``silent``, ``traceback``, ``resource`` (pyproject.toml's
markers) — and named after it. Every test here failed on the code before its fix. The
generated corrupted-input sweep is ``test_hardening_fuzz.py``.
"""

from __future__ import annotations

import errno
import logging
import os
import shutil
import sqlite3
import subprocess
import sys
import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
import yaml

from conftest import SMALL_SEQUENCES, make_processed_vivid, make_raw_vivid
from hardening_helpers import (
    ROOT,
    alias_bomb,
    model_params,
    png_bomb,
    run_infer,
    run_script,
    save_test_checkpoint,
    set_param,
    tree_hash,
)
from thermodepth.checkpoint import CheckpointError, load_checkpoint, load_model
from thermodepth.config import ParamsError, load_yaml_text, short_repr
from thermodepth.data import layout
from thermodepth.data.raw import load_raw_sequence
from thermodepth.fileio import OUTPUT_MARKER, atomic_dir, atomic_path, exclusive_lock
from thermodepth.params import load_params
from thermodepth.stage import run_stage

SEQ = "indoor_robust_global"
THREE = [SEQ, "indoor_robust_dark", "indoor_val1"]
H, W = 48, 64  # model resolution of the test checkpoints


@pytest.fixture(autouse=True)
def _no_tracking(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("THERMODEPTH_TRACKING", "off")


def _params_file(tmp: Path, raw_root: Path | str = "data/raw/synthetic", **edits: str) -> Path:
    """params.yaml of the project with ``extract.raw_root`` and ``section__key=value`` edits."""
    text = set_param((ROOT / "params.yaml").read_text(), "extract", "raw_root", str(raw_root))
    text = set_param(text, "extract", "workers", "1")
    text = set_param(text, "mapping", "workers", "1")
    for dotted, value in edits.items():
        section, key = dotted.split("__")
        text = set_param(text, section, key, value)
    path = tmp / "params.yaml"
    path.write_text(text)
    return path


def _extract_args(raw: Path, out: Path, params: Path) -> list[str | Path]:
    return [raw, out, "--params", params]


def _one_error(outcome, *must: str) -> str:
    assert outcome.escaped is None, f"traceback: {outcome.escaped!r}"
    assert outcome.code not in (0, -1), outcome.stderr
    assert len(outcome.errors) == 1, outcome.stderr
    line = outcome.errors[0]
    for text in must:
        assert text in line, line
    assert "Traceback" not in outcome.stderr
    return line


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return save_test_checkpoint(
        tmp_path_factory.mktemp("ckpt") / "best_depth.pt", model_params(H, W)
    )


def _frames_dir(path: Path, n: int = 3, shape: tuple[int, int] = (30, 40)) -> Path:
    path.mkdir(parents=True)
    rng = np.random.default_rng(0)
    for i in range(n):
        cv2.imwrite(str(path / f"{i + 1:06d}.png"), rng.integers(7000, 9000, shape, np.uint16))
    return path


# --- data loss --------------------------------------------------------------------------------
@pytest.mark.data_loss
@pytest.mark.parametrize("case", ["swapped", "out_is_raw", "out_is_parent_of_raw", "out_in_raw"])
def test_data_loss_extract_never_replaces_its_input(tmp_path: Path, case: str) -> None:
    """Swapped arguments, out == raw, out = a parent of raw (with unrelated files), out inside
    raw: one line, exit 1, every file as it was."""
    raw = make_raw_vivid(tmp_path / "data" / "raw", sequences=THREE)
    (tmp_path / "data" / "notes.txt").write_text("unrelated file of the user's\n")
    params = _params_file(tmp_path, raw)
    processed = tmp_path / "data" / "processed"
    assert run_script("extract.py", *_extract_args(raw, processed, params)).code == 0
    src, out = {
        "swapped": (processed, raw),
        "out_is_raw": (raw, raw),
        "out_is_parent_of_raw": (raw, tmp_path / "data"),
        "out_in_raw": (raw, raw / "processed"),
    }[case]
    before = tree_hash(tmp_path)
    outcome = run_script("extract.py", *_extract_args(src, out, params))
    line = _one_error(outcome, str(out))
    assert "refusing" in line or "destroy" in line
    assert tree_hash(tmp_path) == before


@pytest.mark.data_loss
@pytest.mark.slow
def test_data_loss_processed_root_as_raw_root_of_its_own_output(tmp_path: Path) -> None:
    """``extract.raw_root: data/processed``: run directly, the stage refuses before touching
    anything; under ``dvc repro``, DVC refuses the dep that is its own output (checked here on
    the project's dvc.yaml, so the stage's output is never deleted first)."""
    processed = make_processed_vivid(tmp_path / "v", sequences=THREE)
    params = _params_file(tmp_path, processed)
    before = tree_hash(processed)
    line = _one_error(
        run_script("extract.py", processed, processed, "--params", params), str(processed)
    )
    assert "raw_root" in line
    assert tree_hash(processed) == before

    from dvc.exceptions import CyclicGraphError
    from dvc.repo import Repo

    repo = tmp_path / "repo"
    repo.mkdir()
    subprocess.run(
        [Path(sys.executable).parent / "dvc", "init", "--no-scm", "-q"], cwd=repo, check=True
    )
    shutil.copy(ROOT / "dvc.yaml", repo / "dvc.yaml")
    _params_file(repo, "data/processed")
    with pytest.raises(CyclicGraphError, match="both a dependency and an output"):
        Repo(str(repo)).index.check_graph()


@pytest.mark.data_loss
def test_data_loss_map_with_output_equal_to_input(tmp_path: Path) -> None:
    processed = make_processed_vivid(tmp_path / "v", sequences=THREE)
    params = _params_file(tmp_path, processed)
    before = tree_hash(processed)
    outcome = run_script(
        "map_groups.py", processed, processed, "--scene", "indoor", "--params", params
    )
    _one_error(outcome, str(processed), "destroy")
    assert tree_hash(processed) == before


@pytest.mark.data_loss
@pytest.mark.parametrize("case", ["same", "output_inside_input", "foreign_output"])
def test_data_loss_infer_never_overwrites_input_or_foreign_folder(
    tmp_path: Path, checkpoint: Path, case: str
) -> None:
    frames = _frames_dir(tmp_path / "frames")
    output = {
        "same": frames,
        "output_inside_input": frames / "viz",
        "foreign_output": tmp_path / "home",
    }[case]
    if case == "foreign_output":
        output.mkdir()
        (output / "thesis.tex").write_text("years of work\n")
    before = tree_hash(tmp_path)
    outcome = run_infer("--checkpoint", checkpoint, "--input", frames, "--output", output)
    _one_error(outcome, str(output))
    assert tree_hash(tmp_path) == before


@pytest.mark.data_loss
def test_data_loss_atomic_dir_replaces_only_its_own_output(tmp_path: Path) -> None:
    out = tmp_path / "out"
    with atomic_dir(out, "writer") as tmp:
        (tmp / "a").write_text("1")
    assert (out / OUTPUT_MARKER).read_text().strip() == "writer"
    with atomic_dir(out, "writer") as tmp:  # a previous output of the same writer: replaced
        (tmp / "b").write_text("2")
    assert sorted(p.name for p in out.iterdir()) == [OUTPUT_MARKER, "b"]
    with pytest.raises(ValueError, match="an output of 'writer'"), atomic_dir(out, "other"):
        raise AssertionError("the body must not run")
    (out / OUTPUT_MARKER).unlink()
    with pytest.raises(ValueError, match="did not write"), atomic_dir(out, "writer"):
        raise AssertionError("the body must not run")
    assert (out / "b").read_text() == "2"


# --- shell injection --------------------------------------------------------------------------
def _dvc_cmd(repo: Path, stage: str) -> str:
    from dvc.repo import Repo

    return next(s for s in Repo(str(repo)).index.stages if s.name == stage).cmd


@pytest.mark.injection
@pytest.mark.parametrize("name", ["x$(touch pwned)", "with space", "semi;colon`uname`"])
@pytest.mark.slow
def test_injection_raw_root_is_one_argument_of_the_dvc_command(tmp_path: Path, name: str) -> None:
    """The extract command exactly as DVC renders it from dvc.yaml and params.yaml, run through
    the shell as ``dvc repro`` does: the path is one argument, nothing in it is executed."""
    repo = tmp_path / "repo"
    (repo / "data").mkdir(parents=True)
    subprocess.run(
        [Path(sys.executable).parent / "dvc", "init", "--no-scm", "-q"], cwd=repo, check=True
    )
    shutil.copy(ROOT / "dvc.yaml", repo / "dvc.yaml")
    os.symlink(ROOT / "pipeline", repo / "pipeline")
    raw = make_raw_vivid(repo / "data" / name, sequences=THREE)
    _params_file(repo, f"data/{name}", extract__height="12", extract__width="16")
    cmd = _dvc_cmd(repo, "extract")
    env = {
        **os.environ,
        "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}",
        "PYTHONPATH": str(ROOT / "src"),
    }
    done = subprocess.run(
        cmd, shell=True, cwd=repo, env=env, capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, done.stderr
    assert not (repo / "pwned").exists() and not (raw / "pwned").exists()
    manifest = yaml.safe_load((repo / "data" / "processed" / "manifest.json").read_text())
    assert manifest["source"]["root"] == f"data/{name}"


@pytest.mark.injection
def test_injection_quote_in_raw_root_is_refused(tmp_path: Path) -> None:
    with pytest.raises(ParamsError, match=r"extract: raw_root must not contain \"'\""):
        load_params(_params_file(tmp_path, '"data/it\'s"'))


# --- silent wrong results ---------------------------------------------------------------------
def _renumber(raw: Path, names: list[str]) -> Path:
    """Rename the sequence's thermal frames and depth maps to ``names`` (in time order)."""
    seq = raw / SEQ
    for directory, suffix in ((layout.RAW_THERMAL_DIR, ".png"), (layout.RAW_DEPTH_DIR, ".npy")):
        files = sorted((seq / directory).glob(f"*{suffix}"))
        for f, name in zip(files, names, strict=True):
            f.rename(f.with_name(f"tmp_{name}{suffix}"))
        for f in (seq / directory).glob("tmp_*"):
            f.rename(f.with_name(f.name[4:]))
    return seq


@pytest.mark.silent
def test_silent_unpadded_frame_names_keep_time_order(tmp_path: Path) -> None:
    raw = make_raw_vivid(tmp_path / "raw", sequences=[SEQ], n_frames=12)
    first = cv2.imread(str(raw / SEQ / layout.RAW_THERMAL_DIR / "000010.png"), -1)
    _renumber(raw, [str(i) for i in range(1, 13)])
    seq = load_raw_sequence(raw, SEQ)
    assert [p.stem for p in seq.frames] == [str(i) for i in range(1, 13)]
    np.testing.assert_array_equal(cv2.imread(str(seq.frames[9]), -1), first)


@pytest.mark.silent
@pytest.mark.parametrize("case", ["missing_frame", "extra_pose_row", "extra_velocity"])
def test_silent_frames_and_rows_must_pair_exactly(tmp_path: Path, case: str) -> None:
    raw = make_raw_vivid(tmp_path / "raw", sequences=[SEQ])
    seq = raw / SEQ
    if case == "missing_frame":
        (seq / layout.RAW_THERMAL_DIR / "000003.png").unlink()
        match = r"000004.png: frame numbers are not consecutive after 2 \(frame 3 is missing\)"
    elif case == "extra_pose_row":
        with (seq / layout.RAW_POSES).open("a") as fh:
            fh.write(" ".join(["1", "0", "0", "0", "0", "1", "0", "0", "0", "0", "1", "0"]) + "\n")
        match = "7 pose rows for 6 frames"
    else:
        with (seq / layout.RAW_VELOCITY).open("a") as fh:
            fh.write("0.2\n")
        match = "7 velocity values for 6 frames"
    with pytest.raises(ValueError, match=match):
        load_raw_sequence(raw, SEQ)


@pytest.mark.silent
def test_silent_upper_case_extension_is_warned_not_dropped_quietly(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    raw = make_raw_vivid(tmp_path / "raw", sequences=[SEQ])
    png = raw / SEQ / layout.RAW_THERMAL_DIR / "000003.png"
    png.rename(png.with_suffix(".PNG"))
    with caplog.at_level(logging.WARNING), pytest.raises(ValueError, match="frame 3 is missing"):
        load_raw_sequence(raw, SEQ)
    assert any(
        "000003.PNG" in r.getMessage() and "ignored" in r.getMessage() for r in caplog.records
    )


@pytest.mark.silent
def test_silent_reflection_is_not_a_rotation(tmp_path: Path) -> None:
    raw = make_raw_vivid(tmp_path / "raw", sequences=[SEQ])
    poses = np.loadtxt(raw / SEQ / layout.RAW_POSES).reshape(-1, 3, 4)
    poses[2, :, 0] *= -1  # R^T R = I still holds; det = -1
    np.savetxt(raw / SEQ / layout.RAW_POSES, poses.reshape(-1, 12))
    with pytest.raises(ValueError, match=r"row 3: the 3x3 block is a reflection \(det = -1\)"):
        load_raw_sequence(raw, SEQ)


@pytest.mark.silent
@pytest.mark.parametrize(
    ("K", "match"),
    [
        ([[32.0, 0, -5000.0], [0, 32.0, 9000.0], [0, 0, 1]], "principal point"),
        ([[1e-300, 0, 15.5], [0, 1e-300, 11.5], [0, 0, 1]], "focal lengths"),
    ],
)
def test_silent_absurd_intrinsics_are_refused(tmp_path: Path, K: list, match: str) -> None:
    raw = make_raw_vivid(tmp_path / "raw", sequences=THREE, K=np.array(K))
    params = _params_file(tmp_path, raw)
    out = tmp_path / "processed"
    line = _one_error(run_script("extract.py", raw, out, "--params", params), match)
    assert str(raw / layout.RAW_CALIB) in line
    assert not out.exists()


@pytest.mark.silent
def test_silent_duplicate_params_key_is_an_error(tmp_path: Path) -> None:
    lines = (ROOT / "params.yaml").read_text().splitlines()
    at = next(i for i, ln in enumerate(lines) if ln.startswith("train:"))
    text = "\n".join([*lines[: at + 1], "  lr: 0.5", *lines[at + 1 :]]) + "\n"
    path = tmp_path / "params.yaml"
    path.write_text(text)
    with pytest.raises(ParamsError, match=r"params.yaml: not valid YAML \(duplicate key 'lr'"):
        load_params(path)


def _corrupt_checkpoint(src: Path, dst: Path, how: str) -> Path:
    state = torch.load(src, weights_only=True)
    if how == "nan":
        state["model"] = {
            k: torch.full_like(v, float("nan")) if v.is_floating_point() else v
            for k, v in state["model"].items()
        }
    elif how == "model_int":
        state["model"] = 3
    elif how == "model_str":
        state["model"] = "hello"
    elif how == "epoch_str":
        state["epoch"] = "one"
    torch.save(state, dst)
    return dst


@pytest.mark.silent
def test_silent_nan_weights_are_refused_by_infer(tmp_path: Path, checkpoint: Path) -> None:
    bad = _corrupt_checkpoint(checkpoint, tmp_path / "nan.pt", "nan")
    frames = _frames_dir(tmp_path / "frames")
    out = tmp_path / "out"
    outcome = run_infer("--checkpoint", bad, "--input", frames, "--output", out)
    _one_error(outcome, str(bad), "NaN or inf")
    assert not out.exists()


@pytest.mark.silent
def test_silent_non_finite_network_output_is_refused(
    tmp_path: Path, checkpoint: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import thermodepth.predict

    real = thermodepth.predict.predict_depth
    monkeypatch.setattr(
        thermodepth.predict, "predict_depth", lambda *a, **k: real(*a, **k) * np.float32("inf")
    )
    frames = _frames_dir(tmp_path / "frames")
    out = tmp_path / "out"
    outcome = run_infer("--checkpoint", checkpoint, "--input", frames, "--output", out)
    _one_error(outcome, "non-finite depth")
    assert not out.exists()


def _store(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A project with a real mlflow.db holding one run."""
    from thermodepth import tracking

    for var in ("MLFLOW_TRACKING_URI", "DVC_ROOT", "DVC_EXP_NAME", "THERMODEPTH_TRACKING"):
        monkeypatch.delenv(var, raising=False)
    project = tmp_path / "proj"
    project.mkdir()
    (project / "dvc.yaml").write_text("stages: {}\n")
    with tracking.start_run("exp", "first", project_root=project) as run:
        run.log_metrics({"m": 1.0})
    return project


def _second_run(project: Path) -> tuple[list[str], str | None]:
    """Log into the store again: the TrackingWarning messages and the run id."""
    from thermodepth import tracking

    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        with tracking.start_run("exp", "second", project_root=project) as run:
            run.log_metrics({"m": 2.0})
    messages = [str(w.message) for w in record if issubclass(w.category, tracking.TrackingWarning)]
    return messages, run.run_id


@pytest.mark.silent
@pytest.mark.slow
def test_silent_corrupt_mlflow_db_is_detected(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capfd: pytest.CaptureFixture[str]
) -> None:
    project = _store(tmp_path, monkeypatch)
    db = project / "mlflow.db"
    with sqlite3.connect(db) as con:  # grow it so that garbage lands in table pages
        con.execute("CREATE TABLE filler (x TEXT)")
        con.executemany("INSERT INTO filler VALUES (?)", [("x" * 500,)] * 200)
    data = bytearray(db.read_bytes())
    middle = len(data) // 2
    data[middle : middle + 8192] = os.urandom(8192)
    db.write_bytes(bytes(data))
    before = db.read_bytes()
    capfd.readouterr()
    messages, run_id = _second_run(project)
    assert len(messages) == 1 and "corrupt database" in messages[0], messages
    assert run_id is None and db.read_bytes() == before
    assert capfd.readouterr().err.count("\n") == 0


# --- tracebacks -------------------------------------------------------------------------------
@pytest.mark.traceback
@pytest.mark.parametrize(
    ("code", "cause"),
    [
        (errno.ENOSPC, "No space left on device"),
        (errno.EROFS, "Read-only file system"),
        (errno.EEXIST, "File exists"),
        (errno.EISDIR, "Is a directory"),
        (errno.EACCES, "Permission denied"),
    ],
)
def test_traceback_os_errors_are_one_line_at_the_stage_boundary(
    capsys: pytest.CaptureFixture[str], code: int, cause: str
) -> None:
    def main() -> None:
        raise OSError(code, os.strerror(code), "/data/out/file.npy")

    with pytest.raises(SystemExit) as exc:
        run_stage(main)
    err = capsys.readouterr().err
    assert exc.value.code == 1
    assert err.startswith(f"error: /data/out/file.npy: {cause}") and err.count("\n") == 1


@pytest.mark.traceback
def test_traceback_short_write_on_a_full_disk_says_no_space(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``OSError: 5120 requested and 992 written`` carries no errno; near-zero free space makes
    it ENOSPC, naming the file; the previous file is kept."""
    target = tmp_path / "metrics.json"
    target.write_text("{}")
    monkeypatch.setattr(
        shutil, "disk_usage", lambda p: shutil._ntuple_diskusage(10**9, 10**9 - 900, 900)
    )
    with pytest.raises(OSError) as exc, atomic_path(target) as tmp:
        tmp.write_text("partial")
        raise OSError("5120 requested and 992 written")
    assert exc.value.errno == errno.ENOSPC and exc.value.filename == str(target)
    assert target.read_text() == "{}" and sorted(p.name for p in tmp_path.iterdir()) == [
        "metrics.json"
    ]


@pytest.mark.traceback
@pytest.mark.parametrize(
    "case", ["parent_is_file", "well_lit_is_dir", "params_is_dir", "params_not_utf8", "empty"]
)
def test_traceback_bad_paths_are_one_line(tmp_path: Path, case: str) -> None:
    raw = make_raw_vivid(tmp_path / "raw", sequences=[*THREE, "indoor_robust_varying"])
    params = _params_file(tmp_path, raw)
    out = tmp_path / "processed"
    if case == "parent_is_file":
        (tmp_path / "blocker").write_text("a file")
        out = tmp_path / "blocker" / "processed"
        must = [str(tmp_path / "blocker"), "is a file"]
    elif case == "well_lit_is_dir":
        (tmp_path / "lit").mkdir()
        params = _params_file(tmp_path, raw, extract__well_lit_frames=str(tmp_path / "lit"))
        must = [str(tmp_path / "lit"), "Is a directory"]
    elif case == "params_is_dir":
        params = tmp_path / "pdir"
        params.mkdir()
        must = [str(params), "is a directory"]
    elif case == "params_not_utf8":
        params.write_bytes(params.read_bytes().replace(b"extract:", b"extr\xffct:", 1))
        must = [str(params), "not UTF-8"]
    else:
        params.write_text("")
        must = [f"{params}: expected a mapping of keys, got an empty file"]
    before = tree_hash(tmp_path)
    line = _one_error(run_script("extract.py", raw, out, "--params", params), *must)
    assert ": : " not in line
    assert tree_hash(tmp_path) == before


@pytest.mark.traceback
def test_traceback_infer_output_is_a_file(tmp_path: Path, checkpoint: Path) -> None:
    frames = _frames_dir(tmp_path / "frames")
    target = tmp_path / "out.txt"
    target.write_text("mine")
    outcome = run_infer("--checkpoint", checkpoint, "--input", frames, "--output", target)
    _one_error(outcome, str(target), "not a directory")
    assert target.read_text() == "mine"


@pytest.mark.traceback
@pytest.mark.resource
def test_resource_png_bomb_is_refused_from_its_header(tmp_path: Path, checkpoint: Path) -> None:
    """A 40000 x 40000 header (a decompression bomb) in extract and in infer: one line naming the
    frame, decided from the IHDR chunk (nothing is decoded: cv2 would raise its own error)."""
    raw = make_raw_vivid(tmp_path / "raw", sequences=THREE)
    bomb = png_bomb(raw / SEQ / layout.RAW_THERMAL_DIR / "000002.png")
    params = _params_file(tmp_path, raw)
    _one_error(
        run_script("extract.py", raw, tmp_path / "p", "--params", params), str(bomb), "40000"
    )
    frames = _frames_dir(tmp_path / "frames", n=4)
    png_bomb(frames / "000003.png", 20000, 20000)
    out = tmp_path / "out"
    outcome = run_infer("--checkpoint", checkpoint, "--input", frames, "--output", out)
    _one_error(outcome, str(frames / "000003.png"), "20000x20000")
    assert not out.exists()


@pytest.mark.traceback
@pytest.mark.parametrize("size", ["8", "32"])
def test_traceback_network_too_small_is_a_params_error(tmp_path: Path, size: str) -> None:
    path = _params_file(tmp_path, train__height=size, train__width=size)
    with pytest.raises(ParamsError, match=r"train: height and width must be >= 40"):
        load_params(path)


@pytest.mark.traceback
@pytest.mark.parametrize(
    ("how", "match"),
    [
        ("model_int", "'model' must map parameter names to tensors, got int"),
        ("model_str", "'model' must map parameter names to tensors, got str"),
        ("epoch_str", "'epoch' must be an integer >= 0"),
    ],
)
def test_traceback_checkpoint_structure_is_type_checked(
    tmp_path: Path, checkpoint: Path, how: str, match: str
) -> None:
    bad = _corrupt_checkpoint(checkpoint, tmp_path / f"{how}.pt", how)
    with pytest.raises(CheckpointError, match=match):
        load_model(bad, torch.device("cpu"))


@pytest.mark.traceback
@pytest.mark.parametrize("shape", ["oserror", "torch_runtime_error"])
@pytest.mark.slow
def test_traceback_disk_full_while_saving_keeps_last_pt(
    tmp_path: Path, checkpoint: Path, monkeypatch: pytest.MonkeyPatch, shape: str
) -> None:
    """A full disk while writing a checkpoint: OSError(ENOSPC) naming the file, the previous
    ``last.pt`` intact. torch's zip writer (measured on a full tmpfs) raises ``RuntimeError:
    [enforce fail at inline_container.cc:672] . unexpected pos`` while handling the OSError."""
    last = tmp_path / "last.pt"
    shutil.copy(checkpoint, last)
    before = last.read_bytes()

    def full(obj: object, f) -> None:
        f.write(b"PK\x03\x04 partial")
        try:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        except OSError:
            if shape == "oserror":
                raise
            raise RuntimeError(
                "[enforce fail at inline_container.cc:672] . unexpected pos"
            ) from None

    monkeypatch.setattr(torch, "save", full)
    with pytest.raises(OSError) as exc:
        save_test_checkpoint(last, model_params(H, W))
    assert exc.value.errno == errno.ENOSPC and exc.value.filename == str(last)
    assert last.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["last.pt"]
    monkeypatch.undo()
    assert load_checkpoint(last)["epoch"] == 1


# --- resource blow-ups ------------------------------------------------------------------------
@pytest.mark.resource
def test_resource_calibration_alias_bomb(tmp_path: Path) -> None:
    raw = make_raw_vivid(tmp_path / "raw", sequences=THREE)
    (raw / layout.RAW_CALIB).write_text(f"K_Thermal: {alias_bomb(9)}\n")
    params = _params_file(tmp_path, raw)
    line = _one_error(run_script("extract.py", raw, tmp_path / "p", "--params", params), "alias")
    assert str(raw / layout.RAW_CALIB) in line


@pytest.mark.resource
@pytest.mark.parametrize("key", ["lr", "betas"])
def test_resource_params_alias_bomb_is_refused_with_a_short_line(tmp_path: Path, key: str) -> None:
    path = _params_file(tmp_path, **{f"train__{key}": alias_bomb(9)})
    with pytest.raises(ParamsError, match="alias") as exc:
        load_params(path)
    assert len(str(exc.value)) < 300


@pytest.mark.resource
def test_resource_make_repro_checks_params_before_dvc_parses_them(tmp_path: Path) -> None:
    # DVC's YAML parser has no alias bound: `make repro` runs our bounded loader first.
    recipe = (ROOT / "Makefile").read_text().split("\nrepro:", 1)[1].split("\n\n", 1)[0]
    lines = [ln.strip().lstrip("@") for ln in recipe.splitlines()[1:]]
    check = next(i for i, ln in enumerate(lines) if "load_params" in ln)
    assert check < next(i for i, ln in enumerate(lines) if "dvc repro" in ln)
    _params_file(tmp_path, **{"train__lr": alias_bomb(9)})  # writes tmp_path/params.yaml
    snippet = lines[check].split(" -c ", 1)[1].strip("'")
    result = subprocess.run(
        [sys.executable, "-c", snippet], cwd=tmp_path, capture_output=True, text=True, timeout=60
    )
    assert result.returncode == 1
    errors = [ln for ln in result.stderr.splitlines() if ln.startswith("error:")]
    assert len(errors) == 1 and "alias" in errors[0] and "Traceback" not in result.stderr


@pytest.mark.resource
def test_resource_yaml_document_size_is_bounded(tmp_path: Path) -> None:
    path = tmp_path / "params.yaml"
    path.write_text((ROOT / "params.yaml").read_text() + "#" * 2_000_000 + "\n")
    with pytest.raises(ParamsError, match="more than the 1000000"):
        load_params(path)


@pytest.mark.resource
@pytest.mark.slow
def test_resource_error_messages_quote_values_briefly(tmp_path: Path) -> None:
    huge = [list(range(10_000))] * 3
    assert len(short_repr(huge)) < 100
    path = _params_file(tmp_path, train__lr="[" + ", ".join(["1"] * 50_000) + "]")
    with pytest.raises(ParamsError) as exc:
        load_params(path)
    assert (
        str(exc.value).startswith(f"{path}: train.lr: expected a number")
        and len(str(exc.value)) < 200
    )


@pytest.mark.resource
@pytest.mark.parametrize(
    ("key", "value", "match"),
    [("tile_grid", "1000", "tile_grid must be <= 64"), ("n_bins", "1000000", "n_bins must be <=")],
)
def test_resource_mapping_sizes_are_bounded(
    tmp_path: Path, key: str, value: str, match: str
) -> None:
    with pytest.raises(ParamsError, match=match):
        load_params(_params_file(tmp_path, **{f"mapping__{key}": value}))


@pytest.mark.resource
def test_resource_tile_grid_larger_than_the_frame(tmp_path: Path) -> None:
    from thermodepth.mapping import enhance_local

    with pytest.raises(ValueError, match="tile_grid 40 is larger than the 24x32 frame"):
        enhance_local(np.zeros((24, 32)), 2.0, 40)


# --- smaller items ----------------------------------------------------------------------------
@pytest.mark.silent
@pytest.mark.parametrize(
    ("key", "value"),
    [
        ("train__lr", ".nan"),
        ("extract__min_speed", ".inf"),
        ("eval__min_depth", ".nan"),
        ("model__input_mean", "-.inf"),
    ],
)
def test_silent_non_finite_params_name_the_key(tmp_path: Path, key: str, value: str) -> None:
    dotted = key.replace("__", ".")
    with pytest.raises(ParamsError, match=rf"{dotted}: expected a finite number"):
        load_params(_params_file(tmp_path, **{key: value}))


@pytest.mark.traceback
@pytest.mark.parametrize("value", ["100000000000000000000000", "-1"])
def test_traceback_seed_out_of_range_names_the_key(tmp_path: Path, value: str) -> None:
    with pytest.raises(ParamsError, match=r"train: seed must be in \[0, 2\^32 - 1\]"):
        load_params(_params_file(tmp_path, train__seed=value))


@pytest.mark.data_loss
def test_data_loss_stale_temp_siblings_of_killed_runs_are_removed(tmp_path: Path) -> None:
    raw = make_raw_vivid(tmp_path / "raw", sequences=THREE)
    params = _params_file(tmp_path, raw)
    out = tmp_path / "data" / "processed"
    out.parent.mkdir()
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True, check=True).stdout.strip()  # fmt: skip
    stale = [
        out.parent / f".processed.{dead}.k2j4h5g6.tmp",  # ours, of a dead process
        out.parent / ".processed.ab12cd34.tmp",  # pid-less, from before
        out.parent / f".processed.old-{dead}",
    ]
    alive = out.parent / f".processed.{os.getpid()}.zzzzzzzz.tmp"  # a live writer's: kept
    for d in (*stale, alive):
        (d / "seq").mkdir(parents=True)
    unrelated = out.parent / ".processed.notes"
    unrelated.write_text("mine")
    assert run_script("extract.py", raw, out, "--params", params).code == 0
    assert not any(d.exists() for d in stale)
    assert alive.is_dir() and unrelated.read_text() == "mine"


@pytest.mark.traceback
def test_traceback_second_trainer_in_one_checkpoint_folder_is_refused(tmp_path: Path) -> None:
    ckpt = tmp_path / "checkpoints" / "indoor"
    params = _params_file(tmp_path)
    with exclusive_lock(ckpt, "training"):
        outcome = run_script(
            "train.py", tmp_path / "processed", tmp_path / "mapped", ckpt, "--scene", "indoor",
            "--metrics", tmp_path / "m.json", "--figure", tmp_path / "f.png", "--params", params,
        )  # fmt: skip
    _one_error(outcome, str(ckpt), "another training is running")
    with exclusive_lock(ckpt, "training"):  # released with the first holder
        pass


@pytest.mark.silent
@pytest.mark.slow
def test_silent_checkpoint_bytes_depend_on_values_only(tmp_path: Path) -> None:
    """Equal contents give equal bytes whether or not equal strings were one object (a resumed
    run's strings come back from ``last.pt`` as separate objects)."""
    word = "best_depth"
    copy = "".join(["best_", "depth"])
    assert copy == word and copy is not word
    shared, copied = (
        save_test_checkpoint(tmp_path / f"{name}.pt", model_params(H, W), history=history)
        for name, history in (("shared", [word, word]), ("copied", [word, copy]))
    )
    assert shared.read_bytes() == copied.read_bytes()


@pytest.mark.traceback
@pytest.mark.slow
def test_traceback_read_only_mlflow_db_is_one_warning(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capfd: pytest.CaptureFixture[str]
) -> None:
    from thermodepth import tracking

    project = _store(tmp_path, monkeypatch)
    db = project / "mlflow.db"
    before = db.read_bytes()
    real_access = os.access
    # root ignores permission bits; the store is read-only as far as os.access can tell
    monkeypatch.setattr(
        tracking.os, "access", lambda p, m: False if Path(p) == db else real_access(p, m)
    )
    capfd.readouterr()
    messages, run_id = _second_run(project)
    assert len(messages) == 1 and f"{db}: read-only" in messages[0], messages
    assert run_id is None
    assert db.read_bytes() == before and capfd.readouterr().err == ""


@pytest.mark.silent
def test_silent_frame_size_error_blames_the_odd_frame_even_first(tmp_path: Path) -> None:
    raw = make_raw_vivid(tmp_path / "raw", sequences=THREE)
    odd = raw / SEQ / layout.RAW_THERMAL_DIR / "000001.png"
    cv2.imwrite(str(odd), np.full((30, 40), 8000, np.uint16))
    params = _params_file(tmp_path, raw)
    line = _one_error(run_script("extract.py", raw, tmp_path / "p", "--params", params))
    assert line.startswith(f"error: {odd}: thermal frame has shape (30, 40), but 5 of")


@pytest.mark.silent
def test_silent_symlinked_folder_is_not_a_frame(tmp_path: Path) -> None:
    raw = make_raw_vivid(tmp_path / "raw", sequences=[SEQ])
    (tmp_path / "elsewhere").mkdir()
    os.symlink(tmp_path / "elsewhere", raw / SEQ / layout.RAW_THERMAL_DIR / "000007.png")
    seq = load_raw_sequence(raw, SEQ)
    assert [p.stem for p in seq.frames] == [f"{i:06d}" for i in range(1, 7)]


@pytest.mark.data_loss
def test_data_loss_infer_bad_frame_in_the_middle_writes_nothing(
    tmp_path: Path, checkpoint: Path
) -> None:
    frames = _frames_dir(tmp_path / "frames", n=20)
    cv2.imwrite(str(frames / "000015.png"), np.zeros((30, 40), np.uint8))  # 8-bit
    out = tmp_path / "out"
    outcome = run_infer(
        "--checkpoint", checkpoint, "--input", frames, "--output", out, "--batch-size", "2"
    )
    _one_error(outcome, str(frames / "000015.png"), "uint8")
    assert not out.exists() and [p.name for p in tmp_path.iterdir()] == ["frames"]


def test_all_small_sequences_still_extract(tmp_path: Path) -> None:
    """The guards refuse nothing a valid dataset holds (the whole fixture, every sequence)."""
    raw = make_raw_vivid(tmp_path / "raw", sequences=SMALL_SEQUENCES)
    params = _params_file(tmp_path, raw)
    out = tmp_path / "processed"
    outcome = run_script("extract.py", raw, out, "--params", params)
    assert outcome.code == 0, outcome.stderr
    assert (out / OUTPUT_MARKER).read_text().strip() == "extract"
    assert load_yaml_text((out / "manifest.json").read_text(), "manifest")["sequences"]
