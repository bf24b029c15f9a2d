"""Benchmark of the synthetic source: frames/s per scene type and where the time goes.

``python benchmarks/bench_synth.py [--frames N] [--full]``

Single process, one thread (``cv2.setNumThreads(1)``), default ``params.yaml`` resolution:

1. per sequence kind (indoor lit / dark, outdoor day / night): frames/s of rendering alone
   (ray casting + shading + sensor) and of rendering plus writing the frame (PNG + .npy), in
   wall time and in CPU time of this process (the CPU figure is what a free core would do;
   the machine is shared, so wall time can be worse);
2. the split of one frame's time between ray casting, thermal shading and the sensor model;
3. ``--full``: :func:`write_dataset` of the whole default dataset (``synth.workers`` processes)
   into a temporary folder, its wall time and frames/s.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from thermodepth.params import load_params
from thermodepth.synth import default_sequence_names, parse_sequence, plan_sequence, write_dataset
from thermodepth.synth.radiometry import temperature_to_counts
from thermodepth.synth.render import _cast, _shade, camera_rays, iter_frames
from thermodepth.synth.sensor import expose

KINDS = (
    ("indoor lit", "indoor_robust_global"),
    ("indoor dark", "indoor_aggresive_dark"),
    ("outdoor day", "outdoor_robust_day1"),
    ("outdoor night", "outdoor_robust_night1"),
)


def _clock() -> tuple[float, float]:
    return time.perf_counter(), time.process_time()


def bench_kind(name: str, frames: int, out: Path) -> tuple[float, float, float, float]:
    """(render fps wall, render fps cpu, render+write fps wall, render+write fps cpu)."""
    params = load_params().synth
    plan = plan_sequence(name, params, frames)
    w0, c0 = _clock()
    for _ in iter_frames(plan):
        pass
    w1, c1 = _clock()
    for i, (raw, depth, _) in enumerate(iter_frames(plan)):
        cv2.imwrite(str(out / f"{i:06d}.png"), raw)
        np.save(out / f"{i:06d}.npy", depth)
    w2, c2 = _clock()
    return frames / (w1 - w0), frames / (c1 - c0), frames / (w2 - w1), frames / (c2 - c1)


def split_frame(name: str, repeats: int = 5) -> tuple[float, float, float]:
    """Best-of-``repeats`` milliseconds of (cast, shade, sensor) for one frame."""
    params = load_params().synth
    plan = plan_sequence(name, params, 1)
    rays = camera_rays(plan.K, plan.shape)
    pose = plan.poses[0]
    R, o = pose[:, :3], pose[:, 3]
    r32 = R.astype(np.float32)
    dirs = [r32[a, 0] * rays[0] + r32[a, 1] * rays[1] + r32[a, 2] for a in range(3)]
    best = [np.inf, np.inf, np.inf]
    for _ in range(repeats):
        t0 = time.perf_counter()
        t, ids = _cast(plan.scene, R, o, plan.K, dirs)
        t1 = time.perf_counter()
        temp = _shade(plan.scene, R, o, plan.K, dirs, t, ids)
        t2 = time.perf_counter()
        expose(temperature_to_counts(temp), plan.sensor, 0.0, np.random.default_rng(0))
        t3 = time.perf_counter()
        best = [min(b, x) for b, x in zip(best, (t1 - t0, t2 - t1, t3 - t2), strict=True)]
    return best[0] * 1e3, best[1] * 1e3, best[2] * 1e3


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=20, help="frames per sequence kind")
    parser.add_argument("--full", action="store_true", help="also time the full default dataset")
    args = parser.parse_args()
    cv2.setNumThreads(1)
    params = load_params().synth
    print(f"resolution {params.height}x{params.width}, {args.frames} frames per kind, 1 process")
    print(f"{'kind':<14}{'render wall':>12}{'render cpu':>12}{'+write wall':>12}{'+write cpu':>12}")
    cpu_rates = []
    with tempfile.TemporaryDirectory() as tmp:
        for label, name in KINDS:
            rw, rc, ww, wc = bench_kind(name, args.frames, Path(tmp))
            cpu_rates.append(wc)
            print(f"{label:<14}{rw:>9.1f} f/s{rc:>9.1f} f/s{ww:>9.1f} f/s{wc:>9.1f} f/s")
    for label, name in (KINDS[0], KINDS[3]):
        cast, shade, sensor = split_frame(name)
        total = cast + shade + sensor
        print(
            f"{label}: one frame {total:.1f} ms = cast {cast:.1f} ({cast / total:.0%}) + shade "
            f"{shade:.1f} ({shade / total:.0%}) + sensor {sensor:.1f} ({sensor / total:.0%})"
        )
    names = default_sequence_names(params.num_val_sequences)
    n_frames = sum(params.frames_per_sequence[parse_sequence(n).scene] for n in names)
    est = n_frames / (np.mean(cpu_rates) * params.workers)
    print(
        f"default dataset: {len(names)} sequences, {n_frames} frames; estimate on "
        f"{params.workers} free cores from CPU rates: {est:.1f} s"
    )
    if args.full:
        with tempfile.TemporaryDirectory() as tmp:
            w0 = time.perf_counter()
            write_dataset(Path(tmp) / "raw", params)
            wall = time.perf_counter() - w0
        print(f"full write_dataset: {wall:.1f} s wall, {n_frames / wall:.1f} frames/s")


if __name__ == "__main__":
    main()
