"""Hardening sweep: every stage and ``thermodepth infer`` over generated corrupted inputs.

Each variant copies small valid fixtures (a raw ViViD root, its processed root, a folder of raw
frames, checkpoints) into a fresh folder, corrupts one thing — a file, a params key, an output
path — and runs the real entry point in process (``pipeline/<stage>.py`` through ``run_stage``,
``thermodepth infer`` through ``cli.main``). For every variant: a non-zero exit, exactly one
``error:`` line on stderr naming a path, no traceback, and no file created, changed or removed
(the hashes of every input and output tree are the same before and after).
"""

from __future__ import annotations

import dataclasses
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from conftest import make_raw_vivid
from hardening_helpers import (
    ROOT,
    Outcome,
    alias_bomb,
    model_params,
    png_bomb,
    run_infer,
    run_script,
    save_test_checkpoint,
    set_param,
)
from hardening_helpers import tree_hash as hash_tree
from thermodepth.data import layout
from thermodepth.data.extract import extract
from thermodepth.params import load_params

pytestmark = [pytest.mark.data_loss, pytest.mark.silent, pytest.mark.traceback, pytest.mark.slow]

SEQ = "indoor_robust_global"
SEQUENCES = [SEQ, "indoor_robust_dark", "indoor_val1", "indoor_robust_varying"]
H, W = 48, 64  # model resolution of the fixture checkpoint


@dataclass(frozen=True)
class Fixtures:
    """The valid inputs every variant starts from (module scope, never modified)."""

    raw: Path
    processed: Path
    frames: Path
    checkpoints: dict[str, Path]  # "good", "nan", "model_int", "model_str"


@dataclass
class Work:
    """One variant's private copies (under its tmp_path) and the paths a command gets."""

    root: Path
    fx: Fixtures

    @property
    def raw(self) -> Path:
        return self.root / "data" / "raw"

    @property
    def processed(self) -> Path:
        return self.root / "data" / "processed"

    @property
    def frames(self) -> Path:
        return self.root / "frames"

    @property
    def params(self) -> Path:
        return self.root / "params.yaml"

    def set(self, section: str, key: str, value: str) -> None:
        self.params.write_text(set_param(self.params.read_text(), section, key, value))

    def frame(self, stem: str = "000002", seq: str = SEQ) -> Path:
        return self.raw / seq / layout.RAW_THERMAL_DIR / f"{stem}.png"

    def checkpoint_dir(self, kind: str) -> Path:
        """``<root>/ckpt/best_depth.pt`` linking to the module's ``kind`` checkpoint."""
        d = self.root / "ckpt"
        d.mkdir(exist_ok=True)
        (d / "best_depth.pt").symlink_to(self.fx.checkpoints[kind])
        return d


@pytest.fixture(scope="module")
def fx(tmp_path_factory: pytest.TempPathFactory) -> Fixtures:
    base = tmp_path_factory.mktemp("fuzz_fixtures")
    raw = make_raw_vivid(base / "raw", sequences=SEQUENCES)
    params = load_params(ROOT / "params.yaml")
    ex = dataclasses.replace(params.extract, raw_root=str(raw), height=24, width=32, workers=1)
    extract(raw, base / "processed", ex)
    frames = base / "frames"
    frames.mkdir()
    rng = np.random.default_rng(0)
    for i in range(6):
        cv2.imwrite(str(frames / f"{i + 1:06d}.png"), rng.integers(7000, 9000, (30, 40), np.uint16))
    good = save_test_checkpoint(base / "good.pt", model_params(H, W))
    state = torch.load(good, weights_only=True)
    ckpts = {"good": good}
    for kind, model in (
        (
            "nan",
            {
                k: v * float("nan") if v.is_floating_point() else v
                for k, v in state["model"].items()
            },
        ),
        ("model_int", 7),
        ("model_str", "hello"),
    ):
        torch.save({**state, "model": model}, base / f"{kind}.pt")
        ckpts[kind] = base / f"{kind}.pt"
    return Fixtures(raw, base / "processed", frames, ckpts)


# --- corruptions ------------------------------------------------------------------------------
def _png(kind: str) -> Callable[[Work], None]:
    def corrupt(w: Work) -> None:
        p = w.frame()
        img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        if kind == "truncated":
            p.write_bytes(p.read_bytes()[:-40])
        elif kind == "8bit":
            cv2.imwrite(str(p), (img >> 6).astype(np.uint8))
        elif kind == "rgb":
            cv2.imwrite(str(p), np.dstack([img] * 3))
        elif kind == "garbage":
            p.write_bytes(b"GIF89a" + bytes(200))
        elif kind == "bomb":
            png_bomb(p)
        elif kind == "odd_first":
            cv2.imwrite(str(w.frame("000001")), np.full((30, 40), 8000, np.uint16))
        elif kind == "gap":
            p.unlink()
        elif kind == "upper":
            p.rename(p.with_suffix(".PNG"))

    return corrupt


