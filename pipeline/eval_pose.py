"""Eval-pose stage: Table II ATE/RE of one scene type's pose sequences, and trajectory plots.

``python pipeline/eval_pose.py <processed_root> <checkpoint_dir> --scene indoor|outdoor
--metrics metrics/pose_<scene>.json --figure docs/figures/trajectory_<scene>.png``

Loads ``<checkpoint_dir>/<eval.pose_checkpoint>.pt``, evaluates ``eval.pose_snippet``-frame
snippets (SfMLearner) over each of the paper's Table II sequences present in
``test_<scene>.txt``, with a static camera and a constant-velocity model (the mean step of
``train_<scene>.txt``'s GT) on the same snippets, and integrates/aligns the full trajectories (see
``thermodepth.evaluation.pose.evaluate_pose``).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from thermodepth.evaluation.pose import evaluate_pose
from thermodepth.fileio import check_disjoint
from thermodepth.params import SCENE_TYPES, load_params
from thermodepth.stage import run_stage


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("processed_root", type=Path, help="processed-layout root")
    parser.add_argument("checkpoint_dir", type=Path, help="folder with best_pose.pt etc.")
    parser.add_argument("--scene", required=True, choices=SCENE_TYPES)
    parser.add_argument("--metrics", type=Path, required=True, help="metrics JSON to write")
    parser.add_argument("--figure", type=Path, required=True, help="trajectory figure PNG")
    parser.add_argument("--params", type=Path, default=Path("params.yaml"))
    args = parser.parse_args()
    check_disjoint(
        [args.metrics, args.figure], [args.processed_root, args.checkpoint_dir, args.params]
    )
    params = load_params(args.params)
    out = evaluate_pose(
        args.processed_root, args.checkpoint_dir, args.scene, params, args.metrics, args.figure
    )
    for name, s in out["sequences"].items():
        print(
            f"{name}: {s['n_snippets']} snippets  ATE {s['ate_mean']:.4f}±{s['ate_std']:.4f}  "
            f"RE {s['re_mean']:.4f}±{s['re_std']:.4f}  negative scale "
            f"{100 * s['negative_scale_fraction']:.0f}%  traj RMSE sim3 "
            f"{s['trajectory_rmse_sim3']:.3f} m"
        )
        for base, b in s["baselines"].items():
            print(f"    {base}: ATE {b['ate_mean']:.4f}  RE {b['re_mean']:.4f}")


if __name__ == "__main__":
    run_stage(main)
