"""Run an ablation grid beside the pipeline and write its report: ``python tools/ablation.py GRID``.

``GRID`` is a grid file (e.g. ``ablations/table3.yaml``, :mod:`thermodepth.ablation`): rows of
params overlays × seeds × scenes. Every cell is trained and evaluated by the pipeline's own stage
scripts on the workspace's ``data/processed`` (and ``data/mapped``, or the row's own mapping
caches) into ``runs/<grid name>/``; MLflow logs each run to the project's store tagged
``thermodepth.experiment = <grid>/<row>/seed<k>``. Cells that finished are skipped and a killed
run resumes, so the same command continues an interrupted grid. At the end
``pipeline/ablation_report.py`` writes the report (default ``docs/results_<grid name>.md``) and its
figure (default ``docs/figures/ablation_<grid name>.png``).

    python tools/ablation.py ablations/table3.yaml --jobs 2
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

from thermodepth.ablation import load_grid, plan, run_grid
from thermodepth.config import load_yaml_file
from thermodepth.stage import StageError, run_stage

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("grid", type=Path, help="grid file (e.g. ablations/table3.yaml)")
    parser.add_argument("--params", type=Path, default=Path("params.yaml"))
    parser.add_argument("--data", type=Path, default=Path("data"), help="holds processed/, mapped/")
    parser.add_argument("--out", type=Path, default=None, help="default: runs/<grid name>")
    parser.add_argument("--results", type=Path, default=None, help="docs/results_<name>.md")
    parser.add_argument("--figure", type=Path, default=None, help="default: docs/figures/...")
    parser.add_argument("--jobs", type=int, default=2, help="cells at a time (one thread each)")
    args = parser.parse_args()
    if args.jobs < 1:
        raise StageError(f"--jobs {args.jobs}: must be at least 1")
    grid = load_grid(args.grid)
    out = (args.out or Path("runs") / grid.name).resolve()
    data = args.data.resolve()
    for path in [data / "processed", data / "mapped"]:
        if not path.is_dir():
            raise StageError(f"{path}: missing; run `make repro` first (it builds the data)")
    cells = plan(grid, load_yaml_file(args.params, "params file"), data, out, ROOT / "pipeline")
    print(f"grid {grid.name}: {len(cells)} cells into {out}", flush=True)
    start = time.monotonic()
    run_grid(grid, cells, args.jobs)
    print(f"grid {grid.name}: done in {(time.monotonic() - start) / 60:.1f} min", flush=True)
    report = [sys.executable, str(ROOT / "pipeline" / "ablation_report.py"), str(args.grid),
              "--runs", str(out)]  # fmt: skip
    report += ["--results", str(args.results)] if args.results else []
    report += ["--figure", str(args.figure)] if args.figure else []
    if subprocess.call(report) != 0:
        raise StageError("the report failed (above)")


if __name__ == "__main__":
    run_stage(main)
