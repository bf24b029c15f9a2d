"""Mapping-figure stage: the mapping analysis on synthetic data, a figure and a table.

``python pipeline/mapping_figure.py <figure.png> <table.md> [--metrics <numbers.json>]
[--params params.yaml]`` (dvc.yaml: ``docs/figures/mapping_analysis.png
docs/mapping_analysis.md --metrics metrics/mapping_analysis.json``)

Renders a few synthetic sequences in memory (params ``synth``), maps their training groups
(``mapping``, ``extract.min_speed``) with every method and measures the warped change and the
entropy of each (``thermodepth.mapping_analysis``). The numbers also go to ``--metrics`` (read by
the ablation report's verdict, ``pipeline/ablation_report.py``).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from thermodepth.fileio import check_disjoint
from thermodepth.mapping_analysis import results_table, write_mapping_analysis
from thermodepth.params import load_params
from thermodepth.stage import run_stage


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("figure", type=Path, help="figure PNG to write")
    parser.add_argument("table", type=Path, help="Markdown table to write")
    parser.add_argument("--metrics", type=Path, default=None, help="the numbers as JSON")
    parser.add_argument("--params", type=Path, default=Path("params.yaml"))
    args = parser.parse_args()
    outputs = [args.figure, args.table] + ([args.metrics] if args.metrics else [])
    check_disjoint(outputs, [args.params])
    torch.set_num_threads(1)  # the numbers must not depend on the machine's core count
    analysis = write_mapping_analysis(
        load_params(args.params), args.figure, args.table, metrics_path=args.metrics
    )
    print(results_table(analysis.results))
    print(f"{', '.join(str(p) for p in outputs)}: written")


if __name__ == "__main__":
    run_stage(main)
