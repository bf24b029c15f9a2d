"""Synth-figure stage: the overview figure of the synthetic source.

``python pipeline/synth_figure.py <out.png> [--params params.yaml]``
(dvc.yaml: ``docs/figures/synth_overview.png``)

Raw, per-frame-normalized and heat-map views next to GT depth, plus the raw histogram, for a few
sequences per scene type, rendered in memory from params ``synth``
(``thermodepth.synth.figure.make_overview_figure``).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from thermodepth.fileio import check_disjoint
from thermodepth.params import load_params
from thermodepth.stage import run_stage
from thermodepth.synth.figure import make_overview_figure


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path, help="figure PNG to write")
    parser.add_argument("--params", type=Path, default=Path("params.yaml"))
    args = parser.parse_args()
    check_disjoint([args.out], [args.params])
    print(f"wrote {make_overview_figure(args.out, load_params(args.params).synth)}")


if __name__ == "__main__":
    run_stage(main)
