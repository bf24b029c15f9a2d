"""Bodies of the ``eval_depth``, ``eval_pose`` and ``report`` stages.

* :func:`evaluate_depth` — Table I: for each test group of a scene type (``indoor_lit``,
  ``indoor_dark``, ``outdoor_night``; :data:`thermodepth.data.splits.TEST_GROUPS`) predict depth
  from the raw frames, compute :func:`thermodepth.metrics.depth_errors` per image (median
  scaling, caps 10 m / 80 m), average over images; plus the same for two image-free baselines
  scored on the same images through the same function: a constant depth (after median scaling
  it predicts the image's median GT depth everywhere) and the layout prior (the per-row median
  of the *training* split's GT depth, :func:`thermodepth.metrics.layout_prior` — an image-free
  per-row median beat our first trained models, so beating the constant alone proves little);
  and the Fig.-7-style qualitative figure.
* :func:`evaluate_pose` — Table II: 5-frame snippets (stride 1, SfMLearner) over each of the
  paper's pose sequences, ATE/RE mean ± std and the share of snippets whose least-squares ATE
  scale is negative (their ATE was bought by flipping the prediction); the same for a static
  camera and a constant-velocity model (the training split's mean step,
  :func:`thermodepth.predict.pose_baseline_steps`) on the same snippets; the full trajectory
  integrated from consecutive relative poses and aligned to GT by scale and by Umeyama Sim(3),
  plotted.
* :func:`write_report` — ``docs/results.md`` from the metrics files, in the paper's layout, with
  the baselines beside ours and a one-line verdict per group / sequence.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from thermodepth import tracking
from thermodepth.checkpoint import checkpoint_path, load_checkpoint, load_model
from thermodepth.config import flatten, to_dict
from thermodepth.data.layout import read_split
from thermodepth.data.processed import ProcessedSequence, load_sequence, load_split
from thermodepth.data.splits import TEST_GROUPS
from thermodepth.fileio import write_json, write_text
from thermodepth.mapping import apply_method
from thermodepth.metrics import (
    DEPTH_METRIC_KEYS,
    NoValidPixelsError,
    align_trajectory,
    depth_errors,
    layout_prior,
    mean_depth_errors,
    resize_depth,
    rotation_angle,
    snippet_summary,
)
from thermodepth.params import Params
from thermodepth.predict import (
    POSE_BASELINES,
    chain_relative_poses,
    consecutive_relative_poses,
    constant_relative_poses,
    pose_baseline_steps,
    poses_relative_to_first,
    predict_depth,
    resolve_device,
    snippet_pairs,
)
from thermodepth.viz import (
    QualitativeRow,
    TrajectoryPanel,
    save_qualitative_figure,
    save_trajectory_figure,
)

# Table II's sequences (paper: M_slow+I_dark, M_slow+I_vary, M_aggressive+I_local; night 1, 2).
POSE_SEQUENCES: dict[str, tuple[str, ...]] = {
    "indoor": ("indoor_robust_dark", "indoor_robust_varying", "indoor_aggresive_local"),
    "outdoor": ("outdoor_robust_night1", "outdoor_robust_night2"),
}
POSE_LABELS: dict[str, str] = {
    "indoor_robust_dark": "M_slow + I_dark",
    "indoor_robust_varying": "M_slow + I_vary",
    "indoor_aggresive_local": "M_aggressive + I_local",
    "outdoor_robust_night1": "M_slow + I_night (1)",
    "outdoor_robust_night2": "M_slow + I_night (2)",
}
GROUP_LABELS: dict[str, str] = {
    "indoor_lit": "Indoor Well-lit",
    "indoor_dark": "Indoor Dark",
    "outdoor_night": "Outdoor Night",
}
OURS = "ours"
CONSTANT = "constant_depth"
LAYOUT = "layout_prior"
DEPTH_BASELINES: tuple[str, ...] = (LAYOUT, CONSTANT)
"""Image-free depth baselines of each group (``groups.<group>.<name>``), in report order."""
BASELINE_LABELS: dict[str, str] = {
    LAYOUT: "Layout prior (train GT row median, median-scaled)",
    CONSTANT: "Constant depth (median-scaled)",
    "static": "Static camera (identity)",
    "constant_velocity": "Constant velocity (train mean step)",
}

# The paper's own results ("Ours" rows of Tables I and II; real ViViD, 200 epochs), printed
# beside ours for reference. Not comparable on the synthetic source; same protocol otherwise.
PAPER_DEPTH: dict[str, tuple[float, ...]] = {  # abs_rel, sq_rel, rmse, rmse_log, a1, a2, a3
    "indoor_lit": (0.152, 0.121, 0.538, 0.196, 0.814, 0.965, 0.992),
    "indoor_dark": (0.149, 0.109, 0.517, 0.192, 0.813, 0.969, 0.994),
    "outdoor_night": (0.109, 0.703, 4.132, 0.150, 0.887, 0.980, 0.994),
}
PAPER_POSE: dict[str, tuple[float, float, float, float]] = {  # ATE mean, std, RE mean, std
    "indoor_robust_dark": (0.0059, 0.0032, 0.0082, 0.0058),
    "indoor_robust_varying": (0.0054, 0.0042, 0.0083, 0.0102),
    "indoor_aggresive_local": (0.0293, 0.0180, 0.0489, 0.0328),
    "outdoor_robust_night1": (0.0546, 0.0282, 0.0287, 0.0142),
    "outdoor_robust_night2": (0.0509, 0.0266, 0.0271, 0.0123),
}
PAPER_LABEL = "*Paper: Ours (real ViViD)*"


def depth_groups(scene: str) -> list[str]:
    """Table I groups of a scene type, in the paper's order."""
    return [g for g, (s, _) in TEST_GROUPS.items() if s == scene]


