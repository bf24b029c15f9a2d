"""Mapping analysis on synthetic data: the paper's Fig. 3/5 story, and one number per method.

Body of the ``mapping_figure`` stage. Renders a few synthetic sequences in memory
(:func:`thermodepth.synth.render_sequence`, params ``synth``), forms the training groups of
``mapping`` (the extract stage's speed rule ``extract.min_speed``, then ``t ± interval``), maps
each group with every method of :data:`thermodepth.mapping.METHODS` and measures, over the valid
pixels of the target frame (GT depth > 0, visible and not occluded in the reference):

* ``warped change``: mean ``|M_t(p) − M_s(π(p))|`` between the target and each reference after
  the GT warp (GT depth, GT poses; the photometric error at the *correct* geometry), relative
  to the group's dynamic range ``max M − min M``; mean over the groups and the worst group.
  Temporal consistency: lower is better, but read it together with the entropy (an image with
  no contrast changes little).
* ``entropy``: Shannon entropy of the target's 8-bit histogram (bits; information; higher is
  better, 8 at most).
* ``near-ambient gradient``: RMS gradient magnitude of the mapped target (grey levels per
  pixel, central differences) over the pixels whose scene temperature lies within
  :data:`NEAR_AMBIENT_K` of the frame's median: the detail left to the bulk of the scene, which
  sits within a few kelvin of ambient (the paper's Sec. III). Higher is more information there.
* ``tail share``: the share of the target's grey-level range taken by its hottest and coldest
  :data:`TAIL_FRACTION` of pixels, ``1 − (q(1 − f) − q(f)) / (max − min)``: how far a few
  hot or cold objects stretch the range the rest of the scene has to share.

Writes the figure (one group shown in every mapping, plain and GT-warped differences) and the
table of those numbers (Markdown). docs/mapping.md explains how to read them.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import torch

from thermodepth.data.extract import select_frames
from thermodepth.fileio import write_json, write_text
from thermodepth.geometry import depth_consistency_warp, relative_pose
from thermodepth.mapcache import group_positions
from thermodepth.mapping import METHODS, apply_method, rearrange_group
from thermodepth.params import MappingParams, Params, SynthParams
from thermodepth.synth import parse_sequence, render_sequence
from thermodepth.viz import save_figure

# The sequences analysed: 3 indoor (lit, dark, fast local motion), 3 outdoor (night, day).
ANALYSED_SEQUENCES: tuple[str, ...] = (
    "indoor_robust_global",
    "indoor_robust_dark",
    "indoor_aggresive_local",
    "outdoor_robust_night1",
    "outdoor_robust_day1",
    "outdoor_robust_night2",
)
FIGURE_SCENE = "indoor"
NUM_GROUPS = 8  # groups measured per sequence (spread over the rendered frames)
# A tgt point counts as occluded in the ref view when its depth there disagrees with the ref's
# GT depth by more than this (Eq. (6)'s normalized difference).
OCCLUSION_DIFF = 0.02

# The near-ambient band (K, either side of the frame's median scene temperature) and the tail
# fraction (each side) of the two range measures above.
NEAR_AMBIENT_K = 3.0
TAIL_FRACTION = 0.01

# Per method and scene type: ``(warped change, entropy, near-ambient gradient, tail share)`` of
# each measured group.
Measures = tuple[float, float, float, float]
Results = dict[str, dict[str, list[Measures]]]


@dataclass
class GroupData:
    """One group of a rendered sequence: raw frames, GT depth, poses, K, and its name."""

    name: str
    frames: np.ndarray  # uint16 [L, H, W]
    depth: np.ndarray  # float32 [L, H, W]
    poses: np.ndarray  # float64 [L, 3, 4]
    K: np.ndarray  # float64 [3, 3]
    temperature: np.ndarray | None = None  # float32 [L, H, W] scene temperature (K)


@dataclass
class MappingAnalysis:
    """The measured numbers and the group the figure shows (None: no indoor group)."""

    results: Results = field(default_factory=dict)
    shown: GroupData | None = None
    shown_clip: float = 0.0


def make_groups(
    name: str, synth: SynthParams, mapping: MappingParams, min_speed: float, num_groups: int
) -> list[GroupData]:
    """Render ``name`` and cut ``num_groups`` training groups out of its kept frames.

    Raises:
        ValueError: the kept frames are too few for one group.
    """
    m = (mapping.sequence_length - 1) // 2
    n_raw = 2 * m * mapping.interval + num_groups
    seq = render_sequence(name, synth, num_frames=n_raw)
    kept = select_frames(seq.speeds, min_speed)
    rows = group_positions(len(kept), mapping.sequence_length, mapping.interval)
    if len(rows) == 0:
        raise ValueError(f"{name}: {len(kept)} kept frames are too few for one group")
    picks = rows[np.linspace(0, len(rows) - 1, min(num_groups, len(rows))).astype(int)]
    return [
        GroupData(
            name,
            seq.frames[kept[r]],
            seq.depth[kept[r]],
            seq.poses[kept[r]],
            seq.K,
            seq.temperature[kept[r]],
        )
        for r in picks
    ]


def _batch(array: np.ndarray) -> torch.Tensor:
    """float64 tensor ``[1, ...]`` of ``array``."""
    return torch.from_numpy(np.ascontiguousarray(array, dtype=np.float64))[None]


def warp_to_target(group: GroupData, mapped: np.ndarray, ref: int) -> tuple[np.ndarray, np.ndarray]:
    """Reference ``ref`` of ``mapped`` [L, H, W] warped onto the target with GT depth and poses.

    Returns the warped image float64 ``[H, W]`` and the valid mask bool ``[H, W]`` (GT depth in
    both views, inside the reference image, in front of it, not occluded).
    """
    tgt = len(group.frames) // 2
    ref_T_tgt = relative_pose(_batch(group.poses[tgt]), _batch(group.poses[ref]))
    warp = depth_consistency_warp(
        _batch(mapped[ref])[None], _batch(group.depth[tgt])[None], _batch(group.depth[ref])[None],
        ref_T_tgt, _batch(group.K),
    )  # fmt: skip
    assert warp.ref_depth_warped is not None  # a ref depth was given
    d_ref, d_tgt = warp.ref_depth_warped[0, 0].numpy(), warp.tgt_depth_in_ref[0, 0].numpy()
    consistent = np.abs(d_ref - d_tgt) <= OCCLUSION_DIFF * (d_ref + d_tgt)
    valid = (warp.valid[0, 0].numpy() > 0) & (group.depth[tgt] > 0) & (d_ref > 0) & consistent
    return warp.ref_img_warped[0, 0].numpy(), valid


def entropy_bits(image: np.ndarray) -> float:
    """Shannon entropy (bits) of a uint8 image's 256-level histogram."""
    p = np.bincount(image.ravel(), minlength=256) / image.size
    p = p[p > 0]
    return float(-(p * np.log2(p)).sum())


