"""Extract stage: raw ViViD layout (or an already-processed ViViD root) → processed layout.

``python pipeline/extract.py <raw_root> <out_dir>``

Resizes thermal frames to ``extract.height`` × ``extract.width`` (intrinsics scaled, GT depth
carried by masked nearest resampling), keeps frames by upstream's cumulative-speed rule, writes the
train/val/test split lists of ``extract.protocol`` and ``manifest.json``; every input is validated
and ``out_dir`` is replaced only on success (src/thermodepth/data/extract.py).
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from thermodepth.data.extract import extract
from thermodepth.fileio import check_disjoint
from thermodepth.params import load_params
from thermodepth.stage import run_stage


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("raw_root", type=Path, help="raw ViViD-layout root (or a processed root)")
    parser.add_argument("out_dir", type=Path, help="processed-layout root (replaced on success)")
    parser.add_argument("--params", type=Path, default=Path("params.yaml"))
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING, format="warning: %(message)s")
    check_disjoint([args.out_dir], [args.params])
    params = load_params(args.params).extract
    manifest = extract(args.raw_root, args.out_dir, params)
    seqs = manifest["sequences"]
    kept = sum(s["kept_frames"] for s in seqs.values())
    total = sum(s["source_frames"] for s in seqs.values())
    print(f"{args.out_dir}: {len(seqs)} sequences, {kept} of {total} frames kept")


if __name__ == "__main__":
    run_stage(main)
