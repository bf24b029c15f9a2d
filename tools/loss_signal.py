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
from pathlib import Path

from thermodepth.data.processed import load_split
from thermodepth.fileio import write_json
from thermodepth.loss_signal import measure_loss_signal, signal_table
from thermodepth.mapcache import open_cache
from thermodepth.mapping import METHODS
from thermodepth.metrics import layout_prior
from thermodepth.params import SCENE_TYPES, load_params
from thermodepth.stage import StageError, run_stage


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", required=True, choices=SCENE_TYPES)
    parser.add_argument("--split", default="val", choices=("train", "val"))
    parser.add_argument(
        "--methods", nargs="+", default=["raw", "tctr", "tctr_lde"], choices=METHODS
    )
    parser.add_argument("--stride", type=int, default=4, help="every n-th group (default 4)")
    parser.add_argument("--turn", type=float, default=5.0, help="turn of the GT step, degrees")
    parser.add_argument("--processed", type=Path, default=Path("data/processed"))
    parser.add_argument("--cache", type=Path, help="default: data/mapped/<scene>")
    parser.add_argument("--params", type=Path, default=Path("params.yaml"))
    parser.add_argument("--out", type=Path, help="JSON file for the result")
    args = parser.parse_args()
    params = load_params(args.params)
    cache = open_cache(args.cache or Path("data/mapped") / args.scene)
    cache.check_params(params.mapping, args.scene)
    train = load_split(args.processed, "train", args.scene)
    measured = load_split(args.processed, args.split, args.scene)
    if not measured:
        raise StageError(f"{args.processed}: no {args.split} sequences of scene {args.scene}")
    prior = layout_prior(train, params.eval.min_depth, params.eval.max_depth[args.scene])
    results = measure_loss_signal(
        measured, cache, prior, params, args.scene, args.methods, args.stride, args.turn
    )
    print(signal_table(results, args.scene), end="")
    if args.out:
        write_json(
            args.out,
            {
                "scene": args.scene,
                "split": args.split,
                "sequences": [s.name for s in measured],
                "stride": args.stride,
                "turn_deg": args.turn,
                "methods": results,
            },
        )
        print(f"wrote {args.out}")


if __name__ == "__main__":
    run_stage(main)