def method_info(params: Params) -> dict[str, Any]:
    """What was run, from the checkpoint's own params (for the results table)."""
    return {
        "mapping": params.mapping.method,
        "mode": params.train.mode,
        "encoder": params.model.encoder,
        "resolution": f"{params.train.height}x{params.train.width}",
        "epochs": params.train.epochs,
    }


def _experiment(scene: str) -> str:
    # The issue asks for the eval runs to sit in the training run's experiment (train_<scene>),
    # so that a checkpoint's training curve and its test metrics are compared side by side.
    return f"train_{scene}"


def _log(
    scene: str,
    stage: str,
    params: Params,
    out: dict[str, Any],
    metrics: dict[str, float],
    files: list[Path],
    train_run_id: str | None,
) -> None:
    """The one MLflow call site of the eval stages (best-effort, see thermodepth.tracking).

    ``train_run_id``: the training run that wrote the checkpoint (stored in it); the eval run is
    tagged with it and nested under it (same experiment), so the UI shows which training
    produced which test numbers.
    """
    root = tracking.find_project_root()
    tags = {"stage": stage, "dvc.lock": tracking.dvc_lock_hash(root, f"{stage}@{scene}")}
    if train_run_id:
        tags.update({tracking.TAG_TRAIN_RUN: train_run_id, tracking.TAG_PARENT_RUN: train_run_id})
    with tracking.start_run(_experiment(scene), f"{stage}_{scene}", tags=tags) as run:
        run.log_params(
            {
                "eval": to_dict(params.eval),
                "checkpoint": {"name": out["checkpoint"], "epoch": out["epoch"]},
                "method": out["method"],
            }
        )
        run.log_metrics(metrics)
        for path in files:
            run.log_artifact(path)


def _load(
    checkpoint_dir: str | Path, name: str, device: torch.device
) -> tuple[Any, Params, int, str | None]:
    """Model, its params, its epoch and the MLflow run id of its training (None: untracked).

    Sets the intra-op thread count to the one the model was trained with (``train.threads`` of
    its params): test metrics, too, should not depend on the machine's core count.
    """
    path = checkpoint_path(checkpoint_dir, name)
    model, params = load_model(path, device)
    torch.set_num_threads(params.train.threads)
    state = load_checkpoint(path)
    return model, params, int(state["epoch"]), state.get("mlflow_run_id")


def _group_sequences(root: Path, group: str) -> list[ProcessedSequence]:
    return [load_sequence(root, name) for name in read_split(root, "test", group)]


def _chunks(n: int, size: int) -> Iterator[range]:
    for start in range(0, n, size):
        yield range(start, min(n, start + size))


