"""Mapping analysis on synthetic data: the paper's Fig. 3/5 story, and one number per method.

``python pipeline/mapping_figure.py [--figure PNG] [--doc MARKDOWN]``
(defaults ``docs/figures/mapping_analysis.png``, ``docs/mapping.md``)

Renders a few synthetic sequences in memory (``thermodepth.synth``, params ``synth``), forms the
training groups of ``mapping`` (the extract stage's speed rule, then ``t ± interval``), maps
each group with every method of ``thermodepth.mapping.METHODS`` and measures, over the valid
pixels of the target frame (GT depth > 0, visible and not occluded in the reference):

* ``warped change``: mean ``|M_t(p) − M_s(π(p))|`` between the target and each reference after
  the GT warp (GT depth, GT poses; the photometric error at the *correct* geometry), relative
  to the group's dynamic range ``max M − min M``; mean over the groups and the worst group.
  Temporal consistency: lower is better, but read it together with the entropy (an image with
  no contrast changes little).
* ``entropy``: Shannon entropy of the target's 8-bit histogram (bits; information; higher is
  better, 8 at most).

Writes the figure and replaces the block between the markers of ``--doc`` with the table.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import torch

from thermodepth.data.extract import select_frames
from thermodepth.fileio import write_text
from thermodepth.geometry import depth_consistency_warp, relative_pose
from thermodepth.mapcache import group_positions
from thermodepth.mapping import METHODS, apply_method, rearrange_group
from thermodepth.params import MappingParams, load_params
from thermodepth.stage import StageError, run_stage
from thermodepth.synth import render_sequence
from thermodepth.viz import save_figure

SEQUENCES = ("indoor_robust_global", "indoor_robust_dark", "indoor_aggresive_local",
             "outdoor_robust_night1", "outdoor_robust_day1", "outdoor_robust_night2")  # fmt: skip
FIGURE_SCENE = "indoor"
NUM_GROUPS = 8  # groups measured per sequence (spread over the rendered frames)
# A tgt point counts as occluded in the ref view when its depth there disagrees with the ref's
# GT depth by more than this (Eq. (6)'s normalized difference).
OCCLUSION_DIFF = 0.02
BEGIN, END = "<!-- mapping-figure:begin -->", "<!-- mapping-figure:end -->"


@dataclass
class GroupData:
    """One group of a rendered sequence: raw frames, GT depth, poses, K, and its name."""

    name: str
    frames: np.ndarray  # uint16 [L, H, W]
    depth: np.ndarray  # float32 [L, H, W]
    poses: np.ndarray  # float64 [L, 3, 4]
    K: np.ndarray  # float64 [3, 3]


def make_groups(name: str, mapping: MappingParams, min_speed: float) -> list[GroupData]:
    """Render ``name`` and cut :data:`NUM_GROUPS` training groups out of its kept frames."""
    params = load_params().synth
    m = (mapping.sequence_length - 1) // 2
    n_raw = 2 * m * mapping.interval + 8
    seq = render_sequence(name, params, num_frames=n_raw)
    kept = select_frames(seq.speeds, min_speed)
    rows = group_positions(len(kept), mapping.sequence_length, mapping.interval)
    if len(rows) == 0:
        raise StageError(f"{name}: {len(kept)} kept frames are too few for one group")
    picks = rows[np.linspace(0, len(rows) - 1, min(NUM_GROUPS, len(rows))).astype(int)]
    return [
        GroupData(name, seq.frames[kept[r]], seq.depth[kept[r]], seq.poses[kept[r]], seq.K)
        for r in picks
    ]


def warp_to_target(group: GroupData, mapped: np.ndarray, ref: int) -> tuple[np.ndarray, np.ndarray]:
    """Reference ``ref`` of ``mapped`` [L, H, W] warped onto the target with GT depth and poses.

    Returns the warped image float64 ``[H, W]`` and the valid mask bool ``[H, W]`` (GT depth in
    both views, inside the reference image, in front of it, not occluded).
    """
    tgt = len(group.frames) // 2
    as_t = lambda a: torch.from_numpy(np.ascontiguousarray(a, dtype=np.float64))[None]  # noqa: E731
    ref_T_tgt = relative_pose(as_t(group.poses[tgt]), as_t(group.poses[ref]))
    warp = depth_consistency_warp(
        as_t(mapped[ref])[None], as_t(group.depth[tgt])[None], as_t(group.depth[ref])[None],
        ref_T_tgt, as_t(group.K),
    )  # fmt: skip
    d_ref, d_tgt = warp.ref_depth_warped[0, 0].numpy(), warp.tgt_depth_in_ref[0, 0].numpy()
    consistent = np.abs(d_ref - d_tgt) <= OCCLUSION_DIFF * (d_ref + d_tgt)
    valid = (warp.valid[0, 0].numpy() > 0) & (group.depth[tgt] > 0) & (d_ref > 0) & consistent
    return warp.ref_img_warped[0, 0].numpy(), valid


def entropy_bits(image: np.ndarray) -> float:
    """Shannon entropy (bits) of a uint8 image's 256-level histogram."""
    p = np.bincount(image.ravel(), minlength=256) / image.size
    p = p[p > 0]
    return float(-(p * np.log2(p)).sum())


