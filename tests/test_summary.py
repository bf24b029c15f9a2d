"""The compact experiment metrics (summary stage): flat, numeric, taken from the stages' files."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from thermodepth.summary import summarize, summarize_timing


def _eigen(abs_rel: float, a1: float) -> dict:
    return {"abs_rel": abs_rel, "a1": a1, "rmse": 9.0, "n_images": 3}


def _pose(ate: float, re: float) -> dict:
    return {"ate_mean": ate, "re_mean": re, "ate_std": 9.0, "n_snippets": 7}


def _write(folder: Path, scene: str, group: str, seq: str, best: float) -> None:
    depth = {
        "scene": scene,
        "groups": {
            group: {
                "label": "Some Label",
                "sequences": ["a", "b"],
                "ours": _eigen(0.2, 0.7),
                "layout_prior": _eigen(0.25, 0.6),
                "constant_depth": _eigen(0.3, 0.5),
            },
            f"{scene}_empty": {"n_images": 0},  # a group without test images: left out
        },
    }
    pose = {
        "scene": scene,
        "method": {"encoder": "resnet18"},
        "sequences": {
            seq: {
                **_pose(0.02, 0.03),
                "label": "M_slow",
                "baselines": {"static": _pose(0.04, 0.05), "constant_velocity": _pose(0.01, 0.06)},
            }
        },
    }
    train = {"scene": scene, "beats_layout_prior": False, "best": {"abs_rel": best}}
    for name, obj in (("depth", depth), ("pose", pose), ("train", train)):
        (folder / f"{name}_{scene}.json").write_text(json.dumps(obj))


def test_summary_is_flat_numeric_and_exact(tmp_path: Path) -> None:
    _write(tmp_path, "indoor", "indoor_lit", "indoor_robust_dark", 0.31)
    _write(tmp_path, "outdoor", "outdoor_night", "outdoor_robust_night1", 0.41)
    out = summarize(tmp_path, ("indoor", "outdoor"))
    assert out == {
        "indoor_lit_abs_rel": 0.2,
        "indoor_lit_a1": 0.7,
        "indoor_lit_prior_abs_rel": 0.25,
        "indoor_lit_prior_a1": 0.6,
        "indoor_lit_constant_abs_rel": 0.3,
        "outdoor_night_abs_rel": 0.2,
        "outdoor_night_a1": 0.7,
        "outdoor_night_prior_abs_rel": 0.25,
        "outdoor_night_prior_a1": 0.6,
        "outdoor_night_constant_abs_rel": 0.3,
        "indoor_robust_dark_ate": 0.02,
        "indoor_robust_dark_re": 0.03,
        "indoor_robust_dark_static_ate": 0.04,
        "indoor_robust_dark_cv_ate": 0.01,
        "outdoor_robust_night1_ate": 0.02,
        "outdoor_robust_night1_re": 0.03,
        "outdoor_robust_night1_static_ate": 0.04,
        "outdoor_robust_night1_cv_ate": 0.01,
        "indoor_val_best_abs_rel": 0.31,
        "outdoor_val_best_abs_rel": 0.41,
    }
    assert all(type(v) is float for v in out.values())


def test_summary_rejects_a_non_number(tmp_path: Path) -> None:
    _write(tmp_path, "indoor", "indoor_lit", "indoor_robust_dark", 0.31)
    train = json.loads((tmp_path / "train_indoor.json").read_text())
    train["best"]["abs_rel"] = True
    (tmp_path / "train_indoor.json").write_text(json.dumps(train))
    with pytest.raises(ValueError, match=r"train_indoor\.json: best\.abs_rel: expected a number"):
        summarize(tmp_path, ("indoor",))


def test_timing_sums_the_epoch_seconds(tmp_path: Path) -> None:
    (tmp_path / "train_indoor.tsv").write_text("epoch\tloss\tseconds\n1\t1.0\t60.0\n2\t0.9\t30.0\n")
    (tmp_path / "train_outdoor.tsv").write_text("epoch\tloss\tseconds\n1\t1.0\tnan\n")
    out = summarize_timing(tmp_path, ("indoor", "outdoor"))
    assert out["indoor_train_minutes"] == 1.5
    assert math.isnan(out["outdoor_train_minutes"])  # an epoch of unknown time: unknown total


def test_readme_table_is_the_committed_summary() -> None:
    """The README's results table is the one `summarize.py --readme-table` prints for the
    committed metrics/summary.json (regenerate it after a repro that changes the numbers)."""
    from thermodepth.summary import README_END, README_START, readme_table

    root = Path(__file__).resolve().parents[1]
    readme = (root / "README.md").read_text()
    block = readme[readme.index(README_START) : readme.index(README_END) + len(README_END)]
    summary = json.loads((root / "metrics" / "summary.json").read_text())
    assert block == readme_table(summary)