def _seq_file(name: str, text: str | None) -> Callable[[Work], None]:
    def corrupt(w: Work) -> None:
        path = w.raw / SEQ / name
        if text is None:
            rows = path.read_text().splitlines()
            path.write_text("\n".join(rows[:-1]) + "\n")
        elif text == "+row":
            path.write_text(path.read_text() + path.read_text().splitlines()[0] + "\n")
        elif text.startswith("row2="):
            rows = path.read_text().splitlines()
            rows[1] = text[5:]
            path.write_text("\n".join(rows) + "\n")
        else:
            path.write_text(text)

    return corrupt


def _reflect(w: Work) -> None:
    path = w.raw / SEQ / layout.RAW_POSES
    poses = np.loadtxt(path).reshape(-1, 3, 4)
    poses[3, :, 0] *= -1
    np.savetxt(path, poses.reshape(-1, 12))


def _calib(text: str | None) -> Callable[[Work], None]:
    def corrupt(w: Work) -> None:
        path = w.raw / layout.RAW_CALIB
        if text is None:
            path.unlink()
        else:
            path.write_text(text)

    return corrupt


def _depth(kind: str) -> Callable[[Work], None]:
    def corrupt(w: Work) -> None:
        path = w.raw / SEQ / layout.RAW_DEPTH_DIR / "000002.npy"
        if kind == "nan":
            np.save(path, np.full((24, 32), np.nan, np.float32))
        elif kind == "shape":
            np.save(path, np.ones((12, 16), np.float32))
        elif kind == "missing":
            path.unlink()
        else:
            path.write_bytes(b"\x93NUMPY garbage")

    return corrupt


def _param(section: str, key: str, value: str) -> Callable[[Work], None]:
    return lambda w: w.set(section, key, value)


def _params_text(kind: str) -> Callable[[Work], None]:
    def corrupt(w: Work) -> None:
        if kind == "duplicate":
            lines = w.params.read_text().splitlines()
            at = next(i for i, ln in enumerate(lines) if ln.startswith("train:"))
            w.params.write_text("\n".join([*lines[: at + 1], "  lr: 0.5", *lines[at + 1 :]]))
        elif kind == "empty":
            w.params.write_text("")
        elif kind == "not_utf8":
            w.params.write_bytes(w.params.read_bytes().replace(b"train:", b"tr\xe4in:", 1))
        elif kind == "directory":
            w.params.unlink()
            w.params.mkdir()
        elif kind == "well_lit_dir":
            (w.root / "lit").mkdir()
            w.set("extract", "well_lit_frames", str(w.root / "lit"))

    return corrupt


# Each variant: corruption, command ("extract", "map", "train", "eval", "infer", "synth") and,
# for output variants, where the output goes (a function of the Work).
@dataclass(frozen=True)
class Variant:
    corrupt: Callable[[Work], None]
    command: str = "extract"
    output: Callable[[Work], Path] | None = None


def _blocker(w: Work) -> Path:
    (w.root / "blocker").write_text("a file")
    return w.root / "blocker" / "out"


def _foreign(w: Work) -> Path:
    d = w.root / "mine"
    d.mkdir()
    (d / "thesis.tex").write_text("years of work")
    return d


def _file_out(w: Work) -> Path:
    (w.root / "out.txt").write_text("mine")
    return w.root / "out.txt"


def _nothing(w: Work) -> None:
    return None


def _split_unknown(w: Work) -> None:
    (w.processed / "train_indoor.txt").write_text("indoor_robust_global\nno_such_sequence\n")


def _proc_poses_short(w: Work) -> None:
    path = w.processed / SEQ / layout.PROC_POSES
    path.write_text("\n".join(path.read_text().splitlines()[:-1]) + "\n")


def _proc_cam(w: Work) -> None:
    (w.processed / SEQ / layout.PROC_CAM).write_text("1e-300 0 16\n0 1e-300 12\n0 0 1\n")


def _proc_png(w: Work) -> None:
    png = sorted((w.processed / SEQ / layout.PROC_THERMAL_DIR).glob("*.png"))[0]
    png.write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(30))


def _train_size_8(w: Work) -> None:
    w.set("train", "height", "8")
    w.set("train", "width", "8")


def _infer_frame(kind: str) -> Callable[[Work], None]:
    def corrupt(w: Work) -> None:
        p = w.frames / "000004.png"
        if kind == "bomb":
            png_bomb(p, 20000, 20000)
        elif kind == "8bit":
            cv2.imwrite(str(p), np.zeros((30, 40), np.uint8))
        else:
            p.write_bytes(p.read_bytes()[:100])

    return corrupt