def _mapped_frame(raw: np.ndarray, params: Params, scene: str) -> np.ndarray:
    """Displayable thermal frame (the mapping the model was trained with), uint8 ``[H, W]``."""
    m = params.mapping
    return apply_method(raw[None], m.method, m.n_bins, m.clip_limit[scene], m.tile_grid)[0]


def _evaluate_group(
    model: Any,
    sequences: list[ProcessedSequence],
    params: Params,
    model_params: Params,
    scene: str,
    group: str,
    prior: np.ndarray,
) -> tuple[dict[str, Any], list[QualitativeRow]]:
    """Per-image errors of one Table I group → averaged results and the figure rows.

    ``prior``: the layout prior ``[H, W]`` (:func:`thermodepth.metrics.layout_prior`)."""
    cap, lo = params.eval.max_depth[scene], params.eval.min_depth
    total = sum(len(s) for s in sequences)
    k = min(params.eval.num_figure_frames, total)
    chosen = set(np.linspace(0, total - 1, k).round().astype(int).tolist()) if total else set()
    ours: list[dict[str, float]] = []
    baselines: dict[str, list[dict[str, float]]] = {name: [] for name in DEPTH_BASELINES}
    rows: list[QualitativeRow] = []
    skipped = 0
    position = 0
    bar = tqdm(total=total, desc=f"eval_depth {group}", unit="img")
    for seq in sequences:
        for idx in _chunks(len(seq), params.eval.batch_size):
            raws = np.stack([seq.read_thermal(i) for i in idx])
            preds = predict_depth(model, raws, model_params, batch_size=len(idx))
            for raw, pred, i in zip(raws, preds, idx, strict=True):
                gt = seq.read_depth(i)
                try:
                    err = depth_errors(gt, pred, lo, cap)
                    constant = depth_errors(gt, np.ones_like(gt), lo, cap)
                    layout = depth_errors(gt, prior, lo, cap)
                except NoValidPixelsError:
                    skipped += 1  # no GT in range: upstream would average a NaN in
                else:
                    ours.append(err)
                    baselines[CONSTANT].append(constant)
                    baselines[LAYOUT].append(layout)
                    if position in chosen:
                        scaled = np.clip(resize_depth(pred, *gt.shape) * err["ratio"], lo, cap)
                        label = f"{seq.name} #{seq.stems[i]}"
                        mapped = _mapped_frame(raw, model_params, scene)
                        rows.append(QualitativeRow(label, mapped, gt, scaled))
                position += 1
            bar.update(len(idx))
    bar.close()
    result: dict[str, Any] = {
        "label": GROUP_LABELS.get(group, group),
        "sequences": [s.name for s in sequences],
        "n_images": len(ours),
        "n_skipped": skipped,
    }
    if ours:
        result[OURS] = mean_depth_errors(ours)
        for name, errors in baselines.items():
            result[name] = mean_depth_errors(errors)
    return result, rows