def measure(group: GroupData, mapped: np.ndarray) -> tuple[float, float]:
    """``(warped change, entropy)`` of one mapped group (see the module doc)."""
    tgt = len(group.frames) // 2
    span = float(mapped.max()) - float(mapped.min())
    target = mapped[tgt].astype(np.float64)
    warped_sum, count = 0.0, 0
    for ref in range(len(group.frames)):
        if ref == tgt:
            continue
        warped, valid = warp_to_target(group, mapped.astype(np.float64), ref)
        warped_sum += float(np.abs(target - warped)[valid].sum())
        count += int(valid.sum())
    if count == 0 or span == 0:
        return float("nan"), entropy_bits(mapped[tgt])
    return warped_sum / count / span, entropy_bits(mapped[tgt])


def _table(results: dict[str, dict[str, list[tuple[float, float]]]]) -> str:
    """Markdown table: per method and scene type, mean (and worst) over the groups."""
    lines = [
        "| method | scene | groups | warped change, mean (% of range) | worst group (%) "
        "| entropy (bits) |",
        "|---|---|---|---|---|---|",
    ]
    for method, per_scene in results.items():
        for scene, values in per_scene.items():
            change, ent = np.asarray(values).T
            lines.append(
                f"| `{method}` | {scene} | {len(values)} | {100 * np.nanmean(change):.2f} "
                f"| {100 * np.nanmax(change):.2f} | {np.mean(ent):.2f} |"
            )
    return "\n".join(lines)


