"""Training step time vs. intra-op threads, on an idle and on a loaded machine.

Why: on the shared 2-core machine PyTorch's default (one intra-op thread per core) ran the train
step 9.5x slower when other processes competed for the cores; a fixed ``train.threads`` also keeps
results identical from one machine to the next (float reductions split over threads sum in a
different order). This measures the choice.

Each configuration runs in its own subprocess (thread pools and ``OMP_WAIT_POLICY`` are fixed at
process start): ``threads`` intra-op threads via ``torch.set_num_threads`` (what the train stage
does with ``train.threads``), optionally ``OMP_WAIT_POLICY=PASSIVE`` (idle OpenMP threads sleep
instead of spinning). "loaded" = the benchmark starts ``--competitors`` CPU-bound busy-loop
processes for the duration of the run and stops them afterwards. A run is the median over
``--steps`` training steps (``thermodepth.training.loop.train_step``: the default model and loss,
batch ``--batch``) after one warm-up step, cut short after ``--max-seconds``.
"Idle" is only as idle as the machine is: the 1-minute load average is printed with each row.
Ratios come from this one run.

Usage: ``python benchmarks/bench_threads.py [--size 128x160] [--steps 4] [--competitors 1]``
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time

import torch

from thermodepth.models import DepthPoseNet
from thermodepth.params import load_params
from thermodepth.training.loop import train_step

# (label, threads, OMP_WAIT_POLICY or None)
CONFIGS = (
    ("1 thread", 1, None),
    ("2 threads", 2, None),
    ("2 threads, PASSIVE", 2, "PASSIVE"),
)
_BUSY_LOOP = "while True:\n    pass\n"


def run_child(threads: int, height: int, width: int, batch: int, steps: int, cap: float) -> dict:
    """Time training steps in this process (after one warm-up step)."""
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    params = load_params()
    model = DepthPoseNet(params.model).train()
    optimizer = torch.optim.Adam(model.parameters(), lr=params.train.lr)
    f = 0.8 * width
    K = torch.tensor([[f, 0.0, (width - 1) / 2], [0.0, f, (height - 1) / 2], [0.0, 0.0, 1.0]])
    batch_ = {
        "inputs": torch.randn(batch, 3, 1, height, width),
        "images": torch.rand(batch, 3, 1, height, width),
        "K": K.expand(batch, 3, 3).contiguous(),
    }
    times: list[float] = []
    start_all = time.perf_counter()
    for i in range(steps + 1):
        start = time.perf_counter()
        train_step(model, optimizer, batch_, params)
        if i > 0:  # step 0: warm-up (allocator, Adam state)
            times.append(time.perf_counter() - start)
        if time.perf_counter() - start_all > cap and times:
            break
    return {"step_s": statistics.median(times), "steps": len(times)}


def _measure(label: str, threads: int, policy: str | None, args: argparse.Namespace) -> dict:
    env = dict(os.environ)
    env.pop("OMP_WAIT_POLICY", None)
    env["OMP_NUM_THREADS"] = str(threads)  # the pool's size at start-up, as set_num_threads
    if policy:
        env["OMP_WAIT_POLICY"] = policy
    cmd = [sys.executable, __file__, "--child", str(threads), "--size", args.size,
           "--batch", str(args.batch), "--steps", str(args.steps),
           "--max-seconds", str(args.max_seconds)]  # fmt: skip
    out = subprocess.run(cmd, check=True, capture_output=True, text=True, env=env).stdout
    return json.loads(out.strip().splitlines()[-1])


def _start_competitors(n: int) -> list[subprocess.Popen]:
    procs = [subprocess.Popen([sys.executable, "-c", _BUSY_LOOP]) for _ in range(n)]
    time.sleep(0.5)  # let them reach the loop
    return procs


def _stop(procs: list[subprocess.Popen]) -> None:
    for p in procs:
        p.kill()
    for p in procs:
        p.wait()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    parser.add_argument("--size", default="128x160", help="HxW of the training step")
    parser.add_argument("--batch", type=int, default=4)
    parser.add_argument("--steps", type=int, default=4, help="timed steps after one warm-up")
    parser.add_argument("--max-seconds", type=float, default=8.0, help="cap per run")
    parser.add_argument("--competitors", type=int, default=1, help="busy loops when loaded")
    parser.add_argument("--child", type=int, metavar="THREADS", help=argparse.SUPPRESS)
    args = parser.parse_args()
    h, w = (int(x) for x in args.size.split("x"))
    if args.child is not None:
        out = run_child(args.child, h, w, args.batch, args.steps, args.max_seconds)
        print(json.dumps(out))
        return

    print(f"train_step {args.size}, batch {args.batch}, median of <= {args.steps} steps; "
          f"{os.cpu_count()} CPUs; loaded = {args.competitors} busy-loop process(es)")  # fmt: skip
    print(f"{'config':>20} {'idle s':>8} {'loaded s':>9} {'loaded/idle':>12} {'load1':>6}")
    rows = {}
    for label, threads, policy in CONFIGS:
        load_idle = os.getloadavg()[0]
        idle = _measure(label, threads, policy, args)
        procs = _start_competitors(args.competitors)
        try:
            loaded = _measure(label, threads, policy, args)
        finally:
            _stop(procs)
        rows[label] = (idle["step_s"], loaded["step_s"])
        print(f"{label:>20} {idle['step_s']:8.3f} {loaded['step_s']:9.3f} "
              f"{loaded['step_s'] / idle['step_s']:11.2f}x {load_idle:6.2f}")  # fmt: skip
    one_idle, one_loaded = rows["1 thread"]
    print("relative to 1 thread (same machine state):")
    for label, (idle, loaded) in rows.items():
        print(f"{label:>20} idle {idle / one_idle:5.2f}x  loaded {loaded / one_loaded:5.2f}x")


if __name__ == "__main__":
    main()
