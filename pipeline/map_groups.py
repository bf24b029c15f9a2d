"""Map stage: cache every training/validation group of one scene type, mapped (paper Sec. IV).

``python pipeline/map_groups.py <processed_root> <out_dir> --scene indoor|outdoor``

Reads the processed layout's ``train_<scene>.txt`` and ``val_<scene>.txt`` sequences, maps every
group with ``mapping.method`` (default ``tctr_lde``: TCTR over the group, then CLAHE per frame
with ``mapping.clip_limit[scene]``) and writes ``<seq>.npy``, ``<seq>.index.npy`` and
``manifest.json`` into ``out_dir`` atomically (docs/architecture.md, "Mapping cache").
"""

from __future__ import annotations

import argparse
from pathlib import Path

from thermodepth.fileio import check_disjoint
from thermodepth.mapcache import write_cache
from thermodepth.params import SCENE_TYPES, load_params
from thermodepth.stage import run_stage


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("processed_root", type=Path, help="processed-layout root")
    parser.add_argument("out_dir", type=Path, help="cache folder (replaced on success)")
    parser.add_argument("--scene", required=True, choices=SCENE_TYPES)
    parser.add_argument("--params", type=Path, default=Path("params.yaml"))
    args = parser.parse_args()
    check_disjoint([args.out_dir], [args.params])
    params = load_params(args.params).mapping
    manifest = write_cache(args.processed_root, args.out_dir, args.scene, params)
    groups = sum(s["groups"] for s in manifest["sequences"].values())
    print(f"{args.out_dir}: {groups} groups from {len(manifest['sequences'])} sequences")


if __name__ == "__main__":
    run_stage(main)
