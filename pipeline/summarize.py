"""Summary stage: the compact experiment metrics (``dvc exp show``, ``dvc metrics diff``).

``python pipeline/summarize.py <metrics_dir> <summary.json> <timing.json>`` — reads the stages'
``depth_<scene>.json``, ``pose_<scene>.json``, ``train_<scene>.json`` and ``train_<scene>.tsv``
and writes the flat numeric results summary and the training wall time
(see ``thermodepth.summary``).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from thermodepth.fileio import write_json
from thermodepth.params import SCENE_TYPES
from thermodepth.stage import run_stage
from thermodepth.summary import summarize, summarize_timing


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("metrics_dir", type=Path, help="folder of the stages' metrics files")
    parser.add_argument("summary", type=Path, help="results summary JSON to write")
    parser.add_argument("timing", type=Path, help="training time JSON to write")
    args = parser.parse_args()
    results = summarize(args.metrics_dir, SCENE_TYPES)
    write_json(args.summary, results)
    write_json(args.timing, summarize_timing(args.metrics_dir, SCENE_TYPES))
    print(f"{args.summary}: {len(results)} metrics; {args.timing}: training time")


if __name__ == "__main__":
    run_stage(main)
