"""Summary stage: the compact experiment metrics (``dvc exp show``, ``dvc metrics diff``).

``python pipeline/summarize.py <metrics_dir> <summary.json> <timing.json>`` — reads the stages'
``depth_<scene>.json``, ``pose_<scene>.json``, ``train_<scene>.json`` and ``train_<scene>.tsv``
and writes the flat numeric results summary and the training wall time
(see ``thermodepth.summary``).

``python pipeline/summarize.py --readme-table [summary.json]`` prints the README's results table
from a summary (default ``metrics/summary.json``) instead.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from thermodepth.fileio import write_json
from thermodepth.params import SCENE_TYPES
from thermodepth.stage import run_stage
from thermodepth.summary import readme_table, summarize, summarize_timing


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("metrics_dir", type=Path, nargs="?", help="folder of the stages' files")
    parser.add_argument("summary", type=Path, nargs="?", help="results summary JSON to write")
    parser.add_argument("timing", type=Path, nargs="?", help="training time JSON to write")
    parser.add_argument(
        "--readme-table",
        type=Path,
        nargs="?",
        const=Path("metrics/summary.json"),
        metavar="SUMMARY",
        help="print the README results table of SUMMARY (default metrics/summary.json) and exit",
    )
    args = parser.parse_args()
    if args.readme_table is not None:
        print(readme_table(json.loads(args.readme_table.read_text())))
        return
    if args.timing is None:
        parser.error("metrics_dir, summary and timing are required")
    results = summarize(args.metrics_dir, SCENE_TYPES)
    write_json(args.summary, results)
    write_json(args.timing, summarize_timing(args.metrics_dir, SCENE_TYPES))
    print(f"{args.summary}: {len(results)} metrics; {args.timing}: training time")


if __name__ == "__main__":
    run_stage(main)
