"""Eval-depth stage: Table I metrics of one scene type's test groups, and the qualitative figure.

``python pipeline/eval_depth.py <processed_root> <checkpoint_dir> --scene indoor|outdoor
--metrics metrics/depth_<scene>.json --figure docs/figures/depth_<scene>.png``

Loads ``<checkpoint_dir>/<eval.checkpoint>.pt``, predicts depth for every frame of the test
groups (``test_indoor_lit.txt``, ``test_indoor_dark.txt`` / ``test_outdoor_night.txt``), and
writes per-group Eigen metrics (median-scaled, capped at ``eval.max_depth[scene]``) with two
image-free baselines on the same images: constant depth and the layout prior (per-row median of
the GT of ``train_<scene>.txt``'s sequences; see ``thermodepth.evaluation.depth.evaluate_depth``).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from thermodepth.evaluation.depth import evaluate_depth
from thermodepth.fileio import check_disjoint
from thermodepth.metric_keys import CONSTANT, LAYOUT, OURS
from thermodepth.params import SCENE_TYPES, load_params
from thermodepth.stage import run_stage


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("processed_root", type=Path, help="processed-layout root")
    parser.add_argument("checkpoint_dir", type=Path, help="folder with best_depth.pt etc.")
    parser.add_argument("--scene", required=True, choices=SCENE_TYPES)
    parser.add_argument("--metrics", type=Path, required=True, help="metrics JSON to write")
    parser.add_argument("--figure", type=Path, required=True, help="qualitative figure PNG")
    parser.add_argument("--params", type=Path, default=Path("params.yaml"))
    args = parser.parse_args()
    check_disjoint(
        [args.metrics, args.figure], [args.processed_root, args.checkpoint_dir, args.params]
    )
    params = load_params(args.params)
    out = evaluate_depth(
        args.processed_root, args.checkpoint_dir, args.scene, params, args.metrics, args.figure
    )
    for group, res in out["groups"].items():
        if OURS in res:
            m = res[OURS]
            print(
                f"{group}: {res['n_images']} images  abs_rel {m['abs_rel']:.3f}  "
                f"rmse {m['rmse']:.3f}  a1 {m['a1']:.3f}  ratio {m['ratio_median']:.3f}"
                f"±{m['ratio_std']:.3f}  (abs_rel layout prior {res[LAYOUT]['abs_rel']:.3f}, "
                f"constant {res[CONSTANT]['abs_rel']:.3f})"
            )
        else:
            print(f"{group}: no test images")


if __name__ == "__main__":
    run_stage(main)
