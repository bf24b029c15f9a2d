"""Run an ablation grid beside the pipeline, gather and report it: ``tools/ablation.py GRID``.

``GRID`` is a grid file (e.g. ``ablations/table3.yaml``, :mod:`thermodepth.ablation`): rows of
params overlays × seeds × scenes. Every cell is trained and evaluated by the pipeline's own stage
scripts on the workspace's ``data/processed`` (and ``data/mapped``, or the row's own mapping
caches) into ``runs/<grid name>/``; MLflow logs each run to the project's store tagged
``thermodepth.experiment = <grid>/<row>/seed<k>``. Cells that finished are skipped and a killed
run resumes, so the same command continues an interrupted grid (``--no-run``: only gather and
report the cells that exist). Then the cells' depth metrics go
to ``--gathered`` (default ``<GRID without .yaml>.runs.json``, e.g. ``ablations/table3.runs.json``)
and ``pipeline/ablation_report.py`` renders them to ``--results`` / ``--figure`` (default
``docs/results_<name>.md``, ``docs/figures/ablation_<name>.png``). For the committed grid that is
the ``ablation_report`` stage; ``dvc repro ablation_report`` records it in dvc.lock.

    python tools/ablation.py ablations/table3.yaml --jobs 2
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

from thermodepth.ablation import gather, load_grid, write_gathered
from thermodepth.config import load_yaml_file
from thermodepth.runs import plan, run_grid
from thermodepth.stage import StageError, run_stage

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("grid", type=Path, help="grid file (e.g. ablations/table3.yaml)")
    parser.add_argument("--params", type=Path, default=Path("params.yaml"))
    parser.add_argument("--data", type=Path, default=Path("data"), help="holds processed/, mapped/")
    parser.add_argument("--out", type=Path, default=None, help="default: runs/<grid name>")
    parser.add_argument("--gathered", type=Path, default=None, help="default: <grid>.runs.json")
    parser.add_argument("--results", type=Path, default=None, help="docs/results_<name>.md")
    parser.add_argument("--figure", type=Path, default=None, help="docs/figures/ablation_*.png")
    parser.add_argument(
        "--mapping-analysis", type=Path, default=Path("metrics/mapping_analysis.json"),
        help="the mapping_figure stage's numbers (the Sec. III claims)",
    )  # fmt: skip
    parser.add_argument("--jobs", type=int, default=2, help="cells at a time (one thread each)")
    parser.add_argument(
        "--no-run", action="store_true", help="gather and report the cells that exist, run none"
    )
    args = parser.parse_args()
    if args.jobs < 1:
        raise StageError(f"--jobs {args.jobs}: must be at least 1")
    grid = load_grid(args.grid)
    out = (args.out or Path("runs") / grid.name).resolve()
    data = args.data.resolve()
    for path in [data / "processed", data / "mapped", args.mapping_analysis]:
        if not path.exists():
            raise StageError(f"{path}: missing; run `make repro` first (it builds the data)")
    cells = plan(grid, load_yaml_file(args.params, "params file"), data, out, ROOT / "pipeline")
    if not args.no_run:
        print(f"grid {grid.name}: {len(cells)} cells into {out}", flush=True)
        start = time.monotonic()
        run_grid(grid, cells, args.jobs)
        print(f"grid {grid.name}: done in {(time.monotonic() - start) / 60:.1f} min", flush=True)
    gathered = args.gathered or args.grid.with_suffix(".runs.json")
    write_gathered(gathered, gather(grid, out))
    print(f"{gathered}: written", flush=True)
    results = args.results or Path("docs") / f"results_{grid.name}.md"
    figure = args.figure or Path("docs") / "figures" / f"ablation_{grid.name}.png"
    report = [sys.executable, str(ROOT / "pipeline" / "ablation_report.py"), str(args.grid),
              str(gathered), str(args.mapping_analysis), str(results), str(figure)]  # fmt: skip
    if subprocess.call(report) != 0:
        raise StageError("the report failed (above)")


if __name__ == "__main__":
    run_stage(main)
