"""Overview figure of the synthetic source (docs/figures/synth_overview.png).

One row per scene type / condition: the raw frame at one fixed display range for the whole
sequence (what raw looks like: low contrast, consistent), per-frame min–max normalized views of
two frames around a hot object entering or leaving (the flicker the paper's Fig. 2 shows), a
heat map of the scene temperature clipped to a fixed °C window (Fig. 3 (b)), GT depth, and the
raw histogram (Fig. 3 (d): sparse, multi-modal). With ``synth.layout: shared_space`` a last row
shows the plan of the dataset's indoor space and street with every sequence's path (train, val
and test sequences all move through the same space, as in ViViD).
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.lines import Line2D
from matplotlib.patches import Rectangle

from thermodepth.params import SynthParams
from thermodepth.synth.render import SequenceData, plan_sequence, render_sequence
from thermodepth.synth.scenes import FIRST_BOX_ID, Scene
from thermodepth.synth.sequences import default_sequence_names, parse_sequence
from thermodepth.vivid import TEST, TRAIN
from thermodepth.viz import save_figure

# Rows of the figure: (sequence, what it shows).
FIGURE_SEQUENCES: tuple[tuple[str, str], ...] = (
    ("indoor_robust_global", "indoor, lamps on (train)"),
    ("indoor_robust_varying", "indoor, some lamps on (test)"),
    ("indoor_aggresive_dark", "indoor dark, fast (test)"),
    ("outdoor_robust_day1", "outdoor day (train)"),
    ("outdoor_robust_night1", "outdoor night (test)"),
)
# Plan-view colours: paths by split, boxes by what they are.
_SPLIT_COLOURS = {"train": "tab:blue", "val": "tab:green", "test": "tab:red"}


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


def _split(name: str) -> str:
    scene = parse_sequence(name).scene
    return "train" if name in TRAIN[scene] else "test" if name in TEST[scene] else "val"


def _draw_plan(ax: plt.Axes, scene: Scene, swap: bool = False) -> None:
    """Plan-view rectangles of a scene's boxes that reach below 2 m (obstacles): walls and
    facades dark, hot objects orange, the rest grey; the floor is left out (and lamps, lintels,
    ceilings are above 2 m). ``swap``: z horizontal."""
    for m, label in enumerate(scene.labels[FIRST_BOX_ID:]):
        if label == "floor" or scene.box_max[m, 1] < -2.0:
            continue
        (x0, _, z0), (x1, _, z1) = scene.box_min[m], scene.box_max[m]
        if swap:
            x0, z0, x1, z1 = z0, x0, z1, x1
        hot = scene.halo_gain[FIRST_BOX_ID + m] == 0
        colour = "tab:orange" if hot else "0.15" if label in ("wall", "facade") else "0.6"
        ax.add_patch(Rectangle((x0, z0), x1 - x0, z1 - z0, fc=colour, ec="none", alpha=0.85))


def _plan_views(ax_in: plt.Axes, ax_out: plt.Axes, params: SynthParams) -> None:
    """Plan of the shared indoor space and street with the default sequences' whole paths."""
    scenes: dict[str, Scene] = {}
    for name in default_sequence_names(params.num_val_sequences):
        plan = plan_sequence(name, params)
        scene = plan.spec.scene
        if plan.spec.condition in ("global", "night"):
            scenes[scene] = plan.scene  # one lit / night scene to draw (same geometry for all)
        c = plan.poses[:, :, 3]
        colour = _SPLIT_COLOURS[_split(name)]
        if scene == "indoor":
            ax_in.plot(c[:, 0], c[:, 2], color=colour, lw=0.9)
            ax_in.plot(c[0, 0], c[0, 2], "o", color=colour, ms=3)
        else:
            ax_out.plot(c[:, 2], c[:, 0], color=colour, lw=2.0)
            ax_out.annotate(
                "",
                xy=(c[-1, 2], c[-1, 0]),
                xytext=(c[-10, 2], c[-10, 0]),
                arrowprops={"arrowstyle": "->", "color": colour},
            )
    indoor, street = scenes["indoor"], scenes["outdoor"]
    _draw_plan(ax_in, indoor)
    ax_in.set_xlim(indoor.box_min[:, 0].min() - 0.3, indoor.box_max[:, 0].max() + 0.3)
    ax_in.set_ylim(indoor.box_min[:, 2].min() - 0.3, indoor.box_max[:, 2].max() + 0.3)
    ax_in.set_aspect("equal")
    ax_in.set_title(
        "shared indoor space (plan): room, partition with two doorways, corridor\n"
        "every indoor sequence's path (dot = start); hot objects orange",
        fontsize=8,
    )
    _draw_plan(ax_out, street, swap=True)
    for side in (-1, 1):
        ax_out.axhline(side * street.road_half_width, color="0.75", lw=0.6)
        if street.crossing_z is not None:  # synth.street: crossing
            ax_out.axvline(street.crossing_z + side * street.road_half_width, color="0.75", lw=0.6)
    reach = 25 if street.crossing_z is None else 45  # the drives turn into the cross street
    ax_out.set_ylim(-reach, reach)
    ax_out.set_xlim(float(street.box_min[:, 2].min()), float(street.box_max[:, 2].max()))
    ax_out.set_title(
        "shared street (plan, stretched along z; night: hot objects orange): every outdoor "
        "sequence's drive (arrow = direction), day and night on the same street",
        fontsize=8,
    )
    handles = [Line2D([], [], color=c, lw=2, label=k) for k, c in _SPLIT_COLOURS.items()]
    ax_out.legend(handles=handles, fontsize=7, loc="upper right")
    for ax in (ax_in, ax_out):
        ax.set_xlabel("z (m)" if ax is ax_out else "x (m)", fontsize=8)
        ax.set_ylabel("x (m)" if ax is ax_out else "z (m)", fontsize=8)
        ax.tick_params(labelsize=7)


def make_overview_figure(
    out_path: str | Path, params: SynthParams, num_frames: int = 40, gap: int = 5
) -> Path:
    """Render the figure's sequences (first ``num_frames`` frames) and save the PNG atomically."""
    if num_frames <= gap:
        raise ValueError(f"num_frames ({num_frames}) must exceed gap ({gap})")
    rows = len(FIGURE_SEQUENCES)
    shared = params.layout == "shared_space"
    heights = [1.0] * rows + ([2.2] if shared else [])
    fig = plt.figure(figsize=(21, 3.1 * sum(heights)))
    grid = fig.add_gridspec(len(heights), 6, height_ratios=heights)
    for r, (name, label) in enumerate(FIGURE_SEQUENCES):
        axes = np.array([fig.add_subplot(grid[r, c]) for c in range(6)])
        _row(axes, render_sequence(name, params, num_frames), f"{name}\n({label})", gap)
    if shared:
        _plan_views(fig.add_subplot(grid[rows, :2]), fig.add_subplot(grid[rows, 2:]), params)
    fig.suptitle(
        f"Synthetic raw thermal ({params.height}x{params.width}, 14-bit, layout "
        f"{params.layout}): raw stays consistent, per-frame normalization flickers when hot "
        f"objects enter/leave (frames {gap} apart)",
        fontsize=11,
    )
    fig.tight_layout()
    return save_figure(fig, out_path, dpi=90)
