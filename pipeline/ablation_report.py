"""Ablation report: an ablation grid's runs → Table III-style Markdown, figure and verdict.

``python pipeline/ablation_report.py ablations/table3.yaml [--runs runs/table3]
[--results docs/results_table3.md] [--figure docs/figures/ablation_table3.png]``

Reads ``<runs>/<row>/seed<k>/metrics/depth_<scene>.json`` of every cell that exists (written by
``tools/ablation.py``), never a network; cells not yet run show as missing.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from thermodepth.ablation import load_grid, write_ablation_report
from thermodepth.stage import run_stage


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("grid", type=Path, help="grid file (e.g. ablations/table3.yaml)")
    parser.add_argument("--runs", type=Path, default=None, help="default: runs/<grid name>")
    parser.add_argument("--results", type=Path, default=None, help="docs/results_<name>.md")
    parser.add_argument("--figure", type=Path, default=None, help="default: docs/figures/...")
    args = parser.parse_args()
    grid = load_grid(args.grid)
    runs = args.runs or Path("runs") / grid.name
    results = args.results or Path("docs") / f"results_{grid.name}.md"
    figure = args.figure or Path("docs") / "figures" / f"ablation_{grid.name}.png"
    source = (
        f"Written by `python pipeline/ablation_report.py {args.grid}` from the runs of "
        f"`python tools/ablation.py {args.grid}` (`{runs.name}/<row>/seed<k>/metrics`); "
        "do not edit by hand."
    )
    write_ablation_report(grid, runs, results, figure, source)


if __name__ == "__main__":
    run_stage(main)
