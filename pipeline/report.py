"""Report stage: the results tables (paper's Table I/II layout) from the metrics files.

``python pipeline/report.py <metrics_dir> <out.md>`` — reads ``depth_*.json`` and ``pose_*.json``
written by the eval stages and writes the markdown (``docs/results.md``) atomically.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from thermodepth.fileio import check_disjoint
from thermodepth.report import write_report
from thermodepth.stage import run_stage

SEE_ALSO = (
    "The paper's ablation (Table III) on this benchmark, over three seeds, with the verdict on "
    "the paper's claims: [results_table3.md](results_table3.md) (the `ablation_report` stage).",
)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("metrics_dir", type=Path, help="folder with depth_*.json, pose_*.json")
    parser.add_argument("out", type=Path, help="markdown file to write")
    args = parser.parse_args()
    check_disjoint([args.out], [args.metrics_dir])
    print(f"{write_report(args.metrics_dir, args.out, see_also=SEE_ALSO)}: written")


if __name__ == "__main__":
    run_stage(main)
