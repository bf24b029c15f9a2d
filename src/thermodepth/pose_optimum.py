"""Where the training loss puts the translation, given the rotation: a diagnostic of the pose prior.

``python tools/pose_optimum.py --scene indoor [--checkpoint checkpoints/indoor/best_depth.pt]``
(docs/training.md "The translation", item 7). The 5-frame ATE scores the translation's
*direction* (the snippet's least-squares scale takes out its length). This module measures where
the training loss's minimum puts the translation, against the mean step (the constant-velocity
baseline): under a pose prior whose minimum is no closer to GT than the mean step, the loss gives
the network no reason to learn a better direction than constant velocity's.

For every ``stride``-th group of a split (the map stage's groups: target in the middle, the
references ``mapping.interval`` frames away), at the training resolution, with the training's
own loss images and network inputs (:meth:`GroupDataset.from_params
<thermodepth.training.dataset.GroupDataset.from_params>`, augmentation off) and its own loss
(:func:`~thermodepth.losses.pair_losses`' ``L_rec + lambda_gc · L_gc``, the ``loss`` section as
configured), the pose of each reference is fitted by L-BFGS from the training split's mean step
at the same frame offset (:func:`mean_steps`) with the rotation taken from one of
:data:`ROTATION_SOURCES`:

* ``gt_rotation``: the GT rotation, fixed; the translation is fitted (what a perfect rotation
  would let the loss find);
* ``alignment``: :func:`~thermodepth.rotation_alignment.estimate_rotation` of the two network
  inputs, fixed; the translation is fitted. This is the rotation ``model.pose_prior:
  rotation_from_alignment`` (the default) gives the network, so this is the translation the
  default's network is trained towards;
* ``free``: all six, started from the alignment's rotation (what ``pose_prior:
  rotation_alignment``, a residual rotation, or ``none`` let the loss reach).

The depth is the GT (``depth: gt``; pixels without GT take the layout prior, median-scaled to the
frame's GT as the depth baseline is) or, with a model, the model's own depth median-scaled to the
frame's GT (``depth: model``; what the loss sees during training). Measured, per pair: the angle
between each fitted translation and the GT translation, beside the mean step's own angle
(``mean_step``); the geodesic rotation error of the alignment and of the free fit. Summaries are
medians and means over the pairs (:func:`summarize`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import torch

from thermodepth.data.processed import ProcessedSequence
from thermodepth.geometry import mat2pose_vec, pose_vec2mat
from thermodepth.losses import loss_image, pair_losses
from thermodepth.mapcache import MappingCache
from thermodepth.measured_groups import measured_groups, median_scaled_frames
from thermodepth.metrics import mean_rigid_motion
from thermodepth.models import DepthPoseNet
from thermodepth.params import LossParams, Params
from thermodepth.predict import depth_from_inputs, gt_relative_poses
from thermodepth.rotation_alignment import ALIGN_LEVELS, AlignmentLevels, estimate_rotation
from thermodepth.training.dataset import GroupDataset
from thermodepth.viz import save_figure

ROTATION_SOURCES: tuple[str, ...] = ("gt_rotation", "alignment", "free")
ANGLES: tuple[str, ...] = ("mean_step", *ROTATION_SOURCES)  # the translation angles measured
ROTATION_ERRORS: tuple[str, ...] = ("alignment", "free")  # the rotation errors measured
FIT_ITERATIONS = 150  # L-BFGS iterations per fit (its tolerance stops it earlier; measured on
# indoor val pairs: the free 6-DoF fit moved up to 17° between 40 and 150, not at all to 400)


def translation_angle(t: np.ndarray, t_gt: np.ndarray) -> float:
    """Angle in degrees between two ``[3]`` translations (NaN when either is zero)."""
    na, nb = np.linalg.norm(t), np.linalg.norm(t_gt)
    if na == 0 or nb == 0:
        return float("nan")
    return float(np.degrees(np.arccos(np.clip(t @ t_gt / (na * nb), -1.0, 1.0))))


def rotation_angle(r_a: np.ndarray, r_b: np.ndarray) -> float:
    """Geodesic angle in radians between two ``[3, 3]`` rotations."""
    return float(np.arccos(np.clip((np.trace(r_a.T @ r_b) - 1.0) / 2.0, -1.0, 1.0)))


def mean_steps(train_poses: Sequence[np.ndarray], offsets: Sequence[int]) -> dict[int, np.ndarray]:
    """The mean GT ``ref_T_tgt`` ``[4, 4]`` of the training split at each frame offset.

    The constant-velocity baseline at that gap: at offset 1 this is exactly
    :func:`~thermodepth.predict.pose_baseline_steps`' ``constant_velocity`` (the same pairs,
    through the same :func:`~thermodepth.predict.gt_relative_poses`; tests check it).

    Args:
        train_poses: ``[N_k, 3, 4]`` camera-to-world poses of each training sequence.
        offsets: ``ref − tgt`` in frames (e.g. ``±mapping.interval``), non-zero.

    Returns:
        ``{offset: mean}`` by :func:`~thermodepth.metrics.mean_rigid_motion`, pooled over every
        pair of every sequence long enough.
    """
    out = {}
    for offset in offsets:
        if offset == 0:
            raise ValueError("mean_steps: offset 0 is no step")
        gap = abs(offset)
        # every pair (i, i + gap) is a consecutive pair of one of the gap phases' subsequences
        steps = [
            gt_relative_poses(poses[phase::gap])
            for poses in train_poses
            for phase in range(gap)
            if len(poses[phase::gap]) >= 2
        ]
        if not steps:
            raise ValueError(f"mean_steps: no training pair at offset {offset}")
        forward = np.concatenate(steps)  # (i + gap)_T_i
        out[offset] = mean_rigid_motion(forward if offset > 0 else np.linalg.inv(forward))
    return out


def fit_pose(
    images: torch.Tensor,
    depths: torch.Tensor,
    ref: int,
    K: torch.Tensor,
    start: torch.Tensor,
    loss_params: LossParams,
    free_rotation: bool,
    max_iter: int = FIT_ITERATIONS,
) -> torch.Tensor:
    """The pose vector ``ref_T_tgt`` ``[6]`` (``t``, Euler angles) minimizing the training loss.

    Args:
        images: ``[L, 1, h, w]`` loss images (already through :func:`loss_image`), target in the
            middle.
        depths: ``[L, 1, h, w]`` depth of every frame.
        ref: which frame the target is synthesized from.
        K: ``[3, 3]`` intrinsics at ``h × w``.
        start: ``[6]`` pose vector the fit starts from; its rotation stays fixed unless
            ``free_rotation``.
        loss_params: the ``loss`` section (``L_rec + lambda_gc · L_gc`` of :func:`pair_losses`).
        free_rotation: fit the rotation too.
        max_iter: L-BFGS iterations.
    """
    mid = images.shape[0] // 2
    t = start[:3].detach().clone().requires_grad_(True)
    r = start[3:].detach().clone().requires_grad_(free_rotation)
    optimizer = torch.optim.LBFGS(
        [t, r] if free_rotation else [t], max_iter=max_iter, line_search_fn="strong_wolfe"
    )

    def closure() -> torch.Tensor:
        optimizer.zero_grad()
        terms = pair_losses(
            images[mid : mid + 1],
            images[ref : ref + 1],
            depths[mid : mid + 1],
            depths[ref : ref + 1],
            torch.cat([t, r])[None],
            K[None],
            loss_params,
        )
        loss = terms.reconstruction + loss_params.lambda_gc * terms.geometric
        loss.backward()
        return loss

    optimizer.step(closure)
    return torch.cat([t, r]).detach()


def alignment_rotation(
    inputs: torch.Tensor, ref: int, K: torch.Tensor, levels: AlignmentLevels = ALIGN_LEVELS
) -> np.ndarray:
    """``ref_R_tgt`` ``[3, 3]`` (float64) of :func:`estimate_rotation` of the target (the middle
    of the ``[L, 1, h, w]`` network inputs) and frame ``ref``, intrinsics ``K [3, 3]``, pyramid
    ``levels`` (``model.alignment_levels``): the rotation ``model.pose_prior:
    rotation_from_alignment`` gives the network."""
    mid = inputs.shape[0] // 2
    pair = inputs[mid : mid + 1], inputs[ref : ref + 1]
    rotation = estimate_rotation(*pair, K[None], levels=levels)[0]
    return rotation.double().numpy()


def measure_pair(
    images: torch.Tensor,
    r_align: np.ndarray,
    depths: torch.Tensor,
    ref: int,
    K: torch.Tensor,
    ref_T_tgt: np.ndarray,
    mean_step: np.ndarray,
    loss_params: LossParams,
) -> dict[str, float]:
    """The measures of one reference of a group (module doc).

    Args:
        images: ``[L, 1, h, w]`` loss images (through :func:`loss_image`), target in the middle.
        r_align: ``[3, 3]`` the alignment's rotation of the pair (:func:`alignment_rotation`).
        depths: ``[L, 1, h, w]`` depth of every frame.
        ref: the reference's position in the group.
        K: ``[3, 3]`` intrinsics at ``h × w``.
        ref_T_tgt: ``[4, 4]`` GT transform of the reference.
        mean_step: ``[4, 4]`` the training split's mean transform at the reference's offset.
        loss_params: the ``loss`` section.

    Returns:
        ``{"angle_<source>": degrees}`` for :data:`ANGLES` and ``{"rotation_error_<source>":
        radians}`` for :data:`ROTATION_ERRORS`.
    """
    t_gt, r_gt = ref_T_tgt[:3, 3], ref_T_tgt[:3, :3]
    out = {"angle_mean_step": translation_angle(mean_step[:3, 3], t_gt)}
    for source, rotation in (("gt_rotation", r_gt), ("alignment", r_align), ("free", r_align)):
        start = np.eye(4)
        start[:3, :3], start[:3, 3] = rotation, mean_step[:3, 3]
        start_vec = mat2pose_vec(torch.tensor(start, dtype=torch.float32)[None])[0]
        fitted = fit_pose(images, depths, ref, K, start_vec, loss_params, source == "free")
        out[f"angle_{source}"] = translation_angle(fitted[:3].double().numpy(), t_gt)
        if source == "free":
            fitted_r = pose_vec2mat(fitted[None].double())[0, :3, :3].numpy()
            out["rotation_error_free"] = rotation_angle(fitted_r, r_gt)
    out["rotation_error_alignment"] = rotation_angle(r_align, r_gt)
    return out


def summarize(rows: Sequence[dict[str, float]]) -> dict[str, Any]:
    """``{"pairs": n, "<measure>": {"median": m, "mean": m}}`` over pairs (NaN-free)."""
    keys = [f"angle_{a}" for a in ANGLES] + [f"rotation_error_{r}" for r in ROTATION_ERRORS]
    out: dict[str, Any] = {"pairs": len(rows)}
    for key in keys:
        values = np.array([r[key] for r in rows], dtype=np.float64)
        values = values[np.isfinite(values)]
        out[key] = (
            {"median": float(np.median(values)), "mean": float(values.mean())}
            if len(values)
            else {"median": None, "mean": None}
        )
    return out


@dataclass(frozen=True)
class PoseOptimum:
    """:func:`measure_pose_optimum`'s result.

    Attributes:
        pairs: ``{depth: {sequence name: [measure_pair(...) per reference of each group]}}``.
    """

    pairs: dict[str, dict[str, list[dict[str, float]]]]

    def summary(self) -> dict[str, dict[str, Any]]:
        """``{depth: {sequence name | "all": summarize(...)}}``."""
        out: dict[str, dict[str, Any]] = {}
        for depth, per_seq in self.pairs.items():
            out[depth] = {name: summarize(rows) for name, rows in per_seq.items()}
            out[depth]["all"] = summarize([row for rows in per_seq.values() for row in rows])
        return out


def measure_pose_optimum(
    sequences: Sequence[ProcessedSequence],
    cache: MappingCache,
    train_poses: Sequence[np.ndarray],
    prior: np.ndarray,
    params: Params,
    scene: str,
    model: DepthPoseNet | None = None,
    stride: int = 4,
) -> PoseOptimum:
    """The measures of the module doc over every ``stride``-th group of ``sequences``.

    Args:
        sequences: the sequences measured (GT depth and poses needed), each in ``cache``.
        cache: the map stage's cache of the scene (its groups; the loss images are mapped on the
            fly as the training does).
        train_poses: ``[N_k, 3, 4]`` GT poses of each training sequence (the mean steps).
        prior: the layout prior ``[H, W]`` at the processed size.
        params: the run's params (``train`` size and loss-image order, ``model`` inputs,
            ``mapping``, ``loss``, ``eval`` caps).
        scene: ``indoor`` | ``outdoor``.
        model: a :class:`~thermodepth.models.DepthPoseNet` in eval mode; given, the depth
            ``model`` is measured beside ``gt``.
        stride: every ``stride``-th group of each sequence.

    Returns:
        the per-pair measures and their summaries, for ``depth`` in ``gt`` (and ``model``).
    """
    lo, hi = params.eval.min_depth, params.eval.max_depth[scene]
    sources = ["gt"] + (["model"] if model is not None else [])
    rows: dict[str, dict[str, list[dict[str, float]]]] = {
        d: {s.name: [] for s in sequences} for d in sources
    }
    datasets = {
        s.name: GroupDataset.from_params([s], cache, params, scene, False) for s in sequences
    }
    steps: dict[int, np.ndarray] = {}
    for group in measured_groups(sequences, cache, prior, params, stride, f"pose optimum {scene}"):
        mid = len(group.positions) // 2
        offsets = [p - group.positions[mid] for p in group.positions]
        steps.update(mean_steps(train_poses, [o for o in offsets if o != 0 and o not in steps]))
        sample = datasets[group.sequence.name][(0, group.group)]
        images, inputs, K = sample["images"], sample["inputs"], sample["K"]
        assert isinstance(images, torch.Tensor) and isinstance(inputs, torch.Tensor)
        assert isinstance(K, torch.Tensor)
        images = loss_image(images, params.loss.image_normalization)
        gt = group.gt
        valid = (gt > lo) & (gt < hi)
        priors = median_scaled_frames(np.broadcast_to(group.prior, gt.shape), gt, valid)
        depth = {"gt": np.where(valid, gt, priors)}
        if model is not None:
            with torch.no_grad():
                predicted = depth_from_inputs(model, inputs)[:, 0].double().numpy()
            depth["model"] = median_scaled_frames(predicted, gt, valid)
        # the alignment does not depend on the depth: once per reference
        levels = params.model.alignment_levels
        rotations = {
            r: alignment_rotation(inputs, r, K, levels) for r, o in enumerate(offsets) if o != 0
        }
        for d in sources:
            depths = torch.tensor(depth[d], dtype=torch.float32)[:, None]
            for ref, r_align in rotations.items():
                rows[d][group.sequence.name].append(
                    measure_pair(
                        images,
                        r_align,
                        depths,
                        ref,
                        K,
                        group.ref_T_tgt[ref],
                        steps[offsets[ref]],
                        params.loss,
                    )
                )
    return PoseOptimum(rows)


def optimum_table(results: dict[str, dict[str, Any]], scene: str) -> str:
    """Markdown table of the medians of :meth:`PoseOptimum.summary`."""
    head = (
        "| scene | depth | sequence | pairs | translation angle to GT (°): mean step / "
        "GT rotation / alignment / free | rotation error (rad): alignment / free |\n"
        "|---|---|---|---|---|---|\n"
    )
    lines = []
    for depth, per_seq in results.items():
        for name, s in per_seq.items():
            angles = " / ".join(_fmt(s[f"angle_{a}"]["median"], 1) for a in ANGLES)
            rot = " / ".join(_fmt(s[f"rotation_error_{r}"]["median"], 4) for r in ROTATION_ERRORS)
            lines.append(f"| {scene} | {depth} | {name} | {s['pairs']} | {angles} | {rot} |")
    return head + "\n".join(lines) + "\n"


def _fmt(value: float | None, digits: int) -> str:
    return "–" if value is None else f"{value:.{digits}f}"


def save_angle_figure(result: PoseOptimum, path: str | Path, title: str) -> Path:
    """The share of pairs whose translation is within each angle of GT, one curve per
    :data:`ANGLES` source and one panel per depth (PNG, atomically)."""
    depths = list(result.pairs)
    fig, axes = plt.subplots(1, len(depths), figsize=(5.2 * len(depths), 3.8), squeeze=False)
    for ax, depth in zip(axes[0], depths, strict=True):
        rows = [row for per_seq in result.pairs[depth].values() for row in per_seq]
        for source in ANGLES:
            values = np.sort([r[f"angle_{source}"] for r in rows])
            values = values[np.isfinite(values)]
            share = np.arange(1, len(values) + 1) / max(len(values), 1)
            label = source.replace("_", " ") + (" (default)" if source == "alignment" else "")
            ax.step(
                values, share, where="post", label=label, lw=2 if source == "mean_step" else 1.3
            )
        ax.set_xscale("log")
        ax.set_xlabel("angle between the loss-optimal and the GT translation (°)")
        ax.set_ylabel("share of pairs")
        ax.set_title(f"depth: {depth} ({len(rows)} pairs)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="upper left")
    fig.suptitle(title, fontsize=11)
    fig.tight_layout(rect=(0.0, 0.0, 1.0, 0.95))
    return save_figure(fig, path)
