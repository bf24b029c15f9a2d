"""Synthesize stage: render the built-in synthetic raw-thermal dataset in the raw ViViD layout.

``python pipeline/synthesize.py <out_root>``

Every ViViD sequence name used by the splits plus ``synth.num_val_sequences`` validation-only
sequences per scene type, at ``synth.height`` × ``synth.width``; ``out_root`` is replaced only
on success (src/thermodepth/synth/dataset.py).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from thermodepth.fileio import check_disjoint
from thermodepth.params import load_params
from thermodepth.stage import run_stage
from thermodepth.synth import write_dataset


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out_root", type=Path, help="raw ViViD-layout root (replaced on success)")
    parser.add_argument("--params", type=Path, default=Path("params.yaml"))
    args = parser.parse_args()
    check_disjoint([args.out_root], [args.params])
    params = load_params(args.params).synth
    start = time.perf_counter()
    reports = write_dataset(args.out_root, params)
    seconds = time.perf_counter() - start
    frames = sum(r.frames for r in reports)
    print(
        f"{args.out_root}: {len(reports)} sequences, {frames} frames at "
        f"{params.height}x{params.width} in {seconds:.1f} s ({frames / seconds:.1f} frames/s, "
        f"{params.workers} workers)"
    )


if __name__ == "__main__":
    run_stage(main)
