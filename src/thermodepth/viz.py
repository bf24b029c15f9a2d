"""Figures: colorized depth (magma), the Fig.-7-style qualitative figure, trajectory plots.

matplotlib with the Agg backend (no display, PNG only); figures are written atomically.
Depth is shown as inverse depth (near = bright), the way the paper's Fig. 7 and the upstream
visualisations colour it, with GT and prediction of one frame on the same colour scale.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np
from matplotlib import colormaps

from thermodepth.fileio import atomic_path


def disparity_range(depth: np.ndarray, valid: np.ndarray | None = None) -> tuple[float, float]:
    """Robust display range ``(lo, hi)`` of ``1 / depth`` over ``valid`` pixels (1st–99th pct)."""
    depth = np.asarray(depth, dtype=np.float64)
    mask = depth > 0 if valid is None else (valid & (depth > 0))
    if not mask.any():
        return 0.0, 1.0
    disp = 1.0 / depth[mask]
    lo, hi = np.percentile(disp, [1.0, 99.0])
    if hi <= lo:
        hi = lo + 1e-6
    return float(lo), float(hi)


def colorize_depth(
    depth: np.ndarray, disp_range: tuple[float, float] | None = None, invalid_black: bool = True
) -> np.ndarray:
    """Depth ``[H, W]`` (metres, 0 = invalid) → uint8 RGB ``[H, W, 3]``, magma on inverse depth.

    Args:
        disp_range: ``(lo, hi)`` of ``1 / depth`` mapped to the ends of the colormap; default
            :func:`disparity_range` of ``depth`` itself.
        invalid_black: paint pixels with ``depth <= 0`` black (GT without a measurement).
    """
    depth = np.asarray(depth, dtype=np.float64)
    if depth.ndim != 2:
        raise ValueError(f"colorize_depth: expected [H, W], got shape {depth.shape}")
    lo, hi = disp_range if disp_range is not None else disparity_range(depth)
    valid = depth > 0
    disp = np.where(valid, 1.0 / np.where(valid, depth, 1.0), lo)
    norm = np.clip((disp - lo) / (hi - lo), 0.0, 1.0)
    rgb = (colormaps["magma"](norm)[..., :3] * 255.0 + 0.5).astype(np.uint8)
    if invalid_black:
        rgb[~valid] = 0
    return rgb


def gray_to_rgb(image: np.ndarray) -> np.ndarray:
    """uint8 ``[H, W]`` → uint8 RGB ``[H, W, 3]``."""
    image = np.asarray(image)
    if image.ndim != 2 or image.dtype != np.uint8:
        raise ValueError(f"gray_to_rgb: expected uint8 [H, W], got {image.dtype} {image.shape}")
    return np.repeat(image[:, :, None], 3, axis=2)


def show_panel_row(
    axes: Sequence[plt.Axes],
    panels: Sequence[np.ndarray],
    label: str,
    titles: Sequence[str] | None,
    *,
    title_size: float,
    label_size: float,
) -> None:
    """One row of an image grid: each RGB panel ``[H, W, 3]`` on its axis without ticks, column
    titles when given (the first row), the row label on the first axis."""
    column_titles: Sequence[str | None] = titles or [None] * len(panels)
    for ax, image, title in zip(axes, panels, column_titles, strict=True):
        ax.imshow(image)
        ax.set_xticks([])
        ax.set_yticks([])
        if title is not None:
            ax.set_title(title, fontsize=title_size)
    axes[0].set_ylabel(label, fontsize=label_size)


@dataclass(frozen=True)
class QualitativeRow:
    """One row of the qualitative figure: mapped input ``[H, W]`` uint8, GT and scaled prediction
    depth ``[H, W]`` (same size, metres; GT 0 = invalid)."""

    label: str
    mapped: np.ndarray
    gt: np.ndarray
    pred: np.ndarray


def save_qualitative_figure(rows: Sequence[QualitativeRow], path: str | Path, title: str) -> Path:
    """Fig.-7-style grid: thermal input (mapped), GT depth, predicted depth — one row per frame."""
    if not rows:
        raise ValueError("save_qualitative_figure: no rows")
    height, width = rows[0].gt.shape
    aspect = width / height
    fig, axes = plt.subplots(
        len(rows), 3, figsize=(3 * 2.6 * aspect, 2.6 * len(rows) + 0.6), squeeze=False
    )
    for r, row in enumerate(rows):
        if row.gt.shape != row.pred.shape or row.gt.shape != row.mapped.shape:
            raise ValueError(
                f"save_qualitative_figure: row {row.label!r}: mapped {row.mapped.shape}, "
                f"gt {row.gt.shape} and pred {row.pred.shape} must share one size"
            )
        rng = disparity_range(row.gt)
        panels = (
            gray_to_rgb(row.mapped),
            colorize_depth(row.gt, rng),
            colorize_depth(row.pred, rng, invalid_black=False),
        )
        titles = ("Thermal (mapped)", "GT depth", "Predicted depth") if r == 0 else None
        show_panel_row(axes[r], panels, row.label, titles, title_size=10, label_size=8)
    fig.suptitle(title, fontsize=11)
    fig.tight_layout(rect=(0.0, 0.0, 1.0, 0.97))  # room for the suptitle
    return save_figure(fig, path)


def side_by_side(mapped: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """Mapped input uint8 ``[H, W]`` beside colorized depth ``[H, W]`` → uint8 RGB ``[H, 2W, 3]``
    (the inference PNGs and video frames)."""
    if mapped.shape != depth.shape:
        raise ValueError(
            f"side_by_side: mapped {mapped.shape} and depth {depth.shape} differ in size"
        )
    return np.concatenate([gray_to_rgb(mapped), colorize_depth(depth, invalid_black=False)], 1)


def save_side_by_side(mapped: np.ndarray, depth: np.ndarray, path: str | Path) -> Path:
    """Inference output image: :func:`side_by_side` as a PNG (no axes)."""
    image = side_by_side(mapped, depth)
    path = Path(path)
    with atomic_path(path) as tmp:
        plt.imsave(tmp, image, format="png")
    return path


@dataclass(frozen=True)
class TrajectoryPanel:
    """One sequence of the trajectory figure: positions ``[N, 3]`` in the first camera's frame.

    ``gt`` None: no ground truth (``thermodepth infer --trajectory``); ``aligned`` then holds the
    predictions as they are, in the network's units.
    """

    name: str
    gt: np.ndarray | None
    aligned: dict[str, np.ndarray]


def save_trajectory_figure(panels: Sequence[TrajectoryPanel], path: str | Path, title: str) -> Path:
    """Top-down (x–z, the first camera's right/forward axes) GT vs. aligned predictions (or the
    predictions alone, panels without GT)."""
    if not panels:
        raise ValueError("save_trajectory_figure: no sequences")
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 4.4), squeeze=False)
    styles = {"scale": ("tab:orange", "--"), "sim3": ("tab:blue", "-")}
    for ax, panel in zip(axes[0], panels, strict=True):
        if panel.gt is None and not panel.aligned:
            raise ValueError(f"save_trajectory_figure: {panel.name}: neither GT nor a prediction")
        if panel.gt is not None:
            ax.plot(panel.gt[:, 0], panel.gt[:, 2], color="black", lw=2, label="GT")
        for name, positions in panel.aligned.items():
            color, ls = styles.get(
                name, ("tab:green", ":") if panel.gt is not None else ("C0", "-")
            )
            label = f"prediction, {name}-aligned" if panel.gt is not None else name
            ax.plot(positions[:, 0], positions[:, 2], color=color, ls=ls, lw=1.5, label=label)
        start = panel.gt if panel.gt is not None else next(iter(panel.aligned.values()))
        ax.plot(start[0, 0], start[0, 2], "ko", ms=4)
        ax.set_title(panel.name, fontsize=9)
        unit = "m" if panel.gt is not None else "network units"
        ax.set_xlabel(f"x ({unit})")
        ax.set_ylabel(f"z ({unit})")
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(title, fontsize=11)
    fig.tight_layout(rect=(0.0, 0.0, 1.0, 0.97))  # room for the suptitle
    return save_figure(fig, path)


def save_figure(fig: plt.Figure, path: str | Path, dpi: int = 100) -> Path:
    """Write ``fig`` as PNG atomically (no half-written plot for DVC) and close it."""
    path = Path(path)
    try:
        with atomic_path(path) as tmp:
            fig.savefig(tmp, format="png", dpi=dpi)
    finally:
        plt.close(fig)
    return path
