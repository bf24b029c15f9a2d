"""Ablation grids (the paper's Table III on the synthetic benchmark): run, gather, report.

A grid file (``ablations/table3.yaml``, :class:`Grid`) names rows, each a params overlay (e.g.
``mapping.method: raw``), the seeds and the scenes. ``tools/ablation.py GRID`` trains and
evaluates every (row, seed, scene) cell with the pipeline's own stage scripts
(:mod:`thermodepth.runs`) into::

    runs/<grid>/<row>/mapped/<scene>/             mapping cache of a row that changes ``mapping``
    runs/<grid>/<row>/params.yaml                 (that row's params, for the map stage)
    runs/<grid>/<row>/seed<k>/params.yaml         the cell's merged params (train.seed = k)
    runs/<grid>/<row>/seed<k>/checkpoints/<scene>
    runs/<grid>/<row>/seed<k>/metrics/{train,depth[,pose]}_<scene>.json
    runs/<grid>/<row>/seed<k>/logs/

and then ``pipeline/ablation_report.py`` (:func:`write_ablation_report`) gathers the depth
metrics into a Markdown report in Table III's layout (mean ± sample std over the seeds, with the
``layout_prior`` and ``constant_depth`` baselines and the paper's own numbers for reference), a
figure (AbsRel per row with the seed spread) and a verdict on the paper's claims, each with its
margin against the seed spread.

A cell whose metrics exist is not rerun (the stage scripts write atomically, and training resumes
from its ``last.pt``); a cell whose stored params differ from the grid's is refused, so that a
report never mixes runs of two grid versions.
"""

from __future__ import annotations

import json
import math
import os
import threading
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import yaml
from tqdm import tqdm

from thermodepth.config import ParamsError, apply_overlay, from_mapping, load_yaml_file
from thermodepth.fileio import write_text
from thermodepth.metric_keys import CONSTANT, LAYOUT, OURS
from thermodepth.params import params_from_dict
from thermodepth.runs import ENV_EXPERIMENT, RunPaths, map_command, run_commands, step_command
from thermodepth.stage import StageError
from thermodepth.vivid import GROUP_LABELS, PAPER_ABLATION, depth_groups

DATA_SECTIONS = ("synth", "extract")  # overlays may not change the processed data
# Table III's columns: (metrics key, header, lower is better)
TABLE_COLUMNS: tuple[tuple[str, str, bool], ...] = (
    ("abs_rel", "AbsRel", True),
    ("sq_rel", "SqRel", True),
    ("rmse", "RMS", True),
    ("rmse_log", "RMSlog", True),
    ("a1", "δ<1.25", False),
)
BASELINE_ROWS = {LAYOUT: "Layout prior (train GT row median)", CONSTANT: "Constant depth"}
# relative disagreement above which two cells' baselines count as computed on other frames
_BASELINE_RTOL = 1e-6


@dataclass(frozen=True)
class Row:
    """One row of the grid: ``name`` (folder name), ``label`` (table text), ``overlay`` (params
    overlay on params.yaml; ``{}`` is the default) and ``paper`` (key of
    :data:`thermodepth.vivid.PAPER_ABLATION` printed beside it, or ``""``)."""

    name: str
    label: str
    overlay: dict[str, Any]
    paper: str

    def __post_init__(self) -> None:
        if not self.name.replace("_", "").isalnum():
            raise ValueError(f"row name {self.name!r}: letters, digits and _ only")
        if self.paper and self.paper not in PAPER_ABLATION:
            raise ValueError(f"row {self.name}: paper {self.paper!r} not in {list(PAPER_ABLATION)}")
        touched = sorted(set(self.overlay) & set(DATA_SECTIONS))
        if touched:
            raise ValueError(
                f"row {self.name}: changes {', '.join(touched)} (the data itself); a grid runs "
                "on the workspace's processed data"
            )
        if "seed" in self.overlay.get("train", {}):
            raise ValueError(f"row {self.name}: train.seed is the grid's `seeds`, not a row's")


