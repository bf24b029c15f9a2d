"""Stage scripts run beside the pipeline: the command lines of ``tools/run_profile.py``, and the
cells of an ablation grid (``tools/ablation.py``, :mod:`thermodepth.ablation`): :func:`plan`
writes each cell's params, :func:`run_grid` maps, trains and evaluates them, several at a time.

Each step is one of the pipeline's own stage scripts (``pipeline/<script>``) with a merged params
file and output paths outside the DVC outputs, so that ``dvc status`` of the workspace stays
clean. The scripts write their outputs atomically, so a metrics file that exists is complete.
"""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from collections.abc import Collection, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml
from tqdm import tqdm

from thermodepth.ablation import DATA_SECTIONS, Grid, Row, seed_dir
from thermodepth.config import ParamsError, apply_overlay
from thermodepth.fileio import write_text
from thermodepth.params import params_from_dict
from thermodepth.stage import StageError
from thermodepth.tracking import ENV_EXPERIMENT

__all__ = [
    "DATA_SECTIONS",
    "ENV_EXPERIMENT",
    "STEPS",
    "Cell",
    "RunPaths",
    "map_command",
    "plan",
    "run_commands",
    "run_grid",
    "step_command",
]

# stage script and figure name of each step; its metrics and log are <step>_<scene>
STEPS = {"train": ("train.py", "train"), "depth": ("eval_depth.py", "depth"),
         "pose": ("eval_pose.py", "trajectory")}  # fmt: skip


@dataclass(frozen=True)
class RunPaths:
    """Where one side run reads and writes.

    ``processed``: the processed layout (input); ``mapped``: the folder holding one mapping cache
    per scene (``<mapped>/<scene>``); ``out``: the run's folder (``checkpoints/<scene>``,
    ``metrics/<step>_<scene>.json``, ``logs/``); ``figures``: its figures; ``pipeline``: the
    project's ``pipeline/`` folder (the stage scripts).
    """

    pipeline: Path
    processed: Path
    mapped: Path
    out: Path
    figures: Path

    @property
    def params_file(self) -> Path:
        return self.out / "params.yaml"

    def metrics(self, step: str, scene: str) -> Path:
        return self.out / "metrics" / f"{step}_{scene}.json"


def map_command(paths: RunPaths, scene: str) -> list[str]:
    """The map stage writing ``scene``'s mapping cache to ``<paths.mapped>/<scene>``."""
    return [sys.executable, str(paths.pipeline / "map_groups.py"), str(paths.processed),
            str(paths.mapped / scene), "--scene", scene,
            "--params", str(paths.params_file)]  # fmt: skip


def step_command(step: str, scene: str, paths: RunPaths) -> list[str]:
    """The stage script of ``step`` (a key of :data:`STEPS`) for ``scene`` with the run's params."""
    script, figure = STEPS[step]
    inputs = [str(paths.processed)] + ([str(paths.mapped / scene)] if step == "train" else [])
    return [
        sys.executable, str(paths.pipeline / script), *inputs,
        str(paths.out / "checkpoints" / scene),
        "--scene", scene, "--params", str(paths.params_file),
        "--metrics", str(paths.metrics(step, scene)),
        "--figure", str(paths.figures / f"{figure}_{scene}.png"),
    ]  # fmt: skip


def run_commands(
    commands: Mapping[str, list[str]],
    log_dir: Path,
    env: Mapping[str, str] | None = None,
    *,
    ok_codes: Collection[int] = (0,),
    timeout_s: float | None = None,
    check: bool = True,
) -> dict[str, int]:
    """Run the commands (by name) at the same time, each logging to ``<log_dir>/<name>.log``;
    raise once all have ended if any failed (``check``). Returns each command's exit code.

    One thread each (``OMP_NUM_THREADS`` defaults to 1: the 2-core default); ``env`` adds to the
    environment (e.g. :data:`ENV_EXPERIMENT`). ``ok_codes``: the exit codes that are no failure
    (e.g. 75, ``pipeline/train.py --time-limit``). ``timeout_s``: after that many seconds the
    commands still running are killed, and count as failed (their outputs are written
    atomically, so a killed step leaves none; its code is ``-SIGKILL``).
    """
    full_env = os.environ | {"OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "1")}
    full_env |= dict(env or {})
    log_dir.mkdir(parents=True, exist_ok=True)
    procs = {}
    for name, cmd in commands.items():
        log = log_dir / f"{name}.log"
        print(f"$ {' '.join(cmd[1:])}  (log: {log})", flush=True)
        with open(log, "w") as fh:
            procs[name] = subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT, env=full_env)
    end = None if timeout_s is None else time.monotonic() + timeout_s
    codes, timed_out = {}, []
    for name, proc in procs.items():
        try:
            left = None if end is None else max(0.0, end - time.monotonic())
            codes[name] = proc.wait(timeout=left)
        except subprocess.TimeoutExpired:
            proc.kill()
            codes[name] = proc.wait()
            timed_out.append(name)
    failed = [f"{log_dir / name}.log" for name, code in codes.items() if code not in ok_codes]
    if failed and check:
        late = (
            f" ({', '.join(timed_out)} killed at the {timeout_s:.0f} s limit)" if timed_out else ""
        )
        raise StageError(f"{len(failed)} step(s) failed{late}; see {', '.join(failed)}")
    return codes


# ------------------------------------------------------- ablation grids (thermodepth.ablation)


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
    rows = []
    for row in grid.rows:  # validate every row before anything is written
        try:
            row_params = apply_overlay(apply_overlay(base_params, grid.overlay), row.overlay)
            params_from_dict(row_params, source=f"row {row.name}")
        except ParamsError as err:
            raise StageError(f"grid {grid.name}: {err}") from None
        rows.append((row, row_params))
    cells = []
    for row, row_params in rows:
        own = "mapping" in row.overlay or "mapping" in grid.overlay  # not the workspace cache
        mapped = out / row.name / "mapped" if own else data / "mapped"
        if own:
            _write_params(out / row.name / "params.yaml", row_params)
        for seed in grid.seeds:
            params = apply_overlay(row_params, {"train": {"seed": seed}})
            cell_out = seed_dir(out, row.name, seed)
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
