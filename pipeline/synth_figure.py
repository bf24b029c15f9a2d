"""Overview figure of the synthetic source: ``python pipeline/synth_figure.py <out.png>``.

Raw, per-frame-normalized and heat-map views next to GT depth, plus the raw histogram, for a few
sequences per scene type (src/thermodepth/synth/figure.py). Default output:
docs/figures/synth_overview.png.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from thermodepth.params import load_params
from thermodepth.stage import run_stage
from thermodepth.synth.figure import make_overview_figure


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "out", type=Path, nargs="?", default=Path("docs/figures/synth_overview.png")
    )
    parser.add_argument("--params", type=Path, default=Path("params.yaml"))
    parser.add_argument("--frames", type=int, default=40, help="frames rendered per sequence")
    args = parser.parse_args()
    out = make_overview_figure(args.out, load_params(args.params).synth, num_frames=args.frames)
    print(f"wrote {out}")


if __name__ == "__main__":
    run_stage(main)
