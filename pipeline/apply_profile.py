"""Apply a params profile overlay: ``python pipeline/apply_profile.py profiles/X.yaml``.

Writes the merged, validated result to params.yaml (or ``--out``). Comments of params.yaml are not
kept in the output; use ``--out`` to write a copy instead of editing the documented file in place.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import yaml

from thermodepth.config import apply_overlay, load_yaml_file
from thermodepth.fileio import write_text
from thermodepth.params import params_from_dict
from thermodepth.stage import run_stage


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("profile", type=Path, help="overlay YAML (e.g. profiles/paper.yaml)")
    parser.add_argument("--params", type=Path, default=Path("params.yaml"))
    parser.add_argument("--out", type=Path, default=None, help="default: overwrite --params")
    args = parser.parse_args()
    base = load_yaml_file(args.params, "params file")
    overlay = load_yaml_file(args.profile, "profile") or {}
    merged = apply_overlay(base, overlay)
    params_from_dict(merged, source=str(args.profile))  # validate before writing
    write_text(args.out or args.params, yaml.safe_dump(merged, sort_keys=False))


if __name__ == "__main__":
    run_stage(main)