VARIANTS: dict[str, Variant] = {
    # extract: raw frames
    "png_truncated": Variant(_png("truncated")),
    "png_8bit": Variant(_png("8bit")),
    "png_rgb": Variant(_png("rgb")),
    "png_garbage": Variant(_png("garbage")),
    "png_bomb": Variant(_png("bomb")),
    "png_odd_size_first": Variant(_png("odd_first")),
    "png_missing_frame": Variant(_png("gap")),
    "png_upper_case_extension": Variant(_png("upper")),
    # extract: poses, speeds
    "poses_nan": Variant(_seq_file(layout.RAW_POSES, "nan " * 12 + "\n")),
    "poses_short": Variant(_seq_file(layout.RAW_POSES, None)),
    "poses_extra_row": Variant(_seq_file(layout.RAW_POSES, "+row")),
    "poses_reflection": Variant(_reflect),
    "poses_not_rotation": Variant(_seq_file(layout.RAW_POSES, "row2=" + " ".join(["2"] * 12))),
    "poses_text": Variant(_seq_file(layout.RAW_POSES, "row2=a b c")),
    "velocity_negative": Variant(_seq_file(layout.RAW_VELOCITY, "row2=-3.0")),
    "velocity_short": Variant(_seq_file(layout.RAW_VELOCITY, None)),
    "velocity_extra": Variant(_seq_file(layout.RAW_VELOCITY, "+row")),
    # extract: calibration
    "calib_missing": Variant(_calib(None)),
    "calib_alias_bomb": Variant(_calib(f"K_Thermal: {alias_bomb(9)}\n")),
    "calib_principal_point": Variant(_calib("K_Thermal: 32 0 -5000 0 32 9000 0 0 1\n")),
    "calib_focal_tiny": Variant(_calib("K_Thermal: 1e-300 0 15.5 0 1e-300 11.5 0 0 1\n")),
    "calib_not_numeric": Variant(_calib("K_Thermal: [a, b, c]\n")),
    "calib_duplicate_key": Variant(_calib("K_Thermal: [1]\nK_Thermal: [2]\n")),
    # extract: depth
    "depth_nan": Variant(_depth("nan")),
    "depth_wrong_shape": Variant(_depth("shape")),
    "depth_missing": Variant(_depth("missing")),
    "depth_garbage": Variant(_depth("garbage")),
    # params (read by every stage; extract runs them)
    "params_duplicate_key": Variant(_params_text("duplicate")),
    "params_alias_bomb_lr": Variant(_param("train", "lr", alias_bomb(9))),
    "params_alias_bomb_betas": Variant(_param("train", "betas", alias_bomb(8))),
    "params_nan_min_speed": Variant(_param("extract", "min_speed", ".nan")),
    "params_inf_lr": Variant(_param("train", "lr", ".inf")),
    "params_empty": Variant(_params_text("empty")),
    "params_not_utf8": Variant(_params_text("not_utf8")),
    "params_is_directory": Variant(_params_text("directory")),
    "params_quote_in_raw_root": Variant(_param("extract", "raw_root", '"data/it\'s"')),
    "params_tile_grid_huge": Variant(_param("mapping", "tile_grid", "1000")),
    "params_n_bins_huge": Variant(_param("mapping", "n_bins", "1000000")),
    "params_seed_negative": Variant(_param("train", "seed", "-1")),
    "params_well_lit_is_directory": Variant(_params_text("well_lit_dir")),
    # extract: outputs
    "out_is_raw": Variant(_nothing, output=lambda w: w.raw),
    "out_is_parent_of_raw": Variant(_nothing, output=lambda w: w.raw.parent),
    "out_inside_raw": Variant(_nothing, output=lambda w: w.raw / SEQ / "processed"),
    "out_parent_is_file": Variant(_nothing, output=_blocker),
    "out_is_foreign_folder": Variant(_nothing, output=_foreign),
    "out_is_params_file": Variant(_nothing, output=lambda w: w.params),
    "swapped_arguments": Variant(_nothing, command="extract_swapped"),
    # map
    "map_out_is_input": Variant(_nothing, "map", output=lambda w: w.processed),
    "map_out_is_foreign_folder": Variant(_nothing, "map", output=_foreign),
    "map_split_unknown_sequence": Variant(_split_unknown, "map"),
    "map_pose_rows_mismatch": Variant(_proc_poses_short, "map"),
    "map_intrinsics_absurd": Variant(_proc_cam, "map"),
    "map_png_corrupt": Variant(_proc_png, "map"),
    # train (all refused before any training step)
    "train_size_8": Variant(_train_size_8, "train"),
    "train_checkpoints_inside_processed": Variant(
        _nothing, "train", output=lambda w: w.processed / "ckpt"
    ),
    # eval_depth
    "eval_nan_weights": Variant(_nothing, "eval:nan"),
    "eval_model_is_int": Variant(_nothing, "eval:model_int"),
    "eval_metrics_inside_processed": Variant(
        _nothing, "eval:good", output=lambda w: w.processed / "m.json"
    ),
    # infer
    "infer_output_is_input": Variant(_nothing, "infer:good", output=lambda w: w.frames),
    "infer_output_inside_input": Variant(_nothing, "infer:good", output=lambda w: w.frames / "o"),
    "infer_output_is_file": Variant(_nothing, "infer:good", output=_file_out),
    "infer_output_foreign_folder": Variant(_nothing, "infer:good", output=_foreign),
    "infer_bomb_in_the_middle": Variant(_infer_frame("bomb"), "infer:good"),
    "infer_8bit_in_the_middle": Variant(_infer_frame("8bit"), "infer:good"),
    "infer_truncated_in_the_middle": Variant(_infer_frame("truncated"), "infer:good"),
    "infer_nan_weights": Variant(_nothing, "infer:nan"),
    "infer_model_is_str": Variant(_nothing, "infer:model_str"),
    "infer_model_is_int": Variant(_nothing, "infer:model_int"),
    # synthesize
    "synth_over_a_foreign_raw_root": Variant(_nothing, "synth", output=lambda w: w.raw),
}