def _figure(group: GroupData, mapping: MappingParams, clip: float, path: Path) -> None:
    """Raw, histograms before/after TCTR, TCTR, TCTR+LDE; plain and GT-warped differences."""
    tgt, ref = len(group.frames) // 2, len(group.frames) - 1
    raw = group.frames
    tctr = rearrange_group(raw, mapping.n_bins)
    maps = {m: apply_method(raw, m, mapping.n_bins, clip, mapping.tile_grid) for m in METHODS}
    fig, axes = plt.subplots(3, 5, figsize=(20, 10.5))
    ax = axes[0]
    ax[0].imshow(maps["raw"][tgt], cmap="gray", vmin=0, vmax=255)
    ax[0].set_title("(a) raw (group min–max)")
    edges = np.linspace(raw.min(), raw.max(), mapping.n_bins + 1)
    ax[1].hist(raw.ravel(), bins=256, color="0.3", log=True)
    ax[1].vlines(edges, 1, raw.size, colors="tab:red", linewidth=0.5)
    ax[1].set_title(f"(b) raw histogram of the group, {mapping.n_bins} TCTR bins")
    ax[1].set_xlabel("raw counts")
    ax[2].hist(tctr.ravel(), bins=256, range=(0, 1), color="0.3", log=True)
    ax[2].set_title("(c) histogram after TCTR")
    ax[3].imshow(tctr[tgt], cmap="gray", vmin=0, vmax=1)
    ax[3].set_title("(d) TCTR")
    ax[4].imshow(maps["tctr_lde"][tgt], cmap="gray", vmin=0, vmax=255)
    ax[4].set_title(f"(e) TCTR + LDE (CLAHE ε={clip:g})")
    for row, warped in ((1, False), (2, True)):
        for col, method in enumerate(("raw", "per_frame", "tctr_lde")):
            mapped = maps[method].astype(np.float64)
            span = max(mapped.max() - mapped.min(), 1.0)
            if warped:
                other, valid = warp_to_target(group, mapped, ref)
                diff = np.where(valid, np.abs(mapped[tgt] - other) / span, np.nan)
                title = f"|I_t − warp_GT(I_s)|, {method}"
            else:
                diff = np.abs(mapped[tgt] - mapped[ref]) / span
                title = f"|I_t − I_s| (no warp), {method}"
            cmap = plt.get_cmap("inferno").with_extremes(bad="0.6")  # gray: no valid GT warp
            im = axes[row, col].imshow(diff, cmap=cmap, vmin=0, vmax=0.25)
            axes[row, col].set_title(title)
        fig.colorbar(im, ax=axes[row, 2], fraction=0.046, label="fraction of dynamic range")
        axes[row, 3].imshow(maps["per_frame"][tgt if row == 1 else ref], cmap="gray", vmin=0,
                            vmax=255)  # fmt: skip
        axes[row, 3].set_title(f"per_frame, {'target' if row == 1 else 'reference'} frame")
        axes[row, 4].imshow(maps["tctr_lde"][tgt if row == 1 else ref], cmap="gray", vmin=0,
                            vmax=255)  # fmt: skip
        axes[row, 4].set_title(f"tctr_lde, {'target' if row == 1 else 'reference'} frame")
    for a in axes.ravel():
        if a not in (axes[0, 1], axes[0, 2]):
            a.set_xticks([])
            a.set_yticks([])
    fig.suptitle(f"Thermal mapping on synthetic {group.name} (group t−{mapping.interval}, t, "
                 f"t+{mapping.interval}; s = t+{mapping.interval})")  # fmt: skip
    fig.tight_layout()
    save_figure(fig, path, dpi=72)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--figure", type=Path, default=Path("docs/figures/mapping_analysis.png"))
    parser.add_argument("--doc", type=Path, default=Path("docs/mapping.md"))
    parser.add_argument("--params", type=Path, default=Path("params.yaml"))
    args = parser.parse_args()
    torch.set_num_threads(1)
    params = load_params(args.params)
    mapping = params.mapping
    results: dict[str, dict[str, list[tuple[float, float]]]] = {m: {} for m in METHODS}
    shown: tuple[float, GroupData, float] | None = None
    for name in SEQUENCES:
        scene = name.split("_")[0]
        clip = mapping.clip_for(scene)
        groups = make_groups(name, mapping, params.extract.min_speed)
        for group in groups:
            for method in METHODS:
                mapped = apply_method(group.frames, method, mapping.n_bins, clip, mapping.tile_grid)
                results[method].setdefault(scene, []).append(measure(group, mapped))
            # Figure: the indoor group where per-frame normalization flickers most (Fig. 2).
            change = results["per_frame"][scene][-1][0]
            if scene == FIGURE_SCENE and (shown is None or change > shown[0]):
                shown = (change, group, clip)
        print(f"{name}: {len(groups)} groups")
    if shown is not None:
        _figure(shown[1], mapping, shown[2], args.figure)
    table = _table(results)
    print(table)
    if args.doc.is_file():
        text = args.doc.read_text()
        if BEGIN in text and END in text:
            head, rest = text.split(BEGIN, 1)
            _, tail = rest.split(END, 1)
            write_text(args.doc, f"{head}{BEGIN}\n{table}\n{END}{tail}")
            print(f"{args.doc}: table updated")


if __name__ == "__main__":
    run_stage(main)
