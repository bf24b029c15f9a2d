"""Where the training loss puts the translation, given the rotation (no training).

``python tools/pose_optimum.py --scene indoor [--split val] [--checkpoint CKPT] [--stride 4]``

For every ``--stride``-th group of the split, fits each reference's pose to the training loss
(L-BFGS, from the training split's mean step) with the rotation fixed at GT, fixed at the image
alignment's estimate (``model.pose_prior: rotation_from_alignment``, the default), or free, and
prints how far each fitted translation's direction is from GT, beside the mean step's: the
direction is what the 5-frame ATE scores. ``--checkpoint`` also measures with the model's own
depth (median-scaled to GT) beside the GT depth. ``thermodepth.pose_optimum`` explains the
numbers, docs/training.md "The translation" (item 7) reads them. Needs GT depth and poses.
Prints a Markdown table; ``--out`` also writes it as JSON, ``--figure`` the angles'
distributions as a PNG (both atomically). Reads ``data/processed`` and the map stage's cache
``data/mapped/<scene>``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from thermodepth.checkpoint import load_model
from thermodepth.cpu_kernels import apply_cpu_kernels
from thermodepth.fileio import write_json
from thermodepth.measured_groups import add_split_arguments, open_split
from thermodepth.pose_optimum import measure_pose_optimum, optimum_table, save_angle_figure
from thermodepth.stage import StageError, run_stage

# the checkpoint's params that must match the run's: the network inputs and their size
MATCHING = (
    ("model", "input_normalization"),
    ("model", "input_units"),
    ("model", "input_mean"),
    ("model", "input_std"),
    ("train", "height"),
    ("train", "width"),
)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_split_arguments(parser)
    parser.add_argument("--checkpoint", type=Path, help="also measure with this model's depth")
    parser.add_argument("--figure", type=Path, help="PNG of the angles' distributions")
    args = parser.parse_args()
    split = open_split(args)
    apply_cpu_kernels(split.params.train.cpu_kernels)  # as training does, before any computation
    torch.set_num_threads(split.params.train.threads)
    model = None
    if args.checkpoint is not None:
        model, stored = load_model(args.checkpoint, torch.device("cpu"))
        for section, key in MATCHING:
            mine = getattr(getattr(split.params, section), key)
            theirs = getattr(getattr(stored, section), key)
            if mine != theirs:
                raise StageError(
                    f"{args.checkpoint}: trained with {section}.{key}={theirs!r}, but "
                    f"{args.params} has {mine!r}: pass the params it was trained with"
                )
    result = measure_pose_optimum(
        split.measured, split.cache, [s.poses for s in split.train], split.prior, split.params,
        args.scene, model, args.stride,
    )  # fmt: skip
    summary = result.summary()
    print(optimum_table(summary, args.scene), end="")
    if args.out:
        write_json(
            args.out,
            {
                "scene": args.scene,
                "split": args.split,
                "checkpoint": None if args.checkpoint is None else str(args.checkpoint),
                "stride": args.stride,
                "depth": summary,
            },
        )
        print(f"wrote {args.out}")
    if args.figure:
        title = f"{args.scene} {args.split}: where the training loss puts the translation"
        save_angle_figure(result, args.figure, title)
        print(f"wrote {args.figure}")


if __name__ == "__main__":
    run_stage(main)
