"""The one process pool of the pipeline: stages that work per sequence (synthesize, extract,
map) run their jobs through :func:`run_jobs`."""

from __future__ import annotations

import multiprocessing
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from typing import TypeVar

import cv2
from tqdm import tqdm

J = TypeVar("J")
R = TypeVar("R")


def _init_worker() -> None:
    # One OpenCV / torch thread per worker process: the processes already use every core.
    cv2.setNumThreads(1)


def run_jobs(
    fn: Callable[[J], R],
    jobs: Sequence[J],
    workers: int,
    desc: str,
    unit: str = "seq",
) -> list[R]:
    """``[fn(job) for job in jobs]`` with a progress bar, in ``workers`` processes when > 1.

    Results come back in job order. Worker processes are *spawned*, never forked: a fork of a
    process that already runs OpenCV/BLAS threads can deadlock (seen in the test suite). The
    first failure cancels the jobs that have not started and waits for the running ones, so no
    worker still writes into a temporary output directory when the caller removes it.
    ``fn`` and the jobs must be picklable (module-level function, plain data).
    """
    results: dict[int, R] = {}
    with tqdm(total=len(jobs), desc=desc, unit=unit) as bar:
        if workers <= 1 or len(jobs) <= 1:
            for i, job in enumerate(jobs):
                results[i] = fn(job)
                bar.update()
            return [results[i] for i in range(len(jobs))]
        ctx = multiprocessing.get_context("spawn")
        pool = ProcessPoolExecutor(
            max_workers=min(workers, len(jobs)), mp_context=ctx, initializer=_init_worker
        )
        try:
            futures = {pool.submit(fn, job): i for i, job in enumerate(jobs)}
            for fut in as_completed(futures):
                results[futures[fut]] = fut.result()
                bar.update()
        finally:
            pool.shutdown(wait=True, cancel_futures=True)
    return [results[i] for i in range(len(jobs))]