def _command(w: Work, v: Variant, out: Path | None) -> Outcome:
    kind, _, ckpt = v.command.partition(":")
    params = ["--params", w.params]
    if kind == "extract":
        return run_script("extract.py", w.raw, out or w.root / "data" / "out", *params)
    if kind == "extract_swapped":
        return run_script("extract.py", w.processed, w.raw, *params)
    if kind == "map":
        mapped = out or w.root / "data" / "mapped" / "indoor"
        return run_script("map_groups.py", w.processed, mapped, "--scene", "indoor", *params)
    if kind == "train":
        return run_script(
            "train.py", w.processed, w.root / "data" / "mapped", out or w.root / "ckpt",
            "--scene", "indoor", "--metrics", w.root / "m.json", "--figure", w.root / "f.png",
            *params,
        )  # fmt: skip
    if kind == "eval":
        return run_script(
            "eval_depth.py", w.processed, w.root / "ckpt", "--scene", "indoor",
            "--metrics", out or w.root / "m.json", "--figure", w.root / "f.png", *params,
        )  # fmt: skip
    if kind == "infer":
        return run_infer(
            "--checkpoint", w.fx.checkpoints[ckpt], "--input", w.frames,
            "--output", out or w.root / "out",
        )  # fmt: skip
    if kind == "synth":
        return run_script("synthesize.py", out, *params)
    raise AssertionError(kind)


def test_at_least_forty_variants_across_every_entry_point() -> None:
    commands = {v.command.split(":")[0] for v in VARIANTS.values()}
    assert len(VARIANTS) >= 40
    assert {"extract", "map", "train", "eval", "infer", "synth"} <= commands


@pytest.mark.parametrize("name", list(VARIANTS))
def test_corrupted_input_is_one_error_line_and_changes_nothing(
    fx: Fixtures, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, name: str
) -> None:
    monkeypatch.setenv("THERMODEPTH_TRACKING", "off")
    w = Work(tmp_path, fx)
    shutil.copytree(fx.raw, w.raw)
    shutil.copytree(fx.processed, w.processed)
    shutil.copytree(fx.frames, w.frames)
    text = set_param((ROOT / "params.yaml").read_text(), "extract", "raw_root", str(w.raw))
    text = set_param(text, "extract", "workers", "1")
    w.params.write_text(set_param(text, "mapping", "workers", "1"))
    variant = VARIANTS[name]
    variant.corrupt(w)
    out = variant.output(w) if variant.output is not None else None
    kind, _, ckpt = variant.command.partition(":")
    if kind == "eval":
        w.checkpoint_dir(ckpt)
    used = [fx.checkpoints[ckpt]] if ckpt else []  # no other command reads a checkpoint
    before = hash_tree(tmp_path, *used)
    outcome = _command(w, variant, out)
    assert outcome.escaped is None, f"{name}: escaped {outcome.escaped!r}"
    assert outcome.code == 1, f"{name}: exit {outcome.code}\n{outcome.stderr}"
    assert "Traceback" not in outcome.stderr
    assert len(outcome.errors) == 1, f"{name}: {outcome.stderr}"
    line = outcome.errors[0]
    assert str(tmp_path) in line or str(fx.checkpoints["good"].parent) in line, line
    assert hash_tree(tmp_path, *used) == before, f"{name}: files changed"
