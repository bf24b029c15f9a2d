"""Data-parallel training throughput: 1 vs N gloo processes on CPU, and the communication volume.

What it measures: samples per second of the training step (``thermodepth.training.loop.
train_step``: the default model and loss of params.yaml) with a *global* batch of ``--batch``
samples, in one process and in ``--procs`` torchrun workers (gloo, ``train.distributed.
batch_norm: local`` — SyncBatchNorm is CUDA only — each worker one intra-op thread,
``train.threads``), as the median of ``--steps`` steps after one warm-up step; and the time of
one all-reduce of a gradient-sized float32 buffer alone. Synthetic inputs (random frames).
The 1-minute load average is printed before and after: on a shared machine other processes take
cores too, so read the ratio, not the absolute numbers, and only from one run.

The scaling rule (printed with the parameter count): DDP all-reduces every gradient once per
step, ``P`` float32 values = ``4 P`` bytes. A ring all-reduce (NCCL's, gloo's) sends and receives
``2 (N − 1) / N · 4 P`` bytes per process per step, nearly independent of N, overlapped with the
backward pass (buckets of 25 MB). With the global batch fixed, compute per process falls as
``1 / N`` while that traffic stays, so the speed-up is ``N`` only while the per-process compute
time of a step stays well above ``2 · 4 P / bandwidth``.

Usage: ``python benchmarks/bench_ddp.py [--procs 2] [--size 64x80] [--batch 4] [--steps 4]``
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

import torch
import torch.distributed as dist

from thermodepth.params import Params, load_params
from thermodepth.training import distributed
from thermodepth.training.loop import _data_parallel, _make_model, train_step

ROOT = Path(__file__).resolve().parents[1]


def _params(world_size: int, height: int, width: int, batch: int) -> Params:
    base = load_params(ROOT / "params.yaml")
    tp = dataclasses.replace(
        base.train,
        height=height,
        width=width,
        batch_size=batch,
        device="cpu",
        distributed=dataclasses.replace(
            base.train.distributed, world_size=world_size, batch_norm="local", backend="gloo"
        ),
    )
    return dataclasses.replace(base, train=tp)


def _batch(size: int, height: int, width: int, seed: int) -> dict[str, torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    f = 0.8 * width
    K = torch.tensor([[f, 0.0, (width - 1) / 2], [0.0, f, (height - 1) / 2], [0.0, 0.0, 1.0]])
    return {
        "inputs": torch.randn(size, 3, 1, height, width, generator=gen),
        "images": torch.rand(size, 3, 1, height, width, generator=gen),
        "K": K.expand(size, 3, 3).contiguous(),
    }


def worker(args: argparse.Namespace) -> None:
    """One process of the measurement (alone, or one torchrun worker)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    params = _params(world, args.height, args.width, args.batch)
    torch.set_num_threads(params.train.threads)
    with distributed.process_group(params.train, torch.device("cpu")) as (ranks, device):
        torch.manual_seed(0)
        model, optimizer = _make_model(params, device)
        parallel = _data_parallel(model, params, ranks, device)
        local = _batch(args.batch // world, args.height, args.width, seed=ranks.rank)
        times = []
        for _ in range(args.steps + 1):
            distributed.barrier(ranks)
            start = time.perf_counter()
            train_step(model, optimizer, local, params, parallel)
            distributed.barrier(ranks)
            times.append(time.perf_counter() - start)
        n_params = sum(p.numel() for p in model.parameters() if p.requires_grad)
        allreduce = float("nan")
        if ranks.enabled:
            buffer = torch.zeros(n_params)
            dist.all_reduce(buffer)  # warm-up
            start = time.perf_counter()
            for _ in range(3):
                dist.all_reduce(buffer)
            allreduce = (time.perf_counter() - start) / 3
        if ranks.is_main:
            step = statistics.median(times[1:])
            row = {"procs": world, "step_s": step, "samples_per_s": args.batch / step}
            row |= {"params": n_params, "allreduce_s": allreduce}
            print("RESULT " + json.dumps(row), flush=True)


def _run(procs: int, args: argparse.Namespace) -> dict:
    script = [str(Path(__file__).resolve()), "--worker", *_forwarded(args)]
    one = [sys.executable, *script]
    cmd = one if procs == 1 else distributed.torchrun_command(procs, script)
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True).stdout
    return json.loads(next(line for line in out.splitlines() if line.startswith("RESULT "))[7:])


def _forwarded(args: argparse.Namespace) -> list[str]:
    size = f"{args.height}x{args.width}"
    return ["--size", size, "--batch", str(args.batch), "--steps", str(args.steps)]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--procs", type=int, default=2, help="gloo processes to compare with 1")
    parser.add_argument("--size", default="64x80", help="HxW (params.yaml's train size)")
    parser.add_argument("--batch", type=int, default=4, help="global batch (train.batch_size)")
    parser.add_argument("--steps", type=int, default=4, help="timed steps after one warm-up")
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    args.height, args.width = (int(v) for v in args.size.split("x"))
    if args.worker:
        worker(args)
        return
    print(f"load average before: {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")
    one = _run(1, args)
    many = _run(args.procs, args)
    print(f"load average after: {os.getloadavg()[0]:.2f}")
    print(f"global batch {args.batch} at {args.size}, gloo on CPU, 1 thread per process")
    for row in (one, many):
        print(
            f"  {row['procs']} process(es): step {row['step_s']:.3f} s, "
            f"{row['samples_per_s']:.2f} samples/s"
        )
    print(f"  speed-up {many['samples_per_s'] / one['samples_per_s']:.2f}x with {args.procs}")
    n = one["params"]
    per_step = 2 * (args.procs - 1) / args.procs * 4 * n
    print(
        f"  trainable parameters {n:,} -> {4 * n / 1e6:.1f} MB of float32 gradients per step; "
        f"ring all-reduce traffic {per_step / 1e6:.1f} MB per process per step "
        f"(2(N-1)/N x 4P); one all-reduce of that buffer here: {many['allreduce_s']:.3f} s"
    )


if __name__ == "__main__":
    main()
