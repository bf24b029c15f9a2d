"""Ablation-report stage: an ablation grid's gathered results → Table III, figure and verdict.

``python pipeline/ablation_report.py <grid.yaml> <gathered.json> <mapping_analysis.json>
<results.md> <figure.png>`` (dvc.yaml: ``ablations/table3.yaml ablations/table3.runs.json
metrics/mapping_analysis.json docs/results_table3.md docs/figures/ablation_table3.png``)

``gathered.json`` is written by ``tools/ablation.py <grid.yaml>`` (the cells' depth metrics);
``mapping_analysis.json`` by the ``mapping_figure`` stage (the Sec. III numbers). Reads JSON only,
never a network (:mod:`thermodepth.ablation`).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from thermodepth.ablation import load_grid, read_gathered, write_ablation_report
from thermodepth.fileio import check_disjoint
from thermodepth.stage import StageError, run_stage


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("grid", type=Path, help="grid file (e.g. ablations/table3.yaml)")
    parser.add_argument("gathered", type=Path, help="its gathered results (tools/ablation.py)")
    parser.add_argument("mapping_analysis", type=Path, help="metrics/mapping_analysis.json")
    parser.add_argument("results", type=Path, help="Markdown report to write")
    parser.add_argument("figure", type=Path, help="figure PNG to write")
    args = parser.parse_args()
    check_disjoint([args.results, args.figure], [args.grid, args.gathered, args.mapping_analysis])
    grid = load_grid(args.grid)
    gathered = read_gathered(args.gathered, grid)
    try:
        mapping = json.loads(args.mapping_analysis.read_text())
    except (OSError, ValueError) as err:
        problem = f"cannot read the mapping analysis ({err})"
        raise StageError(f"{args.mapping_analysis}: {problem}") from None
    source = (
        "Written by the `ablation_report` stage (`dvc repro ablation_report`) from "
        f"`{args.gathered}`, which `python tools/ablation.py {args.grid}` gathers from its runs; "
        "do not edit by hand."
    )
    write_ablation_report(grid, gathered, args.results, args.figure, source, mapping)


if __name__ == "__main__":
    run_stage(main)