@dataclass(frozen=True)
class Grid:
    """An ablation grid file (``ablations/*.yaml``); every key is required, unknown keys fail."""

    name: str
    scenes: list[Literal["indoor", "outdoor"]]
    seeds: list[int]
    steps: list[Literal["depth", "pose"]]  # evaluations after training
    rows: list[Row]
    claims: list[Claim]  # checked by the verdict

    def __post_init__(self) -> None:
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

    def row(self, name: str) -> Row:
        return next(r for r in self.rows if r.name == name)


@dataclass(frozen=True)
class Claim:
    """A claim of the paper to check: row ``better`` has a lower AbsRel than row ``worse``."""

    text: str
    better: str
    worse: str


def load_grid(path: str | Path) -> Grid:
    """Read and validate a grid file (unknown, missing or mistyped keys raise ParamsError)."""
    data = load_yaml_file(path, "ablation grid")
    return from_mapping(Grid, data, source=str(path), prefix="")


def _seed_dir(out: Path, row: str, seed: int) -> Path:
    return out / row / f"seed{seed}"


def _write_params(path: Path, params: dict[str, Any]) -> None:
    """Write a cell's params; refuse if the folder holds a run made with other params."""
    text = yaml.safe_dump(params, sort_keys=False)
    if path.exists():
        if yaml.safe_load(path.read_text()) != params:
            raise StageError(
                f"{path}: this cell was run with other params than the grid's now; delete "
                f"{path.parent} to rerun it (or give the grid another name)"
            )
        return
    write_text(path, text)


@dataclass(frozen=True)
class Cell:
    """One (row, seed, scene) run of a grid and where it reads and writes."""

    grid: str
    row: Row
    seed: int
    scene: str
    paths: RunPaths
    own_mapping: bool

    @property
    def tag(self) -> str:
        """MLflow tag ``thermodepth.experiment`` of its runs: ``<grid>/<row>/seed<k>``."""
        return f"{self.grid}/{self.row.name}/seed{self.seed}"


def plan(
    grid: Grid, base_params: Mapping[str, Any], data: Path, out: Path, pipeline: Path
) -> list[Cell]:
    """Validate every cell's params and write them (``params.yaml`` per row and seed).

    Raises StageError for an invalid overlay (before anything trains) or a cell folder holding
    a run of other params.
    """
    cells = []
    for row in grid.rows:
        try:
            row_params = apply_overlay(base_params, row.overlay)
            params_from_dict(row_params, source=f"row {row.name}")
        except ParamsError as err:
            raise StageError(f"grid {grid.name}: {err}") from None
        own = "mapping" in row.overlay
        mapped = out / row.name / "mapped" if own else data / "mapped"
        if own:
            _write_params(out / row.name / "params.yaml", row_params)
        for seed in grid.seeds:
            params = apply_overlay(row_params, {"train": {"seed": seed}})
            cell_out = _seed_dir(out, row.name, seed)
            _write_params(cell_out / "params.yaml", params)
            paths = RunPaths(pipeline, data / "processed", mapped, cell_out, cell_out / "figures")
            cells += [Cell(grid.name, row, seed, s, paths, own) for s in grid.scenes]
    return cells


def _run_cell(cell: Cell, steps: Sequence[str], map_lock: threading.Lock) -> None:
    """Map (once per row and scene), train and evaluate one cell; skip what exists."""
    paths, scene = cell.paths, cell.scene
    logs = paths.out / "logs"
    env = {ENV_EXPERIMENT: cell.tag}
    if cell.own_mapping:
        with map_lock:
            if not (paths.mapped / scene / "manifest.json").is_file():
                row_dir = paths.mapped.parent  # holds the row's params.yaml
                map_paths = RunPaths(
                    paths.pipeline, paths.processed, paths.mapped, row_dir, paths.figures
                )
                run_commands({f"map_{scene}": map_command(map_paths, scene)}, logs, env)
    for step in ("train", *steps):
        if not paths.metrics(step, scene).is_file():
            run_commands({f"{step}_{scene}": step_command(step, scene, paths)}, logs, env)


