"""Body of the ``report`` stage: ``docs/results.md`` from the eval stages' metrics files.

Tables I and II in the paper's layout, from ``metrics/depth_<scene>.json`` and
``metrics/pose_<scene>.json`` (:mod:`thermodepth.evaluation`), with the baselines beside ours,
the paper's own numbers for reference (:mod:`thermodepth.vivid`) and a one-line verdict per
group / sequence.

JSON in, Markdown out: this module reads only the metrics files and the dataset facts, never the
network, the geometry or torch, so that an edit to the model does not rerun the report.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from thermodepth.fileio import write_text
from thermodepth.metric_keys import (
    ALIGNMENT_CV,
    CONSTANT,
    CONSTANT_VELOCITY,
    DEPTH_BASELINES,
    DEPTH_METRIC_KEYS,
    EVAL_POSE_BASELINES,
    LAYOUT,
    ORB_ESSENTIAL,
    OURS,
    STATIC,
)
from thermodepth.vivid import PAPER_DEPTH, PAPER_POSE, POSE_SEQUENCES, depth_groups

BASELINE_LABELS: dict[str, str] = {
    LAYOUT: "Layout prior (train GT row median, median-scaled)",
    CONSTANT: "Constant depth (median-scaled)",
    STATIC: "Static camera (identity)",
    CONSTANT_VELOCITY: "Constant velocity (train mean step)",
    ALIGNMENT_CV: "Alignment rotation + train mean translation",
    ORB_ESSENTIAL: "ORB + essential matrix (OpenCV, mapped frames)",
}
PAPER_LABEL = "*Paper: Ours (real ViViD)*"

_DEPTH_HEADER = (
    "| Scene | Method | Architecture | Input | Supervision | Cap | AbsRel | SqRel | RMS | RMSlog "
    "| δ<1.25 | δ<1.25² | δ<1.25³ | ratio med | ratio std | images |"
)
_SUPERVISION = {"self_supervised": "T", "supervised": "Depth"}


def _fmt(value: float) -> str:
    return f"{value:.3f}"


def _depth_rows(data: dict[str, Any]) -> list[str]:
    method = data["method"]
    arch = method["encoder"].replace("resnet", "ResNet")
    cap = f"0-{data['max_depth']:g}m"
    ours = (
        f"Ours ({method['mapping']}, {method['resolution']}, {data['checkpoint']} "
        f"ep {data['epoch']})"
    )
    sup = _SUPERVISION.get(method["mode"], method["mode"])
    lines = []
    for group, res in _in_order(data["groups"], depth_groups(data["scene"])).items():
        if group in PAPER_DEPTH:
            cells = [_fmt(v) for v in PAPER_DEPTH[group]]
            lines.append(
                f"| {res['label']} | {PAPER_LABEL} | ResNet18 | Thermal | T | {cap} | "
                + " | ".join(cells)
                + " | - | - | - |"
            )
        if OURS not in res:
            lines.append(f"| {res['label']} | (no test images) |" + " - |" * 14)
            continue
        methods = [(BASELINE_LABELS[b], b, "-", "-", "-") for b in DEPTH_BASELINES if b in res]
        for name, key, arch_, input_, sup_ in (*methods, (ours, OURS, arch, "Thermal", sup)):
            m = res[key]
            cells = [_fmt(m[k]) for k in DEPTH_METRIC_KEYS]
            stats = [_fmt(m["ratio_median"]), _fmt(m["ratio_std"]), str(m["n_images"])]
            lines.append(
                f"| {res['label']} | {name} | {arch_} | {input_} | {sup_} | {cap} | "
                + " | ".join(cells + stats)
                + " |"
            )
    return lines


def _yes(flag: bool) -> str:
    return "yes" if flag else "**no**"


def _depth_verdicts(data: dict[str, Any]) -> list[str]:
    """One line per group: does ours beat the layout prior and the constant depth (AbsRel)?"""
    lines = []
    for res in _in_order(data["groups"], depth_groups(data["scene"])).values():
        if OURS not in res:
            continue
        ours = res[OURS]["abs_rel"]
        parts = []
        for name, label in ((LAYOUT, "layout prior"), (CONSTANT, "constant depth")):
            if name in res:
                base = res[name]["abs_rel"]
                parts.append(
                    f"beats {label}: {_yes(ours < base)} (AbsRel {ours:.4f} vs {base:.4f}, "
                    f"×{ours / base:.3f})"
                )
            else:
                parts.append(f"{label}: not in the metrics file")
        lines.append(f"- {res['label']}: " + "; ".join(parts))
    return lines


def _in_order(items: dict[str, Any], order: list[str] | tuple[str, ...]) -> dict[str, Any]:
    """``items`` in the paper's ``order`` (the JSON files are key-sorted), then any others."""
    keys = [k for k in order if k in items] + sorted(k for k in items if k not in order)
    return {k: items[k] for k in keys}


