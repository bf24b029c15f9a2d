"""Training figures: loss / validation curves (``docs/figures/train_<scene>.png``) and the
per-epoch validation panel (raw input, mapped loss image, predicted depth, GT) logged to MLflow."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.ticker import MaxNLocator

from thermodepth.fileio import write_text
from thermodepth.training.validation import ValidationImage
from thermodepth.viz import (
    colorize_depth,
    disparity_range,
    gray_to_rgb,
    save_figure,
    show_panel_row,
)


def _raw_display(raw: np.ndarray) -> np.ndarray:
    """Raw counts stretched to uint8 for display only (1st–99th percentile)."""
    lo, hi = np.percentile(raw, [1.0, 99.0])
    scaled = np.clip((raw.astype(np.float64) - lo) / max(hi - lo, 1.0), 0.0, 1.0)
    return (scaled * 255.0 + 0.5).astype(np.uint8)


def save_validation_panel(
    images: Sequence[ValidationImage], preds: Sequence[np.ndarray], path: str | Path, title: str
) -> Path:
    """One row per frame: raw input, mapped loss image, predicted depth, GT depth."""
    if not images or len(images) != len(preds):
        raise ValueError("save_validation_panel: need one prediction per validation image")
    h, w = images[0].gt.shape
    fig, axes = plt.subplots(
        len(images), 4, figsize=(4 * 2.4 * w / h, 2.4 * len(images) + 0.5), squeeze=False
    )
    names = ("raw input", "mapped (loss)", "predicted depth", "GT depth")
    for r, (image, pred) in enumerate(zip(images, preds, strict=True)):
        rng = disparity_range(image.gt)
        panels = (
            gray_to_rgb(_raw_display(image.raw)),
            gray_to_rgb(image.mapped),
            colorize_depth(pred, rng, invalid_black=False),
            colorize_depth(image.gt, rng),
        )
        titles = names if r == 0 else None
        show_panel_row(axes[r], panels, image.label, titles, title_size=9, label_size=7)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return save_figure(fig, path)


# The baselines drawn beside the model in the curves (the same frames and snippets, per epoch
# record of training.validation): (record key, line style, legend label).
_BASELINES: dict[str, tuple[tuple[str, str, str], ...]] = {
    "abs_rel": (
        ("baseline_abs_rel", "k--", "constant depth"),
        ("layout_prior_abs_rel", "k:", "layout prior"),
    ),
    "ate": (
        ("static_ate", "k--", "static camera"),
        ("constant_velocity_ate", "k:", "constant velocity"),
    ),
}


def _baseline_line(
    ax: plt.Axes,
    ep: Sequence[int],
    epochs: Sequence[Mapping[str, float]],
    key: str,
    style: str,
    label: str,
) -> None:
    """A baseline's per-epoch values, when the records have them (older runs do not)."""
    if epochs and all(key in e for e in epochs):
        ax.plot(ep, [e[key] for e in epochs], style, label=label)


def save_training_curves(
    epochs: Sequence[Mapping[str, float]],
    step_loss: np.ndarray,
    path: str | Path,
    title: str,
    loss_label: str = "training loss (Eq. 3)",
) -> Path:
    """Three panels: per-iteration loss, validation AbsRel and ATE beside their baselines.

    Args:
        epochs: one record per epoch with ``epoch``, ``abs_rel``, ``ate`` and, when present, the
            baselines of :data:`_BASELINES` (constant depth, layout prior; static camera,
            constant velocity), each drawn as a black line.
        step_loss: ``[global_step]`` total training loss per iteration.
    """
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    steps = np.arange(1, len(step_loss) + 1)
    axes[0].plot(steps, step_loss, lw=0.6, alpha=0.5, label="iteration")
    if len(step_loss) >= 5:
        k = max(1, len(step_loss) // 20)
        smooth = np.convolve(step_loss, np.ones(k) / k, mode="valid")
        axes[0].plot(steps[k - 1 :], smooth, lw=1.5, label=f"mean of {k}")
    axes[0].set_xlabel("iteration")
    axes[0].set_ylabel(loss_label)
    axes[0].legend(fontsize=8)
    ep = [int(e["epoch"]) for e in epochs]
    axes[1].plot(ep, [e["abs_rel"] for e in epochs], "o-", label="model")
    for key, style, label in _BASELINES["abs_rel"]:
        _baseline_line(axes[1], ep, epochs, key, style, label)
    axes[1].set_xlabel("epoch")
    axes[1].set_ylabel("val AbsRel (median-scaled)")
    axes[1].legend(fontsize=8)
    axes[2].plot(ep, [e["ate"] for e in epochs], "o-", label="model")
    for key, style, label in _BASELINES["ate"]:
        _baseline_line(axes[2], ep, epochs, key, style, label)
    axes[2].set_xlabel("epoch")
    axes[2].set_ylabel("val ATE (5-frame)")
    axes[2].legend(fontsize=8)
    for ax in axes:
        ax.grid(alpha=0.3)
    for ax in axes[1:]:
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return save_figure(fig, path)


def write_training_curves_tsv(
    epochs: Sequence[Mapping[str, float]], seconds: Sequence[float], path: str | Path
) -> Path:
    """The per-epoch curves as data, for ``dvc plots`` (x: ``epoch``; dvc.yaml top-level plots).

    One row per epoch: the columns of the epoch records (``epoch``, losses, validation metrics,
    baselines; the first record's key order) and ``seconds``, the epoch's wall time (training
    and validation; machine-dependent, unlike every other column).

    Args:
        epochs: the epoch records of the run (``TrainState.epochs``).
        seconds: ``[len(epochs)]`` wall seconds per epoch (NaN where unknown).
    """
    if len(seconds) != len(epochs):
        raise ValueError(f"curves: {len(seconds)} epoch times for {len(epochs)} epochs")
    columns = list(epochs[0]) if epochs else ["epoch"]
    lines = ["\t".join([*columns, "seconds"])]
    for record, sec in zip(epochs, seconds, strict=True):
        values = [
            int(record[c]) if c == "epoch" else float(record.get(c, math.nan)) for c in columns
        ]
        lines.append("\t".join([*(repr(v) for v in values), f"{float(sec):.3f}"]))
    write_text(path, "\n".join(lines) + "\n")
    return Path(path)
