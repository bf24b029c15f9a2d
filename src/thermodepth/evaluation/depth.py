"""Body of the ``eval_depth`` stage (the paper's Table I).

For each test group of a scene type (``indoor_lit``, ``indoor_dark``, ``outdoor_night``;
:data:`thermodepth.vivid.TEST_GROUPS`) predict depth from the raw frames, compute
:func:`thermodepth.metrics.depth_errors` per image (median scaling, caps 10 m / 80 m), average
over images; plus the same for two image-free baselines scored on the same images through the
same function: a constant depth (after median scaling it predicts the image's median GT depth
everywhere) and the layout prior (the per-row median of the *training* split's GT depth,
:func:`thermodepth.metrics.layout_prior` — an image-free per-row median beat our first trained
models, so beating the constant alone proves little); and the Fig.-7-style qualitative figure.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from thermodepth import tracking
from thermodepth.data.layout import read_split
from thermodepth.data.processed import ProcessedSequence, load_sequence, load_split
from thermodepth.evaluation.common import load_evaluated, method_info, run_params
from thermodepth.fileio import write_json
from thermodepth.mapping import apply_method
from thermodepth.metric_keys import CONSTANT, DEPTH_BASELINES, LAYOUT, OURS
from thermodepth.metrics import (
    NoValidPixelsError,
    depth_errors,
    layout_prior,
    mean_depth_errors,
    resize_depth,
)
from thermodepth.params import Params
from thermodepth.predict import predict_depth, resolve_device
from thermodepth.vivid import GROUP_LABELS, depth_groups
from thermodepth.viz import QualitativeRow, save_qualitative_figure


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
    # Test sequences without GT depth (extract.format folder, vividpp) are skipped, saying so;
    # with none left the stage writes why and no numbers (and needs no checkpoint).
    listed = {g: _group_sequences(root, g) for g in groups}
    without_gt = sorted({s.name for seqs in listed.values() for s in seqs if not s.has_depth()})
    group_seqs = {g: [s for s in seqs if s.has_depth()] for g, seqs in listed.items()}
    if without_gt:
        print(f"eval_depth {scene}: no GT depth, skipped: {', '.join(without_gt)}")
    if not any(group_seqs.values()):
        skipped = f"no test sequence with GT depth in {', '.join(f'test_{g}' for g in groups)}"
        print(f"eval_depth {scene}: depth evaluation skipped ({skipped})")
        out_skip: dict[str, Any] = {
            "scene": scene,
            "skipped": skipped,
            "without_gt": without_gt,
            "groups": {},
        }
        write_json(metrics_path, out_skip)
        return out_skip
    device = resolve_device(params.eval.device)
    model, model_params, epoch, evaluated = load_evaluated(
        checkpoint_dir, params.eval.checkpoint, device
    )
    train_seqs = load_split(root, "train", scene)
    if not all(s.has_depth() for s in train_seqs):
        lacking = next(s for s in train_seqs if not s.has_depth())
        raise ValueError(
            f"{lacking.path}: training sequence without GT depth; the layout prior baseline "
            "needs the GT of every training sequence"
        )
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
    if without_gt:
        out["without_gt"] = without_gt
    figure_rows: list[QualitativeRow] = []
    for group in groups:
        sequences = group_seqs[group]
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
    tracking.log_eval_run(
        scene, "eval_depth", run_params(params, out), flat, files,
        evaluated.name, evaluated.sha256, evaluated.stored_run_id,
    )  # fmt: skip
    return out