def evaluate_depth(
    processed_root: str | Path,
    checkpoint_dir: str | Path,
    scene: str,
    params: Params,
    metrics_path: str | Path,
    figure_path: str | Path,
) -> dict[str, Any]:
    """Stage ``eval_depth@<scene>``: Table I metrics JSON and the qualitative figure.

    Returns the metrics dict written to ``metrics_path``::

        {"scene", "checkpoint", "epoch", "method": {...}, "min_depth", "max_depth",
         "layout_prior": {"train_sequences": [...], "n_train_frames"},
         "groups": {"<group>": {"label", "sequences", "n_images", "n_skipped",
                                "ours": {abs_rel, ..., a3, ratio_median, ratio_std, n_images},
                                "constant_depth": {...}, "layout_prior": {...}}}}

    The layout prior is computed from the GT of ``<processed_root>/train_<scene>.txt``'s
    sequences (valid range: the same caps), at the GT resolution.
    """
    root = Path(processed_root)
    groups = depth_groups(scene)
    if not groups:
        raise ValueError(f"eval_depth: no Table I test groups for scene type {scene!r}")
    device = resolve_device(params.eval.device)
    model, model_params, epoch, train_run = _load(checkpoint_dir, params.eval.checkpoint, device)
    train_seqs = load_split(root, "train", scene)
    prior = layout_prior(train_seqs, params.eval.min_depth, params.eval.max_depth[scene])
    out: dict[str, Any] = {
        "scene": scene,
        "checkpoint": params.eval.checkpoint,
        "epoch": epoch,
        "method": method_info(model_params),
        "min_depth": params.eval.min_depth,
        "max_depth": params.eval.max_depth[scene],
        "layout_prior": {
            "train_sequences": [s.name for s in train_seqs],
            "n_train_frames": sum(len(s) for s in train_seqs),
        },
        "groups": {},
    }
    figure_rows: list[QualitativeRow] = []
    for group in groups:
        sequences = _group_sequences(root, group)
        result, rows = _evaluate_group(model, sequences, params, model_params, scene, group, prior)
        out["groups"][group] = result
        figure_rows.extend(rows)
    if not any(g["n_images"] for g in out["groups"].values()):
        raise ValueError(
            f"{root}: no test image with GT depth in ({params.eval.min_depth}, "
            f"{params.eval.max_depth[scene]}) m for scene type {scene!r}"
        )
    write_json(metrics_path, out)
    files = [Path(metrics_path)]
    if figure_rows:
        title = f"{scene}: thermal input, GT and predicted depth ({params.eval.checkpoint})"
        files.append(save_qualitative_figure(figure_rows, figure_path, title))
    flat = {
        f"test.{group}.{k}": float(v)
        for group, res in out["groups"].items()
        if OURS in res
        for k, v in res[OURS].items()
    }
    flat.update(
        {
            f"test.{group}.{name}.{k}": float(v)
            for group, res in out["groups"].items()
            for name in DEPTH_BASELINES
            if name in res
            for k, v in res[name].items()
        }
    )
    _log(scene, "eval_depth", params, out, flat, files, train_run)
    return out


def _sequence_pose(
    model: Any,
    seq: ProcessedSequence,
    model_params: Params,
    snippet: int,
    batch_size: int,
    baseline_steps: dict[str, np.ndarray],
) -> tuple[dict[str, Any], TrajectoryPanel]:
    """Snippet ATE/RE (ours and the baselines') and full-trajectory errors of one sequence."""
    raws = seq.thermal_stack()
    relative = consecutive_relative_poses(model, raws, model_params, batch_size, progress=True)
    ours = snippet_summary(snippet_pairs(seq.poses, relative, snippet))
    baselines = {
        name: snippet_summary(
            snippet_pairs(seq.poses, constant_relative_poses(step, len(seq)), snippet)
        )
        for name, step in baseline_steps.items()
    }
    gt_xyz = poses_relative_to_first(seq.poses)[:, :, 3]
    pred_xyz = chain_relative_poses(relative)[:, :3, 3]
    aligned_scale, rmse_scale = align_trajectory(gt_xyz, pred_xyz, "scale")
    aligned_sim3, rmse_sim3 = align_trajectory(gt_xyz, pred_xyz, "sim3")
    result = {
        "label": POSE_LABELS.get(seq.name, seq.name),
        "n_frames": len(seq),
        # n_snippets, ate/re mean and (population, as upstream's errors.std(0)) std,
        # ate_nonneg_mean, negative_scale_fraction
        **ours,
        "baselines": baselines,
        "trajectory_rmse_scale": rmse_scale,
        "trajectory_rmse_sim3": rmse_sim3,
        "trajectory_length": float(np.sum(np.linalg.norm(np.diff(gt_xyz, axis=0), axis=1))),
    }
    panel = TrajectoryPanel(seq.name, gt_xyz, {"scale": aligned_scale, "sim3": aligned_sim3})
    return result, panel


