"""The report stage (thermodepth.report): hand-written metrics files in, the expected Markdown out.

The metrics files are written here by hand (no network, no evaluation), so every expected cell
and verdict is derived from the numbers below, and the module's promise — JSON in, Markdown out,
without the network, the geometry or torch — is checked in a fresh interpreter.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from thermodepth.metric_keys import DEPTH_METRIC_KEYS
from thermodepth.report import render_report, write_report
from thermodepth.vivid import PAPER_DEPTH

ROOT = Path(__file__).resolve().parents[1]


def _depth_metrics(abs_rel: float, n_images: int = 4) -> dict[str, float]:
    """Every Eigen metric ``abs_rel + k / 100`` (k = column), easy to recognise in a row."""
    out = {k: abs_rel + i / 100 for i, k in enumerate(DEPTH_METRIC_KEYS)}
    return out | {"ratio_median": 2.0, "ratio_std": 0.25, "n_images": n_images}


def _group(label: str, ours: float, layout: float, constant: float) -> dict[str, Any]:
    return {
        "label": label,
        "sequences": ["seq"],
        "n_images": 4,
        "n_skipped": 0,
        "ours": _depth_metrics(ours),
        "layout_prior": _depth_metrics(layout),
        "constant_depth": _depth_metrics(constant),
    }


def _snippets(ate: float, re: float) -> dict[str, float]:
    return {"n_snippets": 6, "ate_mean": ate, "ate_std": ate / 10, "re_mean": re, "re_std": re / 10}


def _write_metrics(root: Path) -> None:
    method = {"mapping": "tctr_lde", "mode": "self_supervised", "encoder": "resnet18",
              "resolution": "64x80", "epochs": 3}  # fmt: skip
    depth = {
        "scene": "indoor",
        "checkpoint": "best_depth",
        "epoch": 2,
        "method": method,
        "min_depth": 0.001,
        "max_depth": 10.0,
        "layout_prior": {"train_sequences": ["a"], "n_train_frames": 9},
        "groups": {  # ours beats the layout prior in the dark only, the constant everywhere
            "indoor_lit": _group("Indoor Well-lit", 0.30, 0.25, 0.40),
            "indoor_dark": _group("Indoor Dark", 0.10, 0.20, 0.40),
        },
    }
    seq = {
        "label": "M_slow + I_dark",
        "n_frames": 10,
        **_snippets(0.02, 0.01),
        "ate_nonneg_mean": 0.02,
        "negative_scale_fraction": 0.5,
        "baselines": {"static": _snippets(0.03, 0.02), "constant_velocity": _snippets(0.01, 0.005)},
        "trajectory_rmse_scale": 0.5,
        "trajectory_rmse_sim3": 0.25,
        "trajectory_length": 3.0,
    }
    pose = {"scene": "indoor", "checkpoint": "best_pose", "epoch": 3, "method": method,
            "snippet": 5, "sequences": {"indoor_robust_dark": seq}}  # fmt: skip
    root.mkdir(parents=True, exist_ok=True)
    # key-sorted, as write_json writes them: indoor_dark before indoor_lit
    (root / "depth_indoor.json").write_text(json.dumps(depth, sort_keys=True))
    (root / "pose_indoor.json").write_text(json.dumps(pose, sort_keys=True))


def test_report_tables_and_verdicts_from_hand_written_metrics(tmp_path: Path) -> None:
    _write_metrics(tmp_path / "metrics")
    report = render_report(tmp_path / "metrics")
    lines = report.splitlines()
    # depth rows: the paper's group order (not the file's), the paper row first, then the
    # baselines and ours; cells are the file's numbers at 3 decimals
    rows = [line for line in lines if line.startswith("| Indoor ")]
    assert [r.split(" | ")[0:2] for r in rows[:8]] == [
        ["| Indoor Well-lit", "*Paper: Ours (real ViViD)*"],
        ["| Indoor Well-lit", "Layout prior (train GT row median, median-scaled)"],
        ["| Indoor Well-lit", "Constant depth (median-scaled)"],
        ["| Indoor Well-lit", "Ours (tctr_lde, 64x80, best_depth ep 2)"],
        ["| Indoor Dark", "*Paper: Ours (real ViViD)*"],
        ["| Indoor Dark", "Layout prior (train GT row median, median-scaled)"],
        ["| Indoor Dark", "Constant depth (median-scaled)"],
        ["| Indoor Dark", "Ours (tctr_lde, 64x80, best_depth ep 2)"],
    ]
    assert rows[7] == (
        "| Indoor Dark | Ours (tctr_lde, 64x80, best_depth ep 2) | ResNet18 | Thermal | T | 0-10m "
        "| 0.100 | 0.110 | 0.120 | 0.130 | 0.140 | 0.150 | 0.160 | 2.000 | 0.250 | 4 |"
    )
    paper = " | ".join(f"{v:.3f}" for v in PAPER_DEPTH["indoor_dark"])
    assert rows[4].endswith(f"| 0-10m | {paper} | - | - | - |")
    assert (
        "- Indoor Well-lit: beats layout prior: **no** (AbsRel 0.3000 vs 0.2500, ×1.200); "
        "beats constant depth: yes (AbsRel 0.3000 vs 0.4000, ×0.750)"
    ) in lines
    assert (
        "- Indoor Dark: beats layout prior: yes (AbsRel 0.1000 vs 0.2000, ×0.500); "
        "beats constant depth: yes (AbsRel 0.1000 vs 0.4000, ×0.250)"
    ) in lines
    # pose: the paper row, the baselines, ours; the trajectory table; one verdict line
    assert "| Indoor | Static camera (identity) | 0.0300±0.0030 | 0.0200±0.0020 |" in lines
    assert "| Indoor | Ours (tctr_lde, best_pose ep 3) | 0.0200±0.0020 | 0.0100±0.0010 |" in lines
    assert "| indoor_robust_dark | 10 | 6 | 50% | 3.000 | 0.5000 | 0.2500 |" in lines
    assert (
        "- M_slow + I_dark: beats static (ATE and RE): yes (ATE 0.0200 vs 0.0300, RE 0.0100 vs "
        "0.0200); beats constant velocity (ATE): **no** (ATE 0.0200 vs 0.0100, RE 0.0100 vs "
        "0.0050); negative ATE scale in 50% of the snippets"
    ) in lines
    assert lines[-2:] == [
        "![depth_indoor.png](figures/depth_indoor.png)",
        "![trajectory_indoor.png](figures/trajectory_indoor.png)",
    ]


def test_write_report_writes_what_render_report_renders(tmp_path: Path) -> None:
    _write_metrics(tmp_path / "metrics")
    out = write_report(tmp_path / "metrics", tmp_path / "docs" / "results.md")
    assert out.read_text() == render_report(tmp_path / "metrics")
    assert "## See also" not in out.read_text()
    linked = write_report(tmp_path / "metrics", tmp_path / "r.md", see_also=("[a](a.md)",))
    assert linked.read_text().endswith("## See also\n\n- [a](a.md)\n")
    listed = render_report(tmp_path / "metrics", figures_dir="runs/x/f", embed_figures=False)
    assert "![" not in listed
    assert listed.endswith(
        "## Figures\n\nWritten by the same command (not committed):\n\n"
        "- `runs/x/f/depth_indoor.png`\n- `runs/x/f/trajectory_indoor.png`\n"
    )


def test_report_without_metrics_is_an_error(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="no depth"):
        render_report(tmp_path)


def test_report_names_a_broken_metrics_file(tmp_path: Path) -> None:
    (tmp_path / "depth_indoor.json").write_text("{not json")
    with pytest.raises(ValueError, match=r"depth_indoor\.json: not valid JSON"):
        render_report(tmp_path)


def test_report_imports_neither_the_network_nor_torch() -> None:
    """JSON in, Markdown out: an edit to the model must not rerun the report stage (its
    dvc.yaml deps are the modules this import loads)."""
    code = (
        "import sys, thermodepth.report\n"
        "heavy = ('torch', 'cv2', 'thermodepth.models', 'thermodepth.geometry',"
        " 'thermodepth.params', 'thermodepth.evaluation')\n"
        "print(sorted(m for m in heavy if m in sys.modules))"
    )
    env = os.environ | {"PYTHONPATH": str(ROOT / "src")}
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True
    )
    assert out.stdout.strip() == "[]"
