"""Body of the ``eval_pose`` stage (the paper's Table II).

5-frame snippets (stride 1, SfMLearner) over each of the paper's pose sequences
(:data:`thermodepth.vivid.POSE_SEQUENCES`), ATE/RE mean ± std and the share of snippets whose
least-squares ATE scale is negative (their ATE was bought by flipping the prediction); the same
for a static camera and a constant-velocity model (the training split's mean step,
:func:`thermodepth.predict.pose_baseline_steps`) on the same snippets; the full trajectory
integrated from consecutive relative poses and aligned to GT by scale and by Umeyama Sim(3),
plotted.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from thermodepth import tracking
from thermodepth.camera import scale_intrinsics
from thermodepth.config import flatten
from thermodepth.data.layout import read_split
from thermodepth.data.processed import ProcessedSequence, load_sequence, load_split
from thermodepth.data.splits import known_sequence
from thermodepth.evaluation.common import load_evaluated, method_info, run_params
from thermodepth.evaluation.two_view import mapped_pair_poses
from thermodepth.fileio import write_json
from thermodepth.mapping import GroupMapping
from thermodepth.metric_keys import ALIGNMENT_CV, CONSTANT_VELOCITY, ORB_ESSENTIAL
from thermodepth.metrics import align_trajectory, rotation_angle, snippet_summary
from thermodepth.params import Params
from thermodepth.predict import (
    chain_relative_poses,
    consecutive_input_chunks,
    consecutive_relative_poses,
    constant_relative_poses,
    pose_baseline_steps,
    poses_relative_to_first,
    resolve_device,
    snippet_pairs,
)
from thermodepth.rotation_alignment import estimate_rotation
from thermodepth.vivid import POSE_LABELS, POSE_SEQUENCES
from thermodepth.viz import TrajectoryPanel, save_trajectory_figure


@torch.no_grad()
def alignment_relative_poses(
    raws: np.ndarray,
    params: Params,
    K: np.ndarray,
    translation: np.ndarray,
    batch_size: int = 8,
    device: torch.device | str = "cpu",
) -> np.ndarray:
    """The ``alignment_cv`` baseline: ``(i+1)_T_i = [R_est | translation]`` for consecutive frames.

    ``R_est`` is :func:`~thermodepth.rotation_alignment.estimate_rotation` of the frames as the
    model sees them (:func:`~thermodepth.predict.consecutive_input_chunks` at ``train.height ×
    width`` with the checkpoint's input normalization, ``K`` scaled to that size): the rotation that
    ``model.pose_prior: rotation_from_alignment`` composes with the network's translation. With
    the training split's mean translation instead, the baseline says what the pose network's
    translation adds beyond a constant step.

    Args:
        raws: ``[N, H, W]`` uint16 raw frames in time order, ``N >= 2``.
        params: the checkpoint's params (resolution, input normalization and units).
        K: ``[3, 3]`` intrinsics at ``H × W``.
        translation: ``[3]`` translation of every step (``(i+1)_t_i``, metres).
        device: where the alignment runs (the evaluated model's: at 256×320 and 6 levels it
            costs ~0.13 s a pair on one CPU thread).

    Returns:
        float64 ``[N − 1, 4, 4]``.
    """
    if len(raws) < 2:
        raise ValueError(f"alignment_relative_poses: need >= 2 frames, got {len(raws)}")
    translation = np.asarray(translation, dtype=np.float64)
    if translation.shape != (3,):
        raise ValueError(f"alignment_relative_poses: translation [3], got {translation.shape}")
    size = (params.train.height, params.train.width)
    K_model = torch.from_numpy(scale_intrinsics(K, raws.shape[1:], size)).float().to(device)
    rotations = []
    for chunk in consecutive_input_chunks(raws, params, batch_size):
        imgs = torch.from_numpy(chunk).to(device)
        pairs_K = K_model.expand(len(imgs) - 1, 3, 3)
        rotation = estimate_rotation(
            imgs[:-1], imgs[1:], pairs_K, levels=params.model.alignment_levels
        )
        rotations.append(rotation.double().cpu().numpy())
    out = np.tile(np.eye(4), (len(raws) - 1, 1, 1))
    out[:, :3, :3] = np.concatenate(rotations)
    out[:, :3, 3] = translation
    return out


def _sequence_pose(
    model: Any,
    seq: ProcessedSequence,
    model_params: Params,
    scene: str,
    snippet: int,
    batch_size: int,
    baseline_steps: dict[str, np.ndarray],
) -> tuple[dict[str, Any], TrajectoryPanel]:
    """Snippet ATE/RE (ours and the baselines') and full-trajectory errors of one sequence."""
    raws = seq.thermal_stack()
    relative = consecutive_relative_poses(
        model, raws, model_params, batch_size, progress=True, K=seq.K
    )
    ours = snippet_summary(snippet_pairs(seq.poses, relative, snippet))
    baselines = {
        name: snippet_summary(
            snippet_pairs(seq.poses, constant_relative_poses(step, len(seq)), snippet)
        )
        for name, step in baseline_steps.items()
    }
    step = baseline_steps[CONSTANT_VELOCITY][:3, 3]
    device = next(model.parameters()).device
    aligned = alignment_relative_poses(raws, model_params, seq.K, step, batch_size, device)
    baselines[ALIGNMENT_CV] = snippet_summary(snippet_pairs(seq.poses, aligned, snippet))
    # the classical row: each consecutive pair mapped by the model's own mapping, at the
    # processed resolution
    mapper = GroupMapping.from_params(model_params.mapping, scene)
    two_view = mapped_pair_poses(raws, seq.K, mapper)
    baselines[ORB_ESSENTIAL] = {
        **snippet_summary(snippet_pairs(seq.poses, two_view.relative, snippet)),
        "failed_fraction": two_view.failed_fraction,
    }
    gt_xyz = poses_relative_to_first(seq.poses)[:, :, 3]
    pred_xyz = chain_relative_poses(relative)[:, :3, 3]
    aligned_scale, rmse_scale = align_trajectory(gt_xyz, pred_xyz, "scale")
    aligned_sim3, rmse_sim3 = align_trajectory(gt_xyz, pred_xyz, "sim3")
    result = {
        "label": POSE_LABELS.get(seq.name, seq.name),
        "n_frames": len(seq),
        # n_snippets, ate/re mean and (population, as upstream's errors.std(0)) std,
        # ate_nonneg_mean, negative_scale_fraction
        **ours,
        "baselines": baselines,
        "trajectory_rmse_scale": rmse_scale,
        "trajectory_rmse_sim3": rmse_sim3,
        "trajectory_length": float(np.sum(np.linalg.norm(np.diff(gt_xyz, axis=0), axis=1))),
    }
    panel = TrajectoryPanel(seq.name, gt_xyz, {"scale": aligned_scale, "sim3": aligned_sim3})
    return result, panel


def _skipped(
    scene: str, reason: str, without_gt: list[str], metrics_path: str | Path
) -> dict[str, Any]:
    """The metrics of a pose evaluation with nothing to score: why, and no numbers."""
    print(f"eval_pose {scene}: pose evaluation skipped ({reason})")
    out: dict[str, Any] = {
        "scene": scene,
        "skipped": reason,
        "without_gt": without_gt,
        "sequences": {},
    }
    write_json(metrics_path, out)
    return out


def evaluate_pose(
    processed_root: str | Path,
    checkpoint_dir: str | Path,
    scene: str,
    params: Params,
    metrics_path: str | Path,
    figure_path: str | Path,
) -> dict[str, Any]:
    """Stage ``eval_pose@<scene>``: Table II metrics JSON and the trajectory figure.

    Returns the metrics dict written to ``metrics_path``::

        {"scene", "checkpoint", "epoch", "method", "snippet",
         "constant_velocity_step": {"matrix", "translation_norm", "rotation_angle",
                                    "train_sequences"},
         "sequences": {"<seq>": {"label", "n_frames", "n_snippets", "ate_mean", "ate_std",
                                 "re_mean", "re_std", "ate_nonneg_mean",
                                 "negative_scale_fraction",
                                 "baselines": {"static": {n_snippets, ate_mean, ..., re_mean,
                                                          ...},
                                               "constant_velocity": {...},
                                               "alignment_cv": {...},
                                               "orb_essential": {..., "failed_fraction"}},
                                 "trajectory_rmse_scale", "trajectory_rmse_sim3",
                                 "trajectory_length"}}}

    The constant-velocity step is the mean consecutive-frame GT motion of
    ``<processed_root>/train_<scene>.txt``'s sequences.
    """
    root = Path(processed_root)
    if scene not in POSE_SEQUENCES:
        raise ValueError(f"eval_pose: unknown scene type {scene!r}")
    tested = read_split(root, "test", scene)
    names = [n for n in POSE_SEQUENCES[scene] if n in tested]
    if not names and tested and not any(known_sequence(n) for n in tested):
        # another dataset (extract.format ms2, ...): Table II's sequences are ViViD's, so
        # every test sequence is evaluated
        names = list(tested)
    if not names and not tested:
        skipped = f"test_{scene}.txt lists no sequence"
        return _skipped(scene, skipped, [], metrics_path)
    if not names:
        raise ValueError(
            f"{root}: none of Table II's {scene} sequences ({', '.join(POSE_SEQUENCES[scene])}) "
            f"is in test_{scene}.txt"
        )
    # Sequences without GT poses (extract.format folder, vividpp) are skipped, saying so.
    listed = [load_sequence(root, name) for name in names]
    without_gt = [s.name for s in listed if not s.has_poses]
    if without_gt:
        print(f"eval_pose {scene}: no GT poses, skipped: {', '.join(without_gt)}")
    names = [s.name for s in listed if s.has_poses]
    if not names:
        return _skipped(scene, f"no test_{scene} sequence with GT poses", without_gt, metrics_path)
    snippet = params.eval.pose_snippet
    device = resolve_device(params.eval.device)
    model, model_params, epoch, evaluated = load_evaluated(
        checkpoint_dir, params.eval.pose_checkpoint, device
    )
    train_seqs = load_split(root, "train", scene)
    lacking = next((s for s in train_seqs if not s.has_poses), None)
    if lacking is not None:
        raise ValueError(
            f"{lacking.path}: training sequence without GT poses; the constant-velocity "
            "baseline needs the GT poses of every training sequence"
        )
    steps = pose_baseline_steps([s.poses for s in train_seqs])
    velocity = steps[CONSTANT_VELOCITY]
    out: dict[str, Any] = {
        "scene": scene,
        "checkpoint": params.eval.pose_checkpoint,
        "epoch": epoch,
        "method": method_info(model_params),
        "snippet": snippet,
        "constant_velocity_step": {  # (i+1)_T_i, the convention of the network's output
            "matrix": velocity.tolist(),
            "translation_norm": float(np.linalg.norm(velocity[:3, 3])),
            "rotation_angle": rotation_angle(velocity[:3, :3]),
            "train_sequences": [s.name for s in train_seqs],
        },
        "sequences": {},
    }
    if without_gt:
        out["without_gt"] = without_gt
    panels = []
    for name in tqdm(names, desc=f"eval_pose {scene}", unit="seq"):
        seq = load_sequence(root, name)
        if len(seq) < snippet:
            raise ValueError(
                f"{seq.path}: {len(seq)} frames, fewer than one {snippet}-frame snippet"
            )
        result, panel = _sequence_pose(
            model, seq, model_params, scene, snippet, params.eval.batch_size, steps
        )
        out["sequences"][name] = result
        panels.append(panel)
    write_json(metrics_path, out)
    title = f"{scene}: trajectories, GT vs. prediction aligned by scale / Sim(3)"
    figure = save_trajectory_figure(panels, figure_path, title)
    flat = {
        f"test.{name}.{k}": float(v)
        for name, res in out["sequences"].items()
        for k, v in flatten(res).items()
        if k != "label"
    }
    files = [Path(metrics_path), figure]
    tracking.log_eval_run(
        scene, "eval_pose", run_params(params, out), flat, files,
        evaluated.name, evaluated.sha256, evaluated.stored_run_id,
    )  # fmt: skip
    return out
