"""``thermodepth infer --trajectory`` on the CPU: depth and ego-motion of a frame stream.

Two ways of computing the same outputs (tests/test_eval.py checks they agree), timed per batch
of ``--batch-size`` raw frames streamed through:

* ``apart``: what ``infer --trajectory`` ran before session 18, depth by
  :func:`~thermodepth.predict.predict_depth` and the poses of the batch's pairs (the last frame
  of the batch before included) by :func:`~thermodepth.predict.consecutive_relative_poses`, so
  every frame went through the depth encoder twice;
* ``shared``: :class:`~thermodepth.odometry.StreamingOdometry`, each frame encoded once and its
  maps reused by the shared-encoder pose head and the pair after it.

Also timed alone: ``depth only`` (:func:`predict_depth`, what ``infer`` without
``--trajectory`` runs) and ``alignment only`` (the rotation of ``model.pose_prior``'s image
alignment on the same pairs), so the remaining cost can be attributed. The median over
``--repeats`` passes of ``--frames`` frames (the variants interleaved) is reported per frame,
with frames/s and the ratio to ``apart``, all measured in this one run; the 1-minute load
average is printed (on a shared machine the absolute numbers move with the load, the ratios
much less).

Usage::

    python benchmarks/bench_odometry.py [--checkpoint checkpoints/indoor/best_pose.pt] \\
        [--frames 64] [--batch-size 8] [--threads 1] [--size 256 320]
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from thermodepth.camera import scale_intrinsics
from thermodepth.odometry import StreamingOdometry
from thermodepth.predict import (
    consecutive_input_chunks,
    consecutive_relative_poses,
    predict_depth,
)
from thermodepth.rotation_alignment import estimate_rotation


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", type=Path, default=None, help="default: a fresh network")
    ap.add_argument("--frames", type=int, default=64)
    ap.add_argument("--batch-size", type=int, default=8)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--size", type=int, nargs=2, default=(256, 320), help="raw frames H W")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    from bench_infer import load_network  # the benchmarks folder is the script's own

    model, params = load_network(args.checkpoint)
    model.eval()
    h, w = args.size
    raws = np.random.default_rng(0).integers(6000, 9000, (args.frames, h, w)).astype(np.uint16)
    K = np.array([[0.8 * w, 0.0, (w - 1) / 2], [0.0, 0.8 * w, (h - 1) / 2], [0.0, 0.0, 1.0]])
    K_or_none = None if params.model.pose_prior == "none" else K
    batches = [raws[s : s + args.batch_size] for s in range(0, len(raws), args.batch_size)]

    def apart() -> None:
        previous = None
        for batch in batches:
            predict_depth(model, batch, params, batch_size=len(batch))
            stack = batch if previous is None else np.concatenate([previous, batch])
            consecutive_relative_poses(model, stack, params, len(stack) - 1, K=K_or_none)
            previous = batch[-1:]

    def shared() -> None:
        stream = StreamingOdometry(model, params, K_or_none, (h, w))
        for batch in batches:
            stream.add(batch)

    def depth_only() -> None:
        for batch in batches:
            predict_depth(model, batch, params, batch_size=len(batch))

    size = (params.train.height, params.train.width)
    K_model = torch.from_numpy(scale_intrinsics(K, (h, w), size)).float()
    chunks = [torch.from_numpy(c) for c in consecutive_input_chunks(raws, params, args.batch_size)]

    @torch.no_grad()
    def alignment_only() -> None:
        for imgs in chunks:
            pairs_K = K_model.expand(len(imgs) - 1, 3, 3)
            estimate_rotation(imgs[:-1], imgs[1:], pairs_K, levels=params.model.alignment_levels)

    variants: dict[str, Callable[[], None]] = {"apart": apart, "shared": shared}
    variants["depth only"] = depth_only
    if K_or_none is not None:
        variants["alignment only"] = alignment_only
    print(
        f"{args.frames} raw frames {h}x{w} -> model {size[0]}x{size[1]}, batch {args.batch_size}, "
        f"{args.threads} thread(s), pose_net {params.model.pose_net}, pose_prior "
        f"{params.model.pose_prior}; load average {os.getloadavg()[0]:.2f} on "
        f"{os.cpu_count()} cores"
    )
    for run in variants.values():
        run()  # warm-up
    times: dict[str, list[float]] = {name: [] for name in variants}
    for _ in range(args.repeats):  # interleaved, so that a change of load hits every variant
        for name, run in variants.items():
            tick = time.perf_counter()
            run()
            times[name].append(time.perf_counter() - tick)
    medians = {name: statistics.median(t) / args.frames for name, t in times.items()}
    print(f"{'variant':16s} {'ms/frame':>9s} {'frames/s':>9s} {'time / apart':>13s}")
    for name, sec in medians.items():
        print(f"{name:16s} {1e3 * sec:9.2f} {1 / sec:9.1f} {sec / medians['apart']:13.2f}")
    print(f"load average after: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