def _pose_cells(s: dict[str, Any]) -> str:
    return f"{s['ate_mean']:.4f}±{s['ate_std']:.4f} | {s['re_mean']:.4f}±{s['re_std']:.4f}"


def _pose_table(data: dict[str, Any]) -> list[str]:
    seqs = _in_order(data["sequences"], POSE_SEQUENCES.get(data["scene"], ()))
    method = data["method"]
    scene = data["scene"].capitalize()
    head = (
        "| Scene | Method | " + " | ".join(f"{s['label']} ATE | RE" for s in seqs.values()) + " |"
    )
    sep = "|---|---|" + "---|---|" * len(seqs)
    paper = [
        "{:.4f}±{:.4f} | {:.4f}±{:.4f}".format(*PAPER_POSE[k]) if k in PAPER_POSE else "- | -"
        for k in seqs
    ]
    rows = [f"| {scene} | {PAPER_LABEL} | " + " | ".join(paper) + " |"]
    for base in EVAL_POSE_BASELINES:
        if all(base in s.get("baselines", {}) for s in seqs.values()):
            cells = [_pose_cells(s["baselines"][base]) for s in seqs.values()]
            rows.append(f"| {scene} | {BASELINE_LABELS[base]} | " + " | ".join(cells) + " |")
    name = f"Ours ({method['mapping']}, {data['checkpoint']} ep {data['epoch']})"
    rows.append(f"| {scene} | {name} | " + " | ".join(_pose_cells(s) for s in seqs.values()) + " |")
    traj = [
        "",
        "| Sequence | frames | snippets | negative ATE scale (ours) | path length (m) "
        "| RMSE scale-aligned (m) | RMSE Sim(3)-aligned (m) |",
        "|---|---|---|---|---|---|---|",
    ]
    for seq_name, s in seqs.items():
        negative = s.get("negative_scale_fraction")
        negative_cell = f"{100 * negative:.0f}%" if negative is not None else "-"
        traj.append(
            f"| {seq_name} | {s['n_frames']} | {s['n_snippets']} | {negative_cell} "
            f"| {s['trajectory_length']:.3f} "
            f"| {s['trajectory_rmse_scale']:.4f} | {s['trajectory_rmse_sim3']:.4f} |"
        )
    return [head, sep, *rows, *traj, "", *_pose_verdicts(seqs)]


def _pose_verdicts(seqs: dict[str, Any]) -> list[str]:
    """One line per sequence: ours against the static camera (ATE and RE), constant velocity
    (ATE, as training validation's ``beats_constant_velocity_ate``; RE shown) and, where the
    metrics have it, the alignment rotation with the mean translation and the ORB two-view
    baseline (ATE; with ORB's share of failed pairs)."""
    lines = []
    for s in seqs.values():
        base = s.get("baselines", {})
        parts = []
        for name, label, need_re in (
            (STATIC, "static", True),
            (CONSTANT_VELOCITY, "constant velocity", False),
            (ALIGNMENT_CV, "alignment + mean translation", False),
            (ORB_ESSENTIAL, "ORB + essential matrix", False),
        ):
            if name not in base and name in (ALIGNMENT_CV, ORB_ESSENTIAL):
                continue  # metrics written before the baseline existed
            if name not in base:
                parts.append(f"{label}: not in the metrics file")
                continue
            b = base[name]
            wins = s["ate_mean"] < b["ate_mean"] and (not need_re or s["re_mean"] < b["re_mean"])
            rule = "ATE and RE" if need_re else "ATE"
            parts.append(
                f"beats {label} ({rule}): {_yes(wins)} (ATE {s['ate_mean']:.4f} vs "
                f"{b['ate_mean']:.4f}, RE {s['re_mean']:.4f} vs {b['re_mean']:.4f})"
            )
        if ORB_ESSENTIAL in base:
            failed = base[ORB_ESSENTIAL]["failed_fraction"]
            parts.append(
                f"ORB failed on {100 * failed:.0f}% of the pairs (scored by its last pose)"
            )
        negative = s.get("negative_scale_fraction", 0.0)
        if negative > 0:  # its ATE there was bought by flipping the prediction
            parts.append(f"negative ATE scale in {100 * negative:.0f}% of the snippets")
        lines.append(f"- {s['label']}: " + "; ".join(parts))
    return lines


def _read_metrics(metrics_dir: Path, prefix: str) -> list[dict[str, Any]]:
    out = []
    for path in sorted(metrics_dir.glob(f"{prefix}_*.json")):
        try:
            out.append(json.loads(path.read_text()))
        except json.JSONDecodeError as err:
            raise ValueError(f"{path}: not valid JSON ({err.msg})") from None
    order = {"indoor": 0, "outdoor": 1}
    return sorted(out, key=lambda d: (order.get(d.get("scene"), 2), str(d.get("scene"))))