def evaluate_pose(
    processed_root: str | Path,
    checkpoint_dir: str | Path,
    scene: str,
    params: Params,
    metrics_path: str | Path,
    figure_path: str | Path,
) -> dict[str, Any]:
    """Stage ``eval_pose@<scene>``: Table II metrics JSON and the trajectory figure.

    Returns the metrics dict written to ``metrics_path``::

        {"scene", "checkpoint", "epoch", "method", "snippet",
         "constant_velocity_step": {"matrix", "translation_norm", "rotation_angle",
                                    "train_sequences"},
         "sequences": {"<seq>": {"label", "n_frames", "n_snippets", "ate_mean", "ate_std",
                                 "re_mean", "re_std", "ate_nonneg_mean",
                                 "negative_scale_fraction",
                                 "baselines": {"static": {n_snippets, ate_mean, ..., re_mean,
                                                          ...},
                                               "constant_velocity": {...}},
                                 "trajectory_rmse_scale", "trajectory_rmse_sim3",
                                 "trajectory_length"}}}

    The constant-velocity step is the mean consecutive-frame GT motion of
    ``<processed_root>/train_<scene>.txt``'s sequences.
    """
    root = Path(processed_root)
    if scene not in POSE_SEQUENCES:
        raise ValueError(f"eval_pose: unknown scene type {scene!r}")
    tested = set(read_split(root, "test", scene))
    names = [n for n in POSE_SEQUENCES[scene] if n in tested]
    if not names:
        raise ValueError(
            f"{root}: none of Table II's {scene} sequences ({', '.join(POSE_SEQUENCES[scene])}) "
            f"is in test_{scene}.txt"
        )
    snippet = params.eval.pose_snippet
    device = resolve_device(params.eval.device)
    model, model_params, epoch, train_run = _load(
        checkpoint_dir, params.eval.pose_checkpoint, device
    )
    train_seqs = load_split(root, "train", scene)
    steps = pose_baseline_steps([s.poses for s in train_seqs])
    velocity = steps["constant_velocity"]
    out: dict[str, Any] = {
        "scene": scene,
        "checkpoint": params.eval.pose_checkpoint,
        "epoch": epoch,
        "method": method_info(model_params),
        "snippet": snippet,
        "constant_velocity_step": {  # (i+1)_T_i, the convention of the network's output
            "matrix": velocity.tolist(),
            "translation_norm": float(np.linalg.norm(velocity[:3, 3])),
            "rotation_angle": rotation_angle(velocity[:3, :3]),
            "train_sequences": [s.name for s in train_seqs],
        },
        "sequences": {},
    }
    panels = []
    for name in tqdm(names, desc=f"eval_pose {scene}", unit="seq"):
        seq = load_sequence(root, name)
        if len(seq) < snippet:
            raise ValueError(
                f"{seq.path}: {len(seq)} frames, fewer than one {snippet}-frame snippet"
            )
        result, panel = _sequence_pose(
            model, seq, model_params, snippet, params.eval.batch_size, steps
        )
        out["sequences"][name] = result
        panels.append(panel)
    write_json(metrics_path, out)
    title = f"{scene}: trajectories, GT vs. prediction aligned by scale / Sim(3)"
    figure = save_trajectory_figure(panels, figure_path, title)
    flat = {
        f"test.{name}.{k}": float(v)
        for name, res in out["sequences"].items()
        for k, v in flatten(res).items()
        if k != "label"
    }
    _log(scene, "eval_pose", params, out, flat, [Path(metrics_path), figure], train_run)
    return out


# --- report -----------------------------------------------------------------------------------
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
    for base in POSE_BASELINES:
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
    """One line per sequence: ours against the static camera (ATE and RE) and constant velocity
    (ATE, the issue's bar; RE shown)."""
    lines = []
    for s in seqs.values():
        base = s.get("baselines", {})
        parts = []
        for name, label, need_re in (
            ("static", "static", True),
            ("constant_velocity", "constant velocity", False),
        ):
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


def render_report(metrics_dir: str | Path) -> str:
    """Markdown of Tables I and II from ``<metrics_dir>/depth_*.json`` and ``pose_*.json``."""
    metrics_dir = Path(metrics_dir)
    depth = _read_metrics(metrics_dir, "depth")
    pose = _read_metrics(metrics_dir, "pose")
    if not depth and not pose:
        raise ValueError(f"{metrics_dir}: no depth_*.json or pose_*.json metrics files")
    lines = [
        "# Results",
        "",
        "Written by the `report` stage from `metrics/*.json`; do not edit by hand.",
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
        "translation). The fitted ATE scale may be negative, so a trajectory predicted backwards "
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
    lines += ["## Figures", ""] + [f"![{f}](figures/{f})" for f in figures]
    return "\n".join(lines) + "\n"


def write_report(metrics_dir: str | Path, out_path: str | Path) -> Path:
    """Stage ``report``: write :func:`render_report` to ``out_path`` atomically."""
    write_text(out_path, render_report(metrics_dir))
    return Path(out_path)
