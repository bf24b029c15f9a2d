"""Apply a params profile overlay: ``python tools/apply_profile.py profiles/X.yaml``.

Writes the merged, validated result to params.yaml (or ``--out``). Comments of params.yaml are not
kept in the output; use ``--out`` to write a copy instead of editing the documented file in place.

``--exp-args`` instead prints the profile as ``dvc exp run`` arguments (``-S key=value``, shell
quoted) after validating the merge, so a profile runs as a DVC experiment and params.yaml stays as
committed::

    dvc exp run -n paper $(python tools/apply_profile.py profiles/paper.yaml --exp-args)
"""

from __future__ import annotations

import argparse
import shlex
from pathlib import Path

import yaml

from thermodepth.config import apply_overlay, load_yaml_file, set_param_args
from thermodepth.fileio import write_text
from thermodepth.params import params_from_dict
from thermodepth.stage import run_stage


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("profile", type=Path, help="overlay YAML (e.g. profiles/paper.yaml)")
    parser.add_argument("--params", type=Path, default=Path("params.yaml"))
    parser.add_argument("--out", type=Path, default=None, help="default: overwrite --params")
    parser.add_argument(
        "--exp-args", action="store_true", help="print `dvc exp run -S` arguments, write nothing"
    )
    args = parser.parse_args()
    base = load_yaml_file(args.params, "params file")
    overlay = load_yaml_file(args.profile, "profile") or {}
    merged = apply_overlay(base, overlay)
    params_from_dict(merged, source=str(args.profile))  # validate before writing
    if args.exp_args:
        print(" ".join(shlex.quote(a) for a in set_param_args(overlay)))
        return
    write_text(args.out or args.params, yaml.safe_dump(merged, sort_keys=False))


if __name__ == "__main__":
    run_stage(main)