def render_report(
    metrics_dir: str | Path,
    title: str = "Results",
    source: str = "Written by the `report` stage from `metrics/*.json`; do not edit by hand.",
    figures_dir: str = "figures",
    see_also: tuple[str, ...] = (),
    embed_figures: bool = True,
) -> str:
    """Markdown of Tables I and II from ``<metrics_dir>/depth_*.json`` and ``pose_*.json``.

    ``title``, ``source`` (the line under the title) and ``figures_dir`` (figure links, relative
    to the markdown file) default to the ``report`` stage's ``docs/results.md``; other runs of the
    same tables (``tools/run_profile.py``) name their own. ``see_also``: Markdown lines of a
    closing "See also" list (the report stage links the ablation report). ``embed_figures``
    False: the figures are listed as paths under ``figures_dir`` instead of shown (for tables
    committed apart from figures that are not).
    """
    metrics_dir = Path(metrics_dir)
    depth = _read_metrics(metrics_dir, "depth")
    pose = _read_metrics(metrics_dir, "pose")
    if not depth and not pose:
        raise ValueError(f"{metrics_dir}: no depth_*.json or pose_*.json metrics files")
    lines = [
        f"# {title}",
        "",
        source,
        "",
        "## Depth (Table I layout)",
        "",
        "Eigen metrics per image after per-image median scaling, averaged over the images of "
        "each test group; predictions clamped to the cap. *ratio med / std*: median of the "
        "per-image scale ratios and std of ratio / median (scale consistency, monodepth2). "
        "Two image-free baselines on the same images, scored the same way: *Layout prior*, the "
        "per-row median of the training split's GT depth (one depth map for every image: the "
        "average scene layout, nothing read from the image), and *Constant depth*, one depth "
        "everywhere. A model that does not beat the layout prior has learned no image-dependent "
        "depth. "
        "*Paper* rows: the paper's own results on the real ViViD test set, for reference only "
        "(not comparable when the data is the synthetic source).",
        "",
        _DEPTH_HEADER,
        "|" + "---|" * 16,
    ]
    for data in depth:
        lines.extend(_depth_rows(data))
    lines += ["", "Verdicts (AbsRel of ours against each baseline on the same images):", ""]
    for data in depth:
        lines.extend(_depth_verdicts(data))
    lines += [
        "",
        "## Pose (Table II layout)",
        "",
        "SfMLearner's 5-frame evaluation: ATE (m, least-squares scale per snippet) and RE (rad), "
        "mean ± std over all snippets of a sequence (stride 1). Baselines on the same snippets: "
        "*Static camera* (identity relative poses) and *Constant velocity* (every step the "
        "training split's mean consecutive-frame motion: chordal mean rotation, mean "
        "translation), and *Alignment rotation + train mean translation* (the rotation that "
        "`model.pose_prior: rotation_from_alignment` uses, estimated by image alignment of the "
        "frames, with the constant-velocity translation: a pose network whose translation beats "
        "it has learned more than the mean step). "
        "The fitted ATE scale may be negative, so a trajectory predicted backwards "
        "scores a small ATE: only RE, and the share of snippets with a negative scale (below "
        "each table), see the direction. Below each table: the full trajectory integrated from "
        "consecutive relative poses, RMSE after scale and after Umeyama Sim(3) alignment, and "
        "one verdict per sequence (beating the static camera needs ATE and RE below its own).",
        "",
    ]
    for data in pose:
        lines.extend([f"### {data['scene'].capitalize()} ({data['snippet']}-frame snippets)", ""])
        lines.extend(_pose_table(data))
        lines.append("")
    figures = [f"depth_{d['scene']}.png" for d in depth] + [
        f"trajectory_{d['scene']}.png" for d in pose
    ]
    if embed_figures:
        lines += ["## Figures", ""] + [f"![{f}]({figures_dir}/{f})" for f in figures]
    else:
        lines += ["## Figures", "", "Written by the same command (not committed):", ""]
        lines += [f"- `{figures_dir}/{f}`" for f in figures]
    if see_also:
        lines += ["", "## See also", ""] + [f"- {item}" for item in see_also]
    return "\n".join(lines) + "\n"


def write_report(metrics_dir: str | Path, out_path: str | Path, **labels: Any) -> Path:
    """Stage ``report``: write :func:`render_report` to ``out_path`` atomically.

    ``labels``: ``title``, ``source``, ``figures_dir``, ``see_also``, ``embed_figures`` of
    :func:`render_report`.
    """
    write_text(out_path, render_report(metrics_dir, **labels))
    return Path(out_path)
