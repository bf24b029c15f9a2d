"""What the photometric loss tells the networks, per mapping method (no training).

``python tools/loss_signal.py --scene outdoor [--split val] [--methods raw tctr tctr_lde]``

Measures, for every ``--stride``-th group of the split, how well the training loss (L_rec at the
training resolution, the training's own loss images) points the translation and the depth back
to the ground truth, from the layout prior (the network's starting point), halfway, and at the
truth: ``thermodepth.loss_signal`` explains the numbers, docs/mapping.md reads them. Needs GT
depth and poses (the synthetic data, ViViD). Prints a Markdown table; ``--out`` also writes it as
JSON (atomically). Reads ``data/processed`` and the map stage's cache ``data/mapped/<scene>``.
"""

from __future__ import annotations

import argparse

from thermodepth.fileio import write_json
from thermodepth.loss_signal import measure_loss_signal, signal_table
from thermodepth.mapping import METHODS
from thermodepth.measured_groups import add_split_arguments, open_split
from thermodepth.stage import run_stage


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_split_arguments(parser)
    parser.add_argument(
        "--methods", nargs="+", default=["raw", "tctr", "tctr_lde"], choices=METHODS
    )
    parser.add_argument("--turn", type=float, default=5.0, help="turn of the GT step, degrees")
    args = parser.parse_args()
    split = open_split(args)
    results = measure_loss_signal(
        split.measured, split.cache, split.prior, split.params, args.scene, args.methods,
        args.stride, args.turn,
    )  # fmt: skip
    print(signal_table(results, args.scene), end="")
    if args.out:
        write_json(
            args.out,
            {
                "scene": args.scene,
                "split": args.split,
                "sequences": [s.name for s in split.measured],
                "stride": args.stride,
                "turn_deg": args.turn,
                "methods": results,
            },
        )
        print(f"wrote {args.out}")


if __name__ == "__main__":
    run_stage(main)
