"""Wall time of the test suite in one process against pytest-xdist workers (what `make test` does).

Why: the whole suite took 26.5 min in one process on a 2-core machine and CI's runs up to 33 min
(its limit is 30). Most of the suite's work is single-threaded (training subprocesses run one
thread, `train.threads`), so two workers can use both cores. The Makefile's ``TEST_WORKERS``
decides the pytest line (each file whole on one worker, so a file's module fixtures are built
once; the longest files first, tests/conftest.py ``LONGEST_FILES_FIRST``).

Each configuration is the make target itself, ``make -s TARGET TEST_WORKERS=0`` (one process)
and ``TEST_WORKERS=N``, the configurations alternating over ``--repeats`` rounds; a run that
fails stops the benchmark. The 1-minute load average is printed with each row. Ratios come from
this one run.

Usage: ``python benchmarks/bench_test_workers.py [--target test-fast] [--workers 2]
[--repeats 1]``; ``--target test`` times the whole suite (about 40 min on 2 cores).
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def timed_run(target: str, workers: int) -> tuple[float, str]:
    """Seconds ``make -s TARGET TEST_WORKERS=workers`` took and its last output line; exits if
    it failed."""
    cmd = ["make", "-s", target, f"TEST_WORKERS={workers}"]
    start = time.perf_counter()
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, check=False)
    seconds = time.perf_counter() - start
    lines = proc.stdout.strip().splitlines()
    summary = lines[-1] if lines else ""
    if proc.returncode != 0:
        sys.exit(f"error: {' '.join(cmd)} failed ({summary}):\n{proc.stdout[-3000:]}")
    return seconds, summary


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--target", choices=("test-fast", "test"), default="test-fast")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=1)
    args = parser.parse_args()
    if args.workers < 1 or args.repeats < 1:
        parser.error("--workers and --repeats must be at least 1")
    configs = (("one process", 0), (f"{args.workers} workers", args.workers))
    times: dict[str, list[float]] = {label: [] for label, _ in configs}
    print(f"make {args.target}")
    print(f"cores: {os.cpu_count()}")
    for round_ in range(args.repeats):
        for label, workers in configs:
            seconds, summary = timed_run(args.target, workers)
            times[label].append(seconds)
            load = os.getloadavg()[0]
            print(f"round {round_ + 1}  {label:>12}: {seconds:7.1f} s  load {load:.2f}  {summary}")
    one, many = (statistics.median(times[label]) for label, _ in configs)
    print(f"\nmedian: one process {one:.1f} s, {configs[1][0]} {many:.1f} s: {many / one:.2f}x")


if __name__ == "__main__":
    main()