def near_ambient_gradient(
    image: np.ndarray, temperature: np.ndarray, band: float = NEAR_AMBIENT_K
) -> float:
    """RMS gradient magnitude (levels per pixel) of ``image [H, W]`` over the interior pixels
    whose ``temperature [H, W]`` is within ``band`` K of its median; NaN when there are none."""
    img = image.astype(np.float64)
    gx = 0.5 * (img[1:-1, 2:] - img[1:-1, :-2])
    gy = 0.5 * (img[2:, 1:-1] - img[:-2, 1:-1])
    t = temperature.astype(np.float64)
    near = np.abs(t - np.median(t))[1:-1, 1:-1] <= band
    if not near.any():
        return float("nan")
    return float(np.sqrt(np.mean((gx**2 + gy**2)[near])))


def tail_range_share(image: np.ndarray, tail: float = TAIL_FRACTION) -> float:
    """Share of ``image``'s value range outside its ``[tail, 1 − tail]`` quantiles; NaN for a
    constant image."""
    lo, hi = float(image.min()), float(image.max())
    if hi == lo:
        return float("nan")
    q_lo, q_hi = np.quantile(image.astype(np.float64), [tail, 1.0 - tail])
    return float(1.0 - (q_hi - q_lo) / (hi - lo))


def measure(group: GroupData, mapped: np.ndarray) -> Measures:
    """``(warped change, entropy, near-ambient gradient, tail share)`` of one mapped group
    ``[L, H, W]`` (see the module doc), all on the target frame.

    The warped change is NaN when no pixel has a valid GT warp or the group has no range; the
    near-ambient gradient is NaN without the group's temperature.
    """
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
    change = float("nan") if count == 0 or span == 0 else warped_sum / count / span
    near = (
        float("nan")
        if group.temperature is None
        else near_ambient_gradient(mapped[tgt], group.temperature[tgt])
    )
    return change, entropy_bits(mapped[tgt]), near, tail_range_share(mapped[tgt])


