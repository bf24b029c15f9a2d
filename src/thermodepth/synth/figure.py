"""Overview figure of the synthetic source (docs/figures/synth_overview.png).

One row per scene type / condition: the raw frame at one fixed display range for the whole
sequence (what raw looks like: low contrast, consistent), per-frame min–max normalized views of
two frames around a hot object entering or leaving (the flicker the paper's Fig. 2 shows), a
heat map of the scene temperature clipped to a fixed °C window (Fig. 3 (b)), GT depth, and the
raw histogram (Fig. 3 (d): sparse, multi-modal).
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from thermodepth.params import SynthParams
from thermodepth.synth.render import SequenceData, render_sequence
from thermodepth.viz import save_figure

# Rows of the figure: (sequence, what it shows).
FIGURE_SEQUENCES: tuple[tuple[str, str], ...] = (
    ("indoor_robust_global", "indoor corridor, lamps on"),
    ("indoor_robust_varying", "indoor room, some lamps on"),
    ("indoor_aggresive_dark", "indoor dark, fast"),
    ("outdoor_robust_night1", "outdoor night"),
    ("outdoor_robust_day1", "outdoor day"),
)


def flicker_pair(frames: np.ndarray, gap: int) -> int:
    """Index ``t`` where per-frame min–max changes most between ``t`` and ``t + gap``
    (a hot object entering or leaving the view). ``frames``: ``[N, H, W]``, ``N > gap``."""
    lo = frames.reshape(len(frames), -1).min(axis=1).astype(np.float64)
    hi = frames.reshape(len(frames), -1).max(axis=1).astype(np.float64)
    span = hi - lo
    change = np.abs(np.log(span[gap:] / span[:-gap]))
    return int(np.argmax(change))


def per_frame_normalize(frame: np.ndarray) -> np.ndarray:
    """What a camera's normalized output does: per-frame min–max to [0, 1]."""
    f = frame.astype(np.float64)
    return (f - f.min()) / max(f.max() - f.min(), 1.0)


def _row(axes: np.ndarray, seq: SequenceData, label: str, gap: int) -> None:
    t = flicker_pair(seq.frames, gap)
    raw = seq.frames
    lo, hi = float(raw.min()), float(raw.max())
    axes[0].imshow(raw[t], cmap="gray", vmin=lo, vmax=hi)
    axes[0].set_ylabel(label, fontsize=9)
    axes[0].set_title(f"raw #{t + 1} (sequence range)", fontsize=8)
    for j, i in enumerate((t, t + gap)):
        axes[1 + j].imshow(per_frame_normalize(raw[i]), cmap="gray", vmin=0, vmax=1)
        axes[1 + j].set_title(f"per-frame min–max #{i + 1}", fontsize=8)
    celsius = seq.temperature[t] - 273.15
    amb = seq.ambient - 273.15
    im = axes[3].imshow(celsius, cmap="inferno", vmin=amb - 6, vmax=amb + 14)
    axes[3].set_title(f"heat map [{amb - 6:.0f}, {amb + 14:.0f}] °C", fontsize=8)
    plt.colorbar(im, ax=axes[3], fraction=0.035, pad=0.02)
    depth = np.ma.masked_equal(seq.depth[t], 0.0)
    cmap = plt.get_cmap("viridis_r").copy()
    cmap.set_bad("black")
    im = axes[4].imshow(depth, cmap=cmap)
    axes[4].set_title("GT depth (m), black = none", fontsize=8)
    plt.colorbar(im, ax=axes[4], fraction=0.035, pad=0.02)
    for ax in axes[:5]:
        ax.set_xticks([])
        ax.set_yticks([])
    axes[5].hist(raw[t].ravel(), bins=256, range=(lo, hi), color="k", log=True)
    axes[5].set_title("raw histogram (log count)", fontsize=8)
    axes[5].tick_params(labelsize=7)


def make_overview_figure(
    out_path: str | Path, params: SynthParams, num_frames: int = 40, gap: int = 5
) -> Path:
    """Render the figure's sequences (first ``num_frames`` frames) and save the PNG atomically."""
    if num_frames <= gap:
        raise ValueError(f"num_frames ({num_frames}) must exceed gap ({gap})")
    fig, axes = plt.subplots(len(FIGURE_SEQUENCES), 6, figsize=(21, 3.1 * len(FIGURE_SEQUENCES)))
    for row, (name, label) in zip(axes, FIGURE_SEQUENCES, strict=True):
        _row(row, render_sequence(name, params, num_frames), f"{name}\n({label})", gap)
    fig.suptitle(
        f"Synthetic raw thermal ({params.height}x{params.width}, 14-bit): raw stays consistent, "
        f"per-frame normalization flickers when hot objects enter/leave (frames {gap} apart)",
        fontsize=11,
    )
    fig.tight_layout()
    return save_figure(fig, out_path, dpi=90)