def run_grid(grid: Grid, cells: Sequence[Cell], jobs: int) -> None:
    """Run the cells, ``jobs`` at a time (one thread each); raise at the end if any failed."""
    locks = {(c.row.name, c.scene): threading.Lock() for c in cells}
    failed: list[str] = []
    with ThreadPoolExecutor(max_workers=jobs) as pool:
        futures = {
            pool.submit(_run_cell, c, grid.steps, locks[(c.row.name, c.scene)]): c for c in cells
        }
        bar = tqdm(as_completed(futures), total=len(futures), desc=f"grid {grid.name}", unit="cell")
        for future in bar:
            cell = futures[future]
            try:
                future.result()
            except StageError as err:
                failed.append(f"{cell.tag} {cell.scene}: {err}")
                tqdm.write(f"FAILED {cell.tag} {cell.scene}: {err}")
    if failed:
        raise StageError(f"{len(failed)} of {len(cells)} cells failed:\n" + "\n".join(failed))


# ----------------------------------------------------------------------------------- gathering


@dataclass
class Gathered:
    """Depth metrics of a grid's runs: ``cells[row][group]`` = one metrics dict per seed found
    (in seed order), ``baselines[group][name]`` the baselines (identical in every cell)."""

    cells: dict[str, dict[str, list[dict[str, float]]]]
    seeds: dict[str, dict[str, list[int]]]
    baselines: dict[str, dict[str, dict[str, float]]]