def analyse(
    params: Params,
    sequences: tuple[str, ...] = ANALYSED_SEQUENCES,
    num_groups: int = NUM_GROUPS,
) -> MappingAnalysis:
    """Measure every method on ``num_groups`` groups of each of ``sequences``.

    The figure's group: the :data:`FIGURE_SCENE` group where per-frame normalization changes
    most after the GT warp (the flicker of the paper's Fig. 2).
    """
    mapping = params.mapping
    out = MappingAnalysis(results={m: {} for m in METHODS})
    shown_change = -np.inf
    for name in sequences:
        scene = parse_sequence(name).scene
        clip = mapping.clip_for(scene)
        groups = make_groups(name, params.synth, mapping, params.extract.min_speed, num_groups)
        for group in groups:
            for method in METHODS:
                mapped = apply_method(group.frames, method, mapping.n_bins, clip, mapping.tile_grid)
                out.results[method].setdefault(scene, []).append(measure(group, mapped))
            change = out.results["per_frame"][scene][-1][0]
            if scene == FIGURE_SCENE and (out.shown is None or change > shown_change):
                out.shown, out.shown_clip, shown_change = group, clip, change
    return out


def summarize(results: Results) -> dict[str, dict[str, dict[str, float]]]:
    """Per method and scene type, over the measured groups: ``groups``, ``warped_change_mean``
    and ``warped_change_worst`` (fractions of the range), ``entropy_bits``,
    ``near_ambient_gradient`` (levels/px) and ``tail_share`` (fraction): the numbers of the
    table, as the stage's metrics file (``metrics/mapping_analysis.json``)."""
    out: dict[str, dict[str, dict[str, float]]] = {}
    for method, per_scene in results.items():
        for scene, values in per_scene.items():
            change, ent, near, tail = np.asarray(values, dtype=np.float64).T
            out.setdefault(method, {})[scene] = {
                "groups": len(values),
                "warped_change_mean": float(np.nanmean(change)),
                "warped_change_worst": float(np.nanmax(change)),
                "entropy_bits": float(np.mean(ent)),
                "near_ambient_gradient": float(np.nanmean(near)),
                "tail_share": float(np.nanmean(tail)),
            }
    return out


def results_table(results: Results) -> str:
    """Markdown table: per method and scene type, mean (and worst) over the groups."""
    lines = [
        "| method | scene | groups | warped change, mean (% of range) | worst group (%) "
        f"| entropy (bits) | near-ambient gradient (levels/px, ±{NEAR_AMBIENT_K:g} K) "
        f"| tail share of range (hottest + coldest {100 * TAIL_FRACTION:g} %, %) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for method, per_scene in summarize(results).items():
        for scene, m in per_scene.items():
            lines.append(
                f"| `{method}` | {scene} | {m['groups']} | {100 * m['warped_change_mean']:.2f} "
                f"| {100 * m['warped_change_worst']:.2f} | {m['entropy_bits']:.2f} "
                f"| {m['near_ambient_gradient']:.2f} | {100 * m['tail_share']:.1f} |"
            )
    return "\n".join(lines)


def save_analysis_figure(
    group: GroupData, mapping: MappingParams, clip: float, path: str | Path
) -> Path:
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
        frame = tgt if row == 1 else ref
        which = "target" if row == 1 else "reference"
        for col, method in ((3, "per_frame"), (4, "tctr_lde")):
            axes[row, col].imshow(maps[method][frame], cmap="gray", vmin=0, vmax=255)
            axes[row, col].set_title(f"{method}, {which} frame")
    for a in axes.ravel():
        if a not in (axes[0, 1], axes[0, 2]):
            a.set_xticks([])
            a.set_yticks([])
    fig.suptitle(
        f"Thermal mapping on synthetic {group.name} (group t−{mapping.interval}, t, "
        f"t+{mapping.interval}; s = t+{mapping.interval})"
    )
    fig.tight_layout()
    return save_figure(fig, path, dpi=72)


TABLE_HEADER = (
    "# Mapping analysis on synthetic data\n\n"
    "Written by the `mapping_figure` stage (`thermodepth.mapping_analysis`); do not edit by hand. "
    "How to read it: docs/mapping.md, section *Analysis on synthetic data*.\n\n"
)


def write_mapping_analysis(
    params: Params,
    figure_path: str | Path,
    table_path: str | Path,
    sequences: tuple[str, ...] = ANALYSED_SEQUENCES,
    num_groups: int = NUM_GROUPS,
    metrics_path: str | Path | None = None,
) -> MappingAnalysis:
    """Stage ``mapping_figure``: :func:`analyse`, then the figure, the Markdown table and (if
    ``metrics_path``) the :func:`summarize` numbers as JSON.

    Raises:
        ValueError: no sequence of :data:`FIGURE_SCENE` among ``sequences`` (nothing to show).
    """
    analysis = analyse(params, sequences, num_groups)
    if analysis.shown is None:
        raise ValueError(f"mapping analysis: no {FIGURE_SCENE} sequence to show in the figure")
    save_analysis_figure(analysis.shown, params.mapping, analysis.shown_clip, figure_path)
    write_text(table_path, TABLE_HEADER + results_table(analysis.results) + "\n")
    if metrics_path is not None:
        write_json(metrics_path, summarize(analysis.results))
    return analysis
