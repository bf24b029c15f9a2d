"""Train stage: depth and pose networks of one scene type from monocular thermal video.

``python pipeline/train.py <processed_root> <cache_dir> <checkpoint_dir> --scene indoor|outdoor
--metrics metrics/train_<scene>.json --figure docs/figures/train_<scene>.png
[--curves metrics/train_<scene>.tsv]``

Network inputs are the raw frames of the processed sequences, loss images the mapped groups of
the mapping cache (map stage); hyperparameters are ``model``, ``loss`` and ``train`` of
params.yaml. A run killed part-way resumes from ``<checkpoint_dir>/last.pt`` on the next call.

With ``train.distributed.world_size`` W > 1 the script relaunches itself as W local torchrun
workers (``torchrun --standalone --nproc-per-node W``); started by torchrun (several machines,
README), it is one worker of the job. Rank 0 holds the checkpoint folder's lock and writes.

``--time-limit MINUTES`` stops after the last whole epoch that fits (the next one, as long as the
last, would end past the limit), keeps ``last.pt`` and exits 75 with no metrics, figure or
curves written; the same command resumes it.
"""

from __future__ import annotations

import argparse
import contextlib
import subprocess
import sys
from pathlib import Path

from thermodepth.fileio import check_disjoint, exclusive_lock
from thermodepth.params import SCENE_TYPES, load_params
from thermodepth.predict import resolve_device
from thermodepth.stage import run_stage
from thermodepth.training import distributed
from thermodepth.training.loop import TimeLimitReached, TrainPaths, train


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("processed_root", type=Path, help="processed-layout root")
    parser.add_argument("cache_dir", type=Path, help="mapping cache of this scene type")
    parser.add_argument("checkpoint_dir", type=Path, help="last/best_depth/best_pose checkpoints")
    parser.add_argument("--scene", required=True, choices=SCENE_TYPES)
    parser.add_argument("--metrics", type=Path, required=True, help="metrics JSON to write")
    parser.add_argument("--figure", type=Path, required=True, help="training curves PNG")
    parser.add_argument(
        "--curves", type=Path, default=None, help="per-epoch curves TSV (default: --metrics .tsv)"
    )
    parser.add_argument("--params", type=Path, default=Path("params.yaml"))
    parser.add_argument(
        "--time-limit",
        type=float,
        default=None,
        metavar="MINUTES",
        help="stop after the last whole epoch that fits in this many minutes, keep last.pt and "
        f"exit {TimeLimitReached.exit_code} (run again to resume; e.g. a cluster's wall-time "
        "limit)",
    )
    parser.add_argument(
        "--keep-complete",
        action="store_true",
        help="keep a finished run of the same params and data (write its outputs again) "
        "instead of retraining it (tools/run_profile.py)",
    )
    args = parser.parse_args()
    if args.time_limit is not None and not args.time_limit > 0:
        parser.error(f"--time-limit: expected minutes > 0, got {args.time_limit}")
    params = load_params(args.params)
    paths = TrainPaths(
        args.processed_root,
        args.cache_dir,
        args.checkpoint_dir,
        args.metrics,
        args.figure,
        args.curves,
    )
    outputs = [args.checkpoint_dir, args.metrics, args.figure]
    check_disjoint(outputs, [args.processed_root, args.cache_dir, args.params])
    world_size = params.train.distributed.world_size
    if world_size > 1 and not distributed.launched_by_torchrun():
        # the stage's cmd is unchanged: a data-parallel run relaunches itself under torchrun,
        # after refusing a setting this machine cannot run (one line, not W tracebacks)
        distributed.check_config(params.train, resolve_device(params.train.device))
        cmd = distributed.torchrun_command(world_size, [sys.argv[0], *sys.argv[1:]])
        sys.exit(subprocess.call(cmd))
    # One trainer per checkpoint folder: a second `dvc repro` (e.g. after killing only the dvc
    # process) would otherwise train into the same last.pt at the same time. Rank 0 writes it.
    lock = (
        exclusive_lock(args.checkpoint_dir, "training")
        if distributed.env_rank() == 0
        else contextlib.nullcontext()
    )
    limit_s = None if args.time_limit is None else 60.0 * args.time_limit
    with lock:
        try:
            train(paths, args.scene, params, keep_complete=args.keep_complete, time_limit_s=limit_s)
        except TimeLimitReached as stopped:
            # not a failure of the input, and no output written: DVC sees a non-zero exit
            if distributed.env_rank() == 0:
                print(stopped, file=sys.stderr)
            sys.exit(TimeLimitReached.exit_code)


if __name__ == "__main__":
    run_stage(main)
