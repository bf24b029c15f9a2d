"""Ablation grids (the paper's Table III on the synthetic benchmark): the grid, its results and
the report.

A grid file (``ablations/table3.yaml``, :class:`Grid`) names rows, each a params overlay (e.g.
``mapping.method: raw``), the seeds and the scenes. ``tools/ablation.py GRID`` trains and
evaluates every (row, seed, scene) cell with the pipeline's own stage scripts
(:func:`thermodepth.runs.plan`, :func:`thermodepth.runs.run_grid`) into::

    runs/<grid>/<row>/mapped/<scene>/             mapping cache of a row that changes ``mapping``
    runs/<grid>/<row>/params.yaml                 (that row's params, for the map stage)
    runs/<grid>/<row>/seed<k>/params.yaml         the cell's merged params (train.seed = k)
    runs/<grid>/<row>/seed<k>/checkpoints/<scene>
    runs/<grid>/<row>/seed<k>/metrics/{train,depth[,pose]}_<scene>.json
    runs/<grid>/<row>/seed<k>/logs/

then collects the cells' depth metrics (:func:`gather`) into ``ablations/<grid>.runs.json`` (small,
committed). The ``ablation_report`` stage (``pipeline/ablation_report.py``,
:func:`write_ablation_report`) renders that file: Table III's layout per test group (mean ±
sample std over the seeds, the ``layout_prior`` and ``constant_depth`` baselines, the paper's
own numbers for reference), a figure (AbsRel per row with the seed spread) and the verdict on
the paper's claims, each with its margin against the seed spread, beside the Sec. III numbers of
the ``mapping_figure`` stage (``metrics/mapping_analysis.json``).
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from thermodepth.config import ParamsError, from_mapping, load_yaml_file
from thermodepth.fileio import write_json, write_text
from thermodepth.metric_keys import CONSTANT, LAYOUT, OURS
from thermodepth.stage import StageError
from thermodepth.vivid import GROUP_LABELS, depth_groups

# The paper's Table III (ablation on the real ViViD outdoor test set, 200 epochs at 256×320):
# abs_rel, sq_rel, rmse, rmse_log, a1, a2, a3 of Base (raw values in the loss), + TCTR, + LDE
# (= N_bin 30) and N_bin 20 / 40. Printed beside the rows that name them (``Row.paper``).
PAPER_ABLATION: dict[str, tuple[float, ...]] = {
    "base": (0.931, 21.281, 16.025, 0.759, 0.253, 0.489, 0.643),
    "tctr": (0.111, 0.713, 4.168, 0.153, 0.885, 0.980, 0.994),
    "tctr_lde": (0.109, 0.703, 4.132, 0.150, 0.887, 0.980, 0.994),
    "n_bins_20": (0.117, 0.901, 4.363, 0.159, 0.872, 0.976, 0.992),
    "n_bins_40": (0.112, 0.811, 4.228, 0.155, 0.884, 0.979, 0.993),
}
DATA_SECTIONS = ("synth", "extract")  # params sections that change the processed data itself
# What a cell's training budget is, from its params.yaml: (section, key) pairs, printed by the
# report so that the committed tables say what they were trained with
BUDGET_KEYS: tuple[tuple[str, str], ...] = (
    ("train", "epochs"),
    ("train", "epoch_size"),
    ("train", "batch_size"),
    ("train", "height"),
    ("train", "width"),
    ("model", "input_normalization"),
)
# Table III's columns: (metrics key, header), in the order of PAPER_ABLATION's values
TABLE_COLUMNS: tuple[tuple[str, str], ...] = (
    ("abs_rel", "AbsRel"),
    ("sq_rel", "SqRel"),
    ("rmse", "RMS"),
    ("rmse_log", "RMSlog"),
    ("a1", "δ<1.25"),
)
BASELINE_ROWS = {LAYOUT: "Layout prior (train GT row median)", CONSTANT: "Constant depth"}
# relative disagreement above which two cells' baselines count as computed on other frames
_BASELINE_RTOL = 1e-6


@dataclass(frozen=True)
class Row:
    """One row of the grid: ``name`` (folder name), ``label`` (table text), ``overlay`` (params
    overlay on params.yaml; ``{}`` is the default) and ``paper`` (key of
    :data:`PAPER_ABLATION` printed beside it, or ``""``)."""

    name: str
    label: str
    overlay: dict[str, Any]
    paper: str

    def __post_init__(self) -> None:
        if not self.name.replace("_", "").isalnum():
            raise ValueError(f"row name {self.name!r}: letters, digits and _ only")
        if self.paper and self.paper not in PAPER_ABLATION:
            raise ValueError(f"row {self.name}: paper {self.paper!r} not in {list(PAPER_ABLATION)}")
        _check_overlay(self.overlay, f"row {self.name}")


def _check_overlay(overlay: dict[str, Any], owner: str) -> None:
    """Refuse an overlay that changes the processed data or the seed (the grid's ``seeds``)."""
    touched = sorted(set(overlay) & set(DATA_SECTIONS))
    if touched:
        raise ValueError(
            f"{owner}: changes {', '.join(touched)} (the data itself); a grid runs "
            "on the workspace's processed data"
        )
    if "seed" in overlay.get("train", {}):
        raise ValueError(f"{owner}: train.seed is the grid's `seeds`, not an overlay's")


@dataclass(frozen=True)
class Grid:
    """An ablation grid file (``ablations/*.yaml``); every key is required, unknown keys fail."""

    name: str
    scenes: list[Literal["indoor", "outdoor"]]
    seeds: list[int]
    steps: list[Literal["depth", "pose"]]  # evaluations after training
    overlay: dict[str, Any]  # on params.yaml under every row's own (e.g. a pinned budget)
    rows: list[Row]
    claims: list[Claim]  # checked by the verdict

    def __post_init__(self) -> None:
        _check_overlay(self.overlay, f"grid {self.name}")
        if not self.name.replace("_", "").replace("-", "").isalnum():
            raise ValueError(f"name {self.name!r}: letters, digits, - and _ only")
        if not self.rows or not self.seeds or not self.scenes:
            raise ValueError("rows, seeds and scenes must not be empty")
        for what, items in (
            ("row name", [r.name for r in self.rows]),
            ("seed", self.seeds),
            ("scene", self.scenes),
        ):
            if len(set(items)) != len(items):
                raise ValueError(f"a {what} is listed twice: {items}")
        if "depth" not in self.steps:
            raise ValueError("steps must include depth (the report reads depth metrics)")
        names = {r.name for r in self.rows}
        for claim in self.claims:
            missing = [r for r in (claim.better, claim.worse) if r not in names]
            if missing:
                raise ValueError(f"claim {claim.text!r}: no row {missing[0]}")


@dataclass(frozen=True)
class Claim:
    """A claim of the paper to check: row ``better`` has a lower AbsRel than row ``worse``."""

    text: str
    better: str
    worse: str


def seed_dir(out: Path, row: str, seed: int) -> Path:
    """A cell's folder (both scenes): ``<out>/<row>/seed<seed>``."""
    return out / row / f"seed{seed}"


def load_grid(path: str | Path) -> Grid:
    """Read and validate a grid file (unknown, missing or mistyped keys raise ParamsError)."""
    data = load_yaml_file(path, "ablation grid")
    return from_mapping(Grid, data, source=str(path), prefix="")


# ----------------------------------------------------------------------------------- gathering


@dataclass
class Gathered:
    """Depth metrics of a grid's runs: ``cells[row][group]`` = one metrics dict per seed found
    (in seed order, the seeds in ``seeds[row][group]``), ``baselines[group][name]`` the
    baselines (identical in every cell); ``val[row][scene]`` the best validation AbsRel of each
    of those cells' training (``{"seeds": [...], "abs_rel": [...]}``, what ``best_depth.pt`` was
    chosen on) and ``val_baselines[scene]`` the validation baselines' AbsRel; ``budget[row]``
    the training budget of the row's cells (:data:`BUDGET_KEYS` of their ``params.yaml``,
    ``"section.key"`` → value). Stored as ``ablations/<grid>.runs.json``."""

    grid: str
    cells: dict[str, dict[str, list[dict[str, float]]]]
    seeds: dict[str, dict[str, list[int]]]
    baselines: dict[str, dict[str, dict[str, float]]]
    val: dict[str, dict[str, dict[str, list[float]]]]
    val_baselines: dict[str, dict[str, float]]
    budget: dict[str, dict[str, Any]]


def cell_budget(params_path: Path) -> dict[str, Any]:
    """The :data:`BUDGET_KEYS` of a cell's merged ``params.yaml`` (``"train.epochs"`` → 5, ...).

    Raises StageError naming the file when it is missing or lacks one of the keys."""
    try:
        data = load_yaml_file(params_path, "cell params file")
        return {f"{sec}.{key}": data[sec][key] for sec, key in BUDGET_KEYS}
    except ParamsError as err:
        raise StageError(str(err)) from None
    except (KeyError, TypeError) as err:
        raise StageError(f"{params_path}: not a cell's params file (no {err})") from None


def gather(grid: Grid, out: Path) -> Gathered:
    """Read ``<out>/<row>/seed<k>/metrics/depth_<scene>.json`` of every cell that has one (and
    its ``train_<scene>.json``, for the validation AbsRel).

    Raises StageError when an existing file is not a depth / training metrics file, or when two
    cells' baselines differ (their test frames were not the same).
    """
    cells: dict[str, dict[str, list[dict[str, float]]]] = {}
    seeds: dict[str, dict[str, list[int]]] = {}
    baselines: dict[str, dict[str, dict[str, float]]] = {}
    val: dict[str, dict[str, dict[str, list[float]]]] = {}
    val_baselines: dict[str, dict[str, float]] = {}
    budget: dict[str, dict[str, Any]] = {}
    first: dict[str, Path] = {}
    for row in grid.rows:
        cells[row.name], seeds[row.name], val[row.name] = {}, {}, {}
        for seed in grid.seeds:
            for scene in grid.scenes:
                path = seed_dir(out, row.name, seed) / "metrics" / f"depth_{scene}.json"
                if not path.is_file():
                    continue
                try:
                    groups = json.loads(path.read_text())["groups"]
                    found = {g: groups[g] for g in depth_groups(scene)}
                except (ValueError, KeyError, TypeError) as err:
                    raise StageError(f"{path}: not a depth metrics file ({err!r})") from None
                train = path.with_name(f"train_{scene}.json")
                try:
                    trained = json.loads(train.read_text())
                    best = float(trained["best"]["abs_rel"])
                    val_baselines.setdefault(scene, {
                        LAYOUT: float(trained["layout_prior"]["abs_rel"]),
                        CONSTANT: float(trained["constant_baseline"]["abs_rel"]),
                    })  # fmt: skip
                except (OSError, ValueError, KeyError, TypeError) as err:
                    raise StageError(f"{train}: not a training metrics file ({err!r})") from None
                params_path = seed_dir(out, row.name, seed) / "params.yaml"
                cell = cell_budget(params_path)
                if budget.setdefault(row.name, cell) != cell:
                    raise StageError(
                        f"{params_path}: its budget {cell} differs from the other cells of row "
                        f"{row.name} ({budget[row.name]}); rerun that row"
                    )
                entry_val = val[row.name].setdefault(scene, {"seeds": [], "abs_rel": []})
                entry_val["seeds"].append(seed)
                entry_val["abs_rel"].append(best)
                for group, entry in found.items():
                    cells[row.name].setdefault(group, []).append(entry[OURS])
                    seeds[row.name].setdefault(group, []).append(seed)
                    base = {b: entry[b] for b in BASELINE_ROWS}
                    if group not in baselines:
                        baselines[group], first[group] = base, path
                    elif not _same_baselines(baselines[group], base):
                        raise StageError(
                            f"{path}: its {group} baselines differ from {first[group]}'s: the "
                            "cells were not evaluated on the same frames"
                        )
    return Gathered(grid.name, cells, seeds, baselines, val, val_baselines, budget)


def write_gathered(path: str | Path, gathered: Gathered) -> None:
    write_json(path, asdict(gathered))


def read_gathered(path: str | Path, grid: Grid) -> Gathered:
    """Read a gathered file of ``grid``; raise StageError naming the file when it is not one, or
    when it is another grid's or holds a row the grid no longer has (stale: rerun the grid)."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
        gathered = Gathered(**data)
        rows = set(gathered.cells)
    except FileNotFoundError:
        raise StageError(f"{path}: missing; run `python tools/ablation.py` on the grid") from None
    except (ValueError, TypeError, AttributeError) as err:
        raise StageError(f"{path}: not a gathered ablation file ({err})") from None
    if gathered.grid != grid.name:
        raise StageError(f"{path}: results of grid {gathered.grid!r}, not {grid.name!r}")
    stale = sorted(rows - {r.name for r in grid.rows})
    if stale:
        raise StageError(
            f"{path}: row {stale[0]} is not in grid {grid.name}; rerun tools/ablation.py"
        )
    for row in grid.rows:  # a row added to the grid but not run yet shows as missing
        gathered.cells.setdefault(row.name, {})
        gathered.seeds.setdefault(row.name, {})
        gathered.val.setdefault(row.name, {})
        gathered.budget.setdefault(row.name, {})
    return gathered


def _same_baselines(
    a: Mapping[str, Mapping[str, float]], b: Mapping[str, Mapping[str, float]]
) -> bool:
    return all(
        math.isclose(a[name]["abs_rel"], b[name]["abs_rel"], rel_tol=_BASELINE_RTOL)
        for name in BASELINE_ROWS
    )


def mean_std(values: Sequence[float]) -> tuple[float, float]:
    """Mean and sample standard deviation (ddof 1; NaN for fewer than two values).

    >>> mean_std([1.0, 2.0, 3.0])
    (2.0, 1.0)
    """
    arr = np.asarray(values, dtype=float)
    std = float(arr.std(ddof=1)) if arr.size > 1 else float("nan")
    return float(arr.mean()), std


def _cell_text(values: Sequence[float]) -> str:
    mean, std = mean_std(values)
    return f"{mean:.3f}" if math.isnan(std) else f"{mean:.3f} ± {std:.3f}"


@dataclass(frozen=True)
class Verdict:
    """A claim measured on one group: the AbsRel means, the larger seed std and the outcome."""

    claim: Claim
    group: str
    better_mean: float
    worse_mean: float
    spread: float  # the larger of the two rows' sample std
    outcome: Literal["holds", "within the seed spread", "reversed", "too few seeds"]


def judge(claim: Claim, group: str, gathered: Gathered) -> Verdict | None:
    """Whether ``claim.better``'s mean AbsRel is below ``claim.worse``'s by more than the larger
    seed std (holds), by less in either direction (within the spread), or above by more (reversed).
    None when a row has no run on ``group``."""
    a = [m["abs_rel"] for m in gathered.cells[claim.better].get(group, [])]
    b = [m["abs_rel"] for m in gathered.cells[claim.worse].get(group, [])]
    if not a or not b:
        return None
    (ma, sa), (mb, sb) = mean_std(a), mean_std(b)
    spread = max(sa, sb)
    if math.isnan(spread):
        outcome: Any = "too few seeds"
    elif mb - ma > spread:
        outcome = "holds"
    elif ma - mb > spread:
        outcome = "reversed"
    else:
        outcome = "within the seed spread"
    return Verdict(claim, group, ma, mb, spread, outcome)


def render_ablation_report(
    grid: Grid, gathered: Gathered, source: str, figure: str | None = None
) -> str:
    """Markdown: one Table III per test group, the AbsRel summary, the verdicts."""
    headers = " | ".join(h for _, h in TABLE_COLUMNS)
    rule = "|".join(["---"] * (len(TABLE_COLUMNS) + 2))
    lines = [f"# Ablation `{grid.name}` (Table III layout)", "", source, ""]
    n_runs = sum(len(v) for g in gathered.cells.values() for v in g.values())
    lines += [
        f"Test split, `best_depth.pt` of each run, Eigen metrics with per-image median scaling. "
        f"Cells: mean ± sample std over the seeds found (seeds {grid.seeds}; {n_runs} "
        "group results). The paper's rows are its own Table III (real ViViD outdoor test set, "
        "200 epochs at 256×320): for reference, not comparable.",
        "",
        *_budget_lines(grid, gathered),
    ]
    groups = [g for s in grid.scenes for g in depth_groups(s)]
    for group in groups:
        lines += [f"## {GROUP_LABELS[group]} (`{group}`)", ""]
        lines += [f"| Row | seeds | {headers} |", f"|{rule}|"]
        for row in grid.rows:
            runs = gathered.cells[row.name].get(group, [])
            if not runs:
                lines.append(f"| {row.label} | – |" + " – |" * len(TABLE_COLUMNS))
                continue
            seeds = ", ".join(str(s) for s in gathered.seeds[row.name][group])
            cells = " | ".join(_cell_text([m[k] for m in runs]) for k, _ in TABLE_COLUMNS)
            lines.append(f"| {row.label} | {seeds} | {cells} |")
        for name, label in BASELINE_ROWS.items():
            base = gathered.baselines.get(group, {}).get(name)
            if base is not None:
                cells = " | ".join(f"{base[k]:.3f}" for k, _ in TABLE_COLUMNS)
                lines.append(f"| {label} | – | {cells} |")
        if group == "outdoor_night":
            for row in grid.rows:
                if row.paper:
                    vals = PAPER_ABLATION[row.paper]
                    cells = " | ".join(f"{v:.3f}" for v in vals[: len(TABLE_COLUMNS)])
                    lines.append(f"| *Paper (real ViViD): {row.label}* | – | {cells} |")
        lines.append("")
    lines += [
        "## Validation AbsRel (best epoch: what each `best_depth.pt` was chosen on)",
        "",
        "| Row | " + " | ".join(grid.scenes) + " |",
        "|" + "|".join(["---"] * (len(grid.scenes) + 1)) + "|",
    ]
    for row in grid.rows:
        entries = [gathered.val[row.name].get(scene) for scene in grid.scenes]
        texts = [_cell_text(e["abs_rel"]) if e else "–" for e in entries]
        lines.append(f"| {row.label} | " + " | ".join(texts) + " |")
    for name, label in BASELINE_ROWS.items():
        texts = [
            f"{gathered.val_baselines[s][name]:.3f}" if s in gathered.val_baselines else "–"
            for s in grid.scenes
        ]
        lines.append(f"| {label} | " + " | ".join(texts) + " |")
    lines.append("")
    if figure:
        lines += [f"![AbsRel per row]({figure})", ""]
    lines += ["## Verdict on the paper's claims", ""]
    lines += [
        "A claim holds on a group when the better row's mean AbsRel is below the other's by "
        'more than the larger of the two seed std; "within the seed spread" otherwise, '
        '"reversed" when it is above by more.',
        "",
        "| Claim | Group | AbsRel (claimed better) | AbsRel (claimed worse) | margin | larger std "
        "| outcome |",
        "|---|---|---|---|---|---|---|",
    ]
    for claim in grid.claims:
        for group in groups:
            v = judge(claim, group, gathered)
            if v is None:
                continue
            lines.append(
                f"| {claim.text} | {GROUP_LABELS[group]} | {v.better_mean:.4f} "
                f"({claim.better}) | {v.worse_mean:.4f} ({claim.worse}) | "
                f"{v.worse_mean - v.better_mean:+.4f} | {v.spread:.4f} | **{v.outcome}** |"
            )
    return "\n".join(lines) + "\n"


def _budget_text(budget: Mapping[str, Any]) -> str:
    epochs, size = budget["train.epochs"], budget["train.epoch_size"]
    iterations = f"{epochs * size} iterations" if size else "full passes"
    return (
        f"{epochs} epochs × {size} ({iterations}), batch {budget['train.batch_size']}, "
        f"{budget['train.height']}×{budget['train.width']}, input "
        f"`{budget['model.input_normalization']}`"
    )


def _budget_lines(grid: Grid, gathered: Gathered) -> list[str]:
    """The training budget the cells ran with (one line if every row shares it)."""
    found = {r.name: gathered.budget[r.name] for r in grid.rows if gathered.budget.get(r.name)}
    if not found:
        return []
    head = "Training budget (`train.epochs × epoch_size`, batch, resolution, input; each cell's "
    head += "params.yaml)"
    texts = {name: _budget_text(b) for name, b in found.items()}
    if len(set(texts.values())) == 1:
        return [f"{head}: {next(iter(texts.values()))}, every row.", ""]
    labels = {r.name: r.label for r in grid.rows}
    return [f"{head}:", "", *(f"- {labels[n]}: {t}" for n, t in texts.items()), ""]


def plot_ablation(grid: Grid, gathered: Gathered, path: Path) -> Path:
    """AbsRel per row (mean, error bar = sample std, dots = seeds), one panel per test group,
    with the layout prior (dashed) and the constant depth (dotted, or its value if off-scale)."""
    from thermodepth.viz import plt, save_figure  # matplotlib only when a figure is drawn

    groups = [g for s in grid.scenes for g in depth_groups(s)]
    fig, axes = plt.subplots(1, len(groups), figsize=(4.2 * len(groups), 4.0), squeeze=False)
    for ax, group in zip(axes[0], groups, strict=True):
        top, bottom = 0.0, math.inf
        for i, row in enumerate(grid.rows):
            vals = [m["abs_rel"] for m in gathered.cells[row.name].get(group, [])]
            if not vals:
                continue
            mean, std = mean_std(vals)
            ax.errorbar(i, mean, yerr=0.0 if math.isnan(std) else std, fmt="o", color="C0",
                        capsize=4, markersize=7)  # fmt: skip
            ax.plot([i] * len(vals), vals, ".", color="0.4", markersize=4)
            top, bottom = max(top, max(vals)), min(bottom, min(vals))
        base = gathered.baselines.get(group, {})
        if LAYOUT in base:
            layout = base[LAYOUT]["abs_rel"]
            ax.axhline(layout, ls="--", color="C1", label=f"layout prior {layout:.3f}")
            top, bottom = max(top, layout), min(bottom, layout)
        if CONSTANT in base:
            const = base[CONSTANT]["abs_rel"]
            if const <= 1.5 * top:
                ax.axhline(const, ls=":", color="C3", label=f"constant {const:.3f}")
                top = max(top, const)
            else:
                ax.plot([], [], " ", label=f"constant {const:.3f} (off scale)")
        # the rows differ by a few hundredths: zoom on them (points and error bars, no bars)
        span = top - bottom if math.isfinite(bottom) else top
        ax.set_ylim(max(0.0, bottom - 0.25 * span) if math.isfinite(bottom) else 0.0,
                    top + 0.25 * span if top > 0 else 1.0)  # fmt: skip
        ax.set_xticks(range(len(grid.rows)), [r.name for r in grid.rows], rotation=40, ha="right")
        ax.set_title(GROUP_LABELS[group])
        ax.set_ylabel("AbsRel (test)")
        ax.legend(fontsize=8, loc="best")
        ax.grid(axis="y", alpha=0.3)
    fig.suptitle(f"Ablation {grid.name}: mean ± seed std (dots: seeds)")
    fig.tight_layout()
    return save_figure(fig, path)


# Sec. III claims measured by the mapping_figure stage (``metrics/mapping_analysis.json``):
# (claim, measure key, method A, method B); the report prints A, B and A / B.
MAPPING_CLAIMS: tuple[tuple[str, str, str, str], ...] = (
    ("(a) per-frame normalization breaks temporal consistency: A > B", "warped_change_mean",
     "per_frame", "raw"),
    ("(a) the same, worst group", "warped_change_worst", "per_frame", "raw"),
    ("(a) TCTR keeps temporal consistency: A ≈ B",
     "warped_change_mean", "tctr", "raw"),
    ("(a) LDE on top: A ≈ B", "warped_change_mean", "tctr_lde", "tctr"),
    ("(b) TCTR raises near-ambient information (gradient): A > B", "near_ambient_gradient",
     "tctr", "raw"),
    ("(b) TCTR raises information (entropy): A > B", "entropy_bits", "tctr", "raw"),
    ("(b) TCTR shrinks the range a few hot/cold objects take: A < B", "tail_share", "tctr",
     "raw"),
)  # fmt: skip
_MEASURE_UNITS = {
    "warped_change_mean": ("% of range", 100.0),
    "warped_change_worst": ("% of range", 100.0),
    "near_ambient_gradient": ("levels/px", 1.0),
    "entropy_bits": ("bits", 1.0),
    "tail_share": ("% of range", 100.0),
}


def render_mapping_claims(mapping: Mapping[str, Any], scenes: Sequence[str]) -> list[str]:
    """Markdown rows of :data:`MAPPING_CLAIMS` from the mapping_figure stage's numbers: both
    values and their ratio (deterministic: one render of the synthetic sequences, no seeds)."""
    lines = ["| Claim | Scene | measure | A | B | A / B |", "|---|---|---|---|---|---|"]
    for text, key, method_a, method_b in MAPPING_CLAIMS:
        unit, factor = _MEASURE_UNITS[key]
        for scene in scenes:
            try:
                a = float(mapping[method_a][scene][key])
                b = float(mapping[method_b][scene][key])
            except (KeyError, TypeError, ValueError):
                continue
            ratio = f"{a / b:.2f}×" if b else "–"
            lines.append(
                f"| {text} | {scene} | {key} ({unit}) | {factor * a:.2f} (`{method_a}`) "
                f"| {factor * b:.2f} (`{method_b}`) | {ratio} |"
            )
    return lines


def write_ablation_report(
    grid: Grid,
    gathered: Gathered,
    results: Path,
    figure: Path | None,
    source: str,
    mapping: Mapping[str, Any] | None = None,
    progress: Callable[[str], None] = print,
) -> None:
    """Write the report (and figure) of ``gathered``; ``mapping``: the mapping_figure stage's
    numbers for the Sec. III claims. Raises StageError when no cell has depth metrics."""
    if not any(gathered.cells[r.name] for r in grid.rows):
        raise StageError(f"grid {grid.name}: no depth metrics gathered yet; run it first")
    link = None
    if figure is not None:
        plot_ablation(grid, gathered, figure)
        link = Path(os.path.relpath(figure, results.parent)).as_posix()
        progress(f"{figure}: written")
    text = render_ablation_report(grid, gathered, source, link)
    if mapping is not None:
        text += (
            "\n### Sec. III claims (the `mapping_figure` stage, docs/mapping_analysis.md)\n\n"
            "One render of the analysed synthetic sequences, no training and no seeds: the "
            "numbers are deterministic, so only their size speaks.\n\n"
            + "\n".join(render_mapping_claims(mapping, grid.scenes))
            + "\n"
        )
    write_text(results, text)
    progress(f"{results}: written")


__all__ = [
    "Claim",
    "Gathered",
    "Grid",
    "Row",
    "Verdict",
    "gather",
    "judge",
    "load_grid",
    "mean_std",
    "plot_ablation",
    "read_gathered",
    "render_ablation_report",
    "render_mapping_claims",
    "seed_dir",
    "write_ablation_report",
    "write_gathered",
]
