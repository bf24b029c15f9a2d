"""The compact experiment metrics: the handful of numbers a user compares between experiments.

The stages' own JSON files (``metrics/depth_<scene>.json``, ``pose_<scene>.json``,
``train_<scene>.json``) hold everything: labels, sequence lists, every Eigen metric, std values,
snippet counts, trajectory fits. They stay the source of the report and of ``docs/``, but as
plain (non-metric) outputs: as DVC metrics they made ``dvc exp show`` 346 columns wide, ~40 of
them strings, booleans or lists. :func:`summarize` keeps, flat and numeric:

* per depth test group (``indoor_lit``, ``indoor_dark``, ``outdoor_night``): AbsRel and δ<1.25
  of the model, of the layout prior and of the constant depth (``<group>_abs_rel``,
  ``<group>_a1``, ``<group>_prior_abs_rel``, ``<group>_prior_a1``, ``<group>_constant_abs_rel``);
* per pose test sequence: ATE and RE, and the ATE of the static camera and of the
  constant-velocity model (``<seq>_ate``, ``<seq>_re``, ``<seq>_static_ate``, ``<seq>_cv_ate``);
* per scene: the best validation AbsRel during training (``<scene>_val_best_abs_rel``).

Training time is machine-dependent, so it goes to its own file (:func:`summarize_timing`): the
results summary stays byte-identical for the same params on any machine.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import Any

from thermodepth.metric_keys import CONSTANT, CONSTANT_VELOCITY, LAYOUT, OURS, STATIC
from thermodepth.vivid import GROUP_LABELS

DEPTH_FIELDS: tuple[tuple[str, str, str], ...] = (
    # (summary suffix, method in depth_<scene>.json, Eigen metric)
    ("abs_rel", OURS, "abs_rel"),
    ("a1", OURS, "a1"),
    ("prior_abs_rel", LAYOUT, "abs_rel"),
    ("prior_a1", LAYOUT, "a1"),
    ("constant_abs_rel", CONSTANT, "abs_rel"),
)
POSE_FIELDS: tuple[tuple[str, str | None, str], ...] = (
    # (summary suffix, baseline in pose_<scene>.json or None for the model, metric)
    ("ate", None, "ate_mean"),
    ("re", None, "re_mean"),
    ("static_ate", STATIC, "ate_mean"),
    ("cv_ate", CONSTANT_VELOCITY, "ate_mean"),
)


def _load(path: Path) -> dict[str, Any]:
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{path}: not valid JSON ({err.msg})") from None


def _number(value: Any, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ValueError(f"{where}: expected a number, got {value!r}")
    return float(value)


def summarize(metrics_dir: str | Path, scenes: tuple[str, ...]) -> dict[str, float]:
    """The flat summary of ``<metrics_dir>/{depth,pose,train}_<scene>.json``.

    Args:
        metrics_dir: folder of the stages' metrics files.
        scenes: scene types to read (every file must exist).

    Returns:
        ``{name: float}``, keys in a fixed order (groups and sequences as in the files).
    """
    metrics_dir = Path(metrics_dir)
    out: dict[str, float] = {}
    for scene in scenes:
        depth = _load(metrics_dir / f"depth_{scene}.json")
        for group, res in depth["groups"].items():
            if OURS not in res:
                continue  # no test images in this group
            for suffix, method, metric in DEPTH_FIELDS:
                where = f"depth_{scene}.json: groups.{group}.{method}.{metric}"
                out[f"{group}_{suffix}"] = _number(res[method][metric], where)
    for scene in scenes:
        pose = _load(metrics_dir / f"pose_{scene}.json")
        for seq, res in pose["sequences"].items():
            for suffix, baseline, metric in POSE_FIELDS:
                src = res if baseline is None else res["baselines"][baseline]
                out[f"{seq}_{suffix}"] = _number(src[metric], f"pose_{scene}.json: {seq}")
    for scene in scenes:
        train = _load(metrics_dir / f"train_{scene}.json")
        where = f"train_{scene}.json: best.abs_rel"
        out[f"{scene}_val_best_abs_rel"] = _number(train["best"]["abs_rel"], where)
    return out


def summarize_timing(metrics_dir: str | Path, scenes: tuple[str, ...]) -> dict[str, float]:
    """Training wall time per scene, minutes: the sum of the ``seconds`` column of
    ``<metrics_dir>/train_<scene>.tsv`` (epochs of a resumed run that predate epoch timing
    count as NaN, so the sum is NaN then)."""
    out = {}
    for scene in scenes:
        path = Path(metrics_dir) / f"train_{scene}.tsv"
        with path.open(newline="") as fh:
            rows = list(csv.DictReader(fh, delimiter="\t"))
        seconds = [float(r["seconds"]) for r in rows]
        total = math.fsum(seconds) if seconds else math.nan
        out[f"{scene}_train_minutes"] = round(total / 60.0, 2)
    return out


README_START = "<!-- results table: written by `python pipeline/summarize.py --readme-table` -->"
README_END = "<!-- end of results table -->"


def readme_table(summary: dict[str, float]) -> str:
    """The README's results table from a summary (:func:`summarize`): per depth test group,
    AbsRel and δ<1.25 of the model beside the layout prior and the constant depth."""
    lines = [
        "| test group | AbsRel ours | AbsRel layout prior | AbsRel constant | δ<1.25 ours "
        "| δ<1.25 layout prior |",
        "|---|---|---|---|---|---|",
    ]
    for group, label in GROUP_LABELS.items():
        if f"{group}_abs_rel" not in summary:
            continue
        v = {k: summary[f"{group}_{k}"] for k in ("abs_rel", "prior_abs_rel", "constant_abs_rel")}
        a1, prior_a1 = summary[f"{group}_a1"], summary[f"{group}_prior_a1"]
        lines.append(
            f"| {label} | {v['abs_rel']:.3f} | {v['prior_abs_rel']:.3f} | "
            f"{v['constant_abs_rel']:.3f} | {a1:.3f} | {prior_a1:.3f} |"
        )
    return "\n".join([README_START, *lines, README_END])