def gather(grid: Grid, out: Path) -> Gathered:
    """Read ``<out>/<row>/seed<k>/metrics/depth_<scene>.json`` of every cell that has one.

    Raises StageError when an existing file is not a depth metrics file, or when two cells'
    baselines differ (their test frames were not the same).
    """
    cells: dict[str, dict[str, list[dict[str, float]]]] = {}
    seeds: dict[str, dict[str, list[int]]] = {}
    baselines: dict[str, dict[str, dict[str, float]]] = {}
    first: dict[str, Path] = {}
    for row in grid.rows:
        cells[row.name], seeds[row.name] = {}, {}
        for seed in grid.seeds:
            for scene in grid.scenes:
                path = _seed_dir(out, row.name, seed) / "metrics" / f"depth_{scene}.json"
                if not path.is_file():
                    continue
                try:
                    groups = json.loads(path.read_text())["groups"]
                    found = {g: groups[g] for g in depth_groups(scene)}
                except (ValueError, KeyError, TypeError) as err:
                    raise StageError(f"{path}: not a depth metrics file ({err!r})") from None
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
    return Gathered(cells, seeds, baselines)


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
    headers = " | ".join(h for _, h, _ in TABLE_COLUMNS)
    rule = "|".join(["---"] * (len(TABLE_COLUMNS) + 2))
    lines = [f"# Ablation `{grid.name}` (Table III layout)", "", source, ""]
    n_runs = sum(len(v) for g in gathered.cells.values() for v in g.values())
    lines += [
        f"Test split, `best_depth.pt` of each run, Eigen metrics with per-image median scaling. "
        f"Cells: mean ± sample std over the seeds found (seeds {grid.seeds}; {n_runs} "
        "group results). The paper's rows are its own Table III (real ViViD outdoor test set, "
        "200 epochs at 256×320): for reference, not comparable.",
        "",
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
            cells = " | ".join(_cell_text([m[k] for m in runs]) for k, _, _ in TABLE_COLUMNS)
            lines.append(f"| {row.label} | {seeds} | {cells} |")
        for name, label in BASELINE_ROWS.items():
            base = gathered.baselines.get(group, {}).get(name)
            if base is not None:
                cells = " | ".join(f"{base[k]:.3f}" for k, _, _ in TABLE_COLUMNS)
                lines.append(f"| {label} | – | {cells} |")
        if group == "outdoor_night":
            for row in grid.rows:
                if row.paper:
                    vals = PAPER_ABLATION[row.paper]
                    cells = " | ".join(f"{v:.3f}" for v in vals[: len(TABLE_COLUMNS)])
                    lines.append(f"| *Paper (real ViViD): {row.label}* | – | {cells} |")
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


def plot_ablation(grid: Grid, gathered: Gathered, path: Path) -> Path:
    """AbsRel per row (mean, error bar = sample std, dots = seeds), one panel per test group,
    with the layout prior (dashed) and the constant depth (dotted, or its value if off-scale)."""
    from thermodepth.viz import plt, save_figure  # matplotlib only when a figure is drawn

    groups = [g for s in grid.scenes for g in depth_groups(s)]
    fig, axes = plt.subplots(1, len(groups), figsize=(4.2 * len(groups), 4.0), squeeze=False)
    for ax, group in zip(axes[0], groups, strict=True):
        top = 0.0
        for i, row in enumerate(grid.rows):
            vals = [m["abs_rel"] for m in gathered.cells[row.name].get(group, [])]
            if not vals:
                continue
            mean, std = mean_std(vals)
            ax.errorbar(i, mean, yerr=0.0 if math.isnan(std) else std, fmt="o", color="C0",
                        capsize=4, markersize=7)  # fmt: skip
            ax.plot([i] * len(vals), vals, ".", color="0.4", markersize=4)
            top = max(top, max(vals))
        base = gathered.baselines.get(group, {})
        if LAYOUT in base:
            layout = base[LAYOUT]["abs_rel"]
            ax.axhline(layout, ls="--", color="C1", label=f"layout prior {layout:.3f}")
            top = max(top, layout)
        if CONSTANT in base:
            const = base[CONSTANT]["abs_rel"]
            if const <= 1.5 * top:
                ax.axhline(const, ls=":", color="C3", label=f"constant {const:.3f}")
                top = max(top, const)
            else:
                ax.plot([], [], " ", label=f"constant {const:.3f} (off scale)")
        ax.set_ylim(0.0, 1.15 * top if top > 0 else 1.0)
        ax.set_xticks(range(len(grid.rows)), [r.name for r in grid.rows], rotation=40, ha="right")
        ax.set_title(GROUP_LABELS[group])
        ax.set_ylabel("AbsRel (test)")
        ax.legend(fontsize=8, loc="lower right")
        ax.grid(axis="y", alpha=0.3)
    fig.suptitle(f"Ablation {grid.name}: mean ± seed std (dots: seeds)")
    fig.tight_layout()
    return save_figure(fig, path)


def write_ablation_report(
    grid: Grid,
    out: Path,
    results: Path,
    figure: Path | None,
    source: str,
    progress: Callable[[str], None] = print,
) -> Gathered:
    """Gather ``out``'s runs and write the report (and figure). Raises StageError when no cell
    has depth metrics yet."""
    gathered = gather(grid, out)
    if not any(gathered.cells[r.name] for r in grid.rows):
        raise StageError(f"{out}: no depth metrics of grid {grid.name} yet; run it first")
    link = None
    if figure is not None:
        plot_ablation(grid, gathered, figure)
        link = Path(os.path.relpath(figure, results.parent)).as_posix()
        progress(f"{figure}: written")
    write_text(results, render_ablation_report(grid, gathered, source, link))
    progress(f"{results}: written")
    return gathered


__all__ = [
    "Cell",
    "Claim",
    "Gathered",
    "Grid",
    "Row",
    "Verdict",
    "gather",
    "judge",
    "load_grid",
    "mean_std",
    "plan",
    "plot_ablation",
    "render_ablation_report",
    "run_grid",
    "write_ablation_report",
]
