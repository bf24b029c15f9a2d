"""Per-epoch validation: depth against GT (Eigen metrics), 5-frame pose ATE/RE, and the
baselines a learned model must beat, on the same frames and snippets.

Depth baselines: the median-scaled constant depth and the layout prior (the per-row median of
the *training* split's GT depth, :func:`thermodepth.metrics.layout_prior`). Pose baselines: a
static camera and a constant-velocity model (the mean training step,
:func:`thermodepth.predict.pose_baseline_steps`).

``best_pose.pt`` is chosen by :func:`pose_selection_score`, not by ATE alone: the least-squares
ATE scale may be negative, so a reversed trajectory scores a near-zero ATE (measured on
indoor_val1: 0.0003 against 0.026 for a static camera) and only RE — or an ATE whose scale may
not flip the prediction — sees the direction.

Everything goes through the shared prediction and metric code (:mod:`thermodepth.predict`,
:mod:`thermodepth.metrics`) that the eval stages use, so a validation number means the same as
an evaluation number on other frames.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from thermodepth.data.processed import ProcessedSequence
from thermodepth.mapcache import MappingCache
from thermodepth.metric_keys import DEPTH_METRIC_KEYS, POSE_BASELINES
from thermodepth.metrics import (
    NoValidPixelsError,
    depth_errors,
    layout_prior,
    mean_depth_errors,
    snippet_summary,
)
from thermodepth.models import DepthPoseNet
from thermodepth.params import Params
from thermodepth.predict import (
    consecutive_relative_poses,
    constant_relative_poses,
    pose_baseline_steps,
    predict_depth,
    snippet_pairs,
)

# SfMLearner's 5-frame snippets (the paper's Table II protocol). A constant rather than
# eval.pose_snippet, so that editing eval.* never retrains (only the depth caps are shared).
VAL_POSE_SNIPPET = 5


def pose_selection_score(pose: Mapping[str, float], static: Mapping[str, float]) -> float:
    """The ``best_pose`` criterion (lower is better): ``ATE⁺ / ATE_static + RE / RE_static``.

    ``pose`` and ``static`` are :func:`~thermodepth.metrics.snippet_summary` results of the model
    and of the static camera on the *same* snippets. ``ATE⁺`` is ``ate_nonneg_mean``, the ATE
    whose least-squares scale may not be negative: a snippet predicted backwards scores no better
    than no motion. Normalizing by the static camera makes the two terms unitless and comparable
    across scenes (metres and radians otherwise; outdoor steps are ~10× indoor ones); the static
    camera scores exactly 2, a perfect prediction 0. Why not ATE alone: a reversed trajectory
    scores ATE ≈ 0 through a negative scale. Why not RE alone: outdoor motion is mostly
    translation, whose direction RE cannot see. With ATE⁺ a fully reversed prediction scores
    1 + ≈2 = 3 (rotation errors double), worse than standing still.
    """

    def term(value: float, reference: float) -> float:
        # a validation set without motion (reference 0) cannot normalize: use the raw error
        return value / reference if reference > 0 else value

    return term(pose["ate_nonneg_mean"], static["ate_mean"]) + term(
        pose["re_mean"], static["re_mean"]
    )


def _no_depth_errors() -> dict[str, float]:
    """:func:`mean_depth_errors`' keys, all NaN, ``n_images`` 0: no GT to score against."""
    nan = float("nan")
    return {**dict.fromkeys((*DEPTH_METRIC_KEYS, "ratio_median", "ratio_std"), nan), "n_images": 0}


def _repeated_step(step: np.ndarray) -> Callable[[ProcessedSequence], np.ndarray]:
    """A pose baseline's relative poses of a sequence: ``step`` ``[4, 4]`` between every pair."""
    return lambda seq: constant_relative_poses(step, len(seq))


@dataclass(frozen=True)
class ValidationImage:
    """One validation frame shown per epoch: raw uint16 ``[H, W]``, mapped uint8 ``[H, W]``
    (the cached loss image of its group's target), GT depth float32 ``[H, W]``."""

    label: str
    raw: np.ndarray
    mapped: np.ndarray
    gt: np.ndarray


class Validator:
    """Validation over the ``val_<scene>`` sequences, with baselines from the training split.

    Depth: every frame of every validation sequence, Eigen metrics after per-image median
    scaling, caps ``eval.min_depth`` / ``eval.max_depth[scene]``. Pose: all 5-frame
    (:data:`VAL_POSE_SNIPPET`) windows of consecutive frames, ATE/RE as SfMLearner.
    The constant baseline predicts one depth everywhere; after median scaling it is
    ``median(gt)`` per image — what a network that learned nothing about structure scores.
    The layout prior (:attr:`layout_prior`, from ``train_sequences``' GT) is what a network that
    learned the average scene layout but nothing from the image scores. The pose baselines
    (:attr:`pose_baselines`) are scored on the same snippets as the model.
    """

    def __init__(
        self,
        sequences: Sequence[ProcessedSequence],
        params: Params,
        scene: str,
        cache: MappingCache | None = None,
        *,
        train_sequences: Sequence[ProcessedSequence],
    ) -> None:
        self.sequences = list(sequences)
        self.params = params
        self.min_depth = params.eval.min_depth
        self.max_depth = params.eval.max_depth[scene]
        self.snippet = VAL_POSE_SNIPPET
        # Sources without GT (extract.format folder, vividpp) train self-supervised: depth and
        # pose validation need GT depth and poses of the validation sequences and, for the
        # baselines, of the training sequences; without them every metric is NaN, no best_*.pt
        # is chosen (NaN never improves) and last.pt is the result.
        lacking = [s.name for s in (*self.sequences, *train_sequences) if not s.has_gt]
        self.skipped: str | None = None
        if not self.sequences and not lacking:
            raise ValueError(f"validation: no val_{scene} sequences")
        if lacking or not self.sequences:
            self.skipped = (
                f"validation skipped: no GT depth/poses in {', '.join(lacking[:3])}"
                f"{', ...' if len(lacking) > 3 else ''}"
                if lacking
                else f"validation skipped: no val_{scene} sequences"
            ) + "; metrics are NaN, no best_depth.pt/best_pose.pt, use last.pt"
            print(f"train {scene}: {self.skipped}")
            self.images: list[ValidationImage] = []
            self.layout_prior = np.zeros((0, 0), dtype=np.float32)
            self.constant_baseline = _no_depth_errors()
            self.layout_baseline = _no_depth_errors()
            nan_pose = snippet_summary([])
            self.pose_baselines = {name: dict(nan_pose) for name in POSE_BASELINES}
            for summary in self.pose_baselines.values():
                summary["pose_score"] = float("nan")
            return
        self.images = self._pick_images(cache, params.train.num_val_images)
        self.layout_prior = layout_prior(train_sequences, self.min_depth, self.max_depth)
        self.constant_baseline, self.layout_baseline = self._depth_baselines(
            [np.ones_like, lambda gt: self.layout_prior]
        )
        steps = pose_baseline_steps([s.poses for s in train_sequences])
        self.pose_baselines = {
            name: self._pose_summary(_repeated_step(steps[name])) for name in POSE_BASELINES
        }
        for summary in self.pose_baselines.values():
            summary["pose_score"] = pose_selection_score(summary, self.pose_baselines["static"])

    def _errors(self, gt: np.ndarray, pred: np.ndarray) -> dict[str, float] | None:
        try:
            return depth_errors(gt, pred, self.min_depth, self.max_depth)
        except NoValidPixelsError:
            return None  # a frame with no GT in range (e.g. all sky) says nothing about depth

    def _depth_baselines(
        self, predictors: Sequence[Callable[[np.ndarray], np.ndarray]]
    ) -> list[dict[str, float]]:
        """Mean errors of image-free predictions ``predict(gt)`` on every validation frame, one
        entry per predictor (each GT frame is read once for all of them)."""
        rows: list[list[dict[str, float]]] = [[] for _ in predictors]
        for seq in self.sequences:
            for i in range(len(seq)):
                gt = seq.read_depth(i)
                for out, predict in zip(rows, predictors, strict=True):
                    row = self._errors(gt, predict(gt))
                    if row is not None:
                        out.append(row)
        if not rows[0]:
            raise ValueError(
                f"validation: no GT depth inside ({self.min_depth}, {self.max_depth}) m in any "
                "validation frame"
            )
        return [mean_depth_errors(r) for r in rows]

    def _pose_summary(
        self, relative: Callable[[ProcessedSequence], np.ndarray]
    ) -> dict[str, float]:
        """:func:`snippet_summary` of ``relative(seq) -> [N − 1, 4, 4]`` over every sequence."""
        pairs = [
            pair
            for seq in self.sequences
            if len(seq) >= self.snippet
            for pair in snippet_pairs(seq.poses, relative(seq), self.snippet)
        ]
        return snippet_summary(pairs)

    def baseline_metrics(self) -> dict[str, float]:
        """The baselines' headline numbers, flat (logged per epoch, kept in the history)."""
        out = {
            "baseline_abs_rel": float(self.constant_baseline["abs_rel"]),
            "layout_prior_abs_rel": float(self.layout_baseline["abs_rel"]),
        }
        for name, pose in self.pose_baselines.items():
            out[f"{name}_ate"] = float(pose["ate_mean"])
            out[f"{name}_re"] = float(pose["re_mean"])
            out[f"{name}_pose_score"] = float(pose["pose_score"])
        return out

    def verdicts(self, final: Mapping[str, float]) -> dict[str, Any]:
        """The baselines and whether the ``final`` validation metrics (of :meth:`run`) beat them.

        Pose: beating the static camera needs both ATE and RE below its own; beating constant
        velocity, ATE below its own (RE shown, not required). ``thermodepth.report`` gives the
        test sequences the same two verdicts.
        """
        nan = float("nan")
        abs_rel, ate, re = (float(final.get(k, nan)) for k in ("abs_rel", "ate", "re"))
        static, velocity = self.pose_baselines["static"], self.pose_baselines["constant_velocity"]
        skipped = {} if self.skipped is None else {"validation_skipped": self.skipped}
        return {
            **skipped,
            "layout_prior": {k: float(v) for k, v in self.layout_baseline.items()},
            "beats_layout_prior": bool(abs_rel < self.layout_baseline["abs_rel"]),
            "abs_rel_gain_over_layout_prior": 1.0 - abs_rel / self.layout_baseline["abs_rel"],
            "pose_baselines": {
                name: {k: float(v) for k, v in pose.items()}
                for name, pose in self.pose_baselines.items()
            },
            "beats_static_pose": bool(ate < static["ate_mean"] and re < static["re_mean"]),
            "beats_constant_velocity_ate": bool(ate < velocity["ate_mean"]),
        }

    def _pick_images(self, cache: MappingCache | None, count: int) -> list[ValidationImage]:
        """``count`` targets spread evenly over the validation groups of the mapping cache."""
        if cache is None or count <= 0:
            return []
        by_name = {s.name: s for s in self.sequences}
        groups = [
            (name, g)
            for name in cache.sequences_in("val")
            if name in by_name
            for g in range(cache.index(name).shape[0])
        ]
        if not groups:
            return []
        picks = np.unique(np.linspace(0, len(groups) - 1, num=min(count, len(groups))).round())
        out = []
        for k in picks.astype(int):
            name, g = groups[k]
            index = cache.index(name)[g]
            mid = index.shape[0] // 2
            pos = int(index[mid])
            seq = by_name[name]
            mapped = np.asarray(cache.groups(name)[g, mid])
            out.append(
                ValidationImage(f"{name}/{pos}", seq.read_thermal(pos), mapped, seq.read_depth(pos))
            )
        return out

    @torch.no_grad()
    def run(self, model: DepthPoseNet) -> dict[str, float]:
        """Validation metrics of ``model`` (put in eval mode here; the caller restores train mode).

        Returns:
            ``abs_rel, sq_rel, rmse, rmse_log, a1, a2, a3`` (+ ``ratio_median``, ``ratio_std``,
            ``n_images``); pose: ``ate``, ``re`` (means over the snippets), ``ate_nonneg``,
            ``negative_scale_fraction``, ``n_snippets`` (see
            :func:`~thermodepth.metrics.snippet_summary`) and ``pose_score``
            (:func:`pose_selection_score`, the ``best_pose`` criterion). All NaN when
            validation is :attr:`skipped` (no GT).
        """
        nan = float("nan")
        if self.skipped is not None:
            out = _no_depth_errors()
            out.update(dict.fromkeys(("ate", "re", "ate_nonneg", "negative_scale_fraction"), nan))
            out.update(n_snippets=0, pose_score=nan)
            return out
        model.eval()
        rows = []
        relative: dict[str, np.ndarray] = {}
        for seq in self.sequences:
            raws = seq.thermal_stack()  # read once, kept for the next epochs
            preds = predict_depth(model, raws, self.params)
            for i, pred in enumerate(preds):
                row = self._errors(seq.read_depth(i), pred)
                if row is not None:
                    rows.append(row)
            if len(seq) >= self.snippet:
                relative[seq.name] = consecutive_relative_poses(model, raws, self.params, K=seq.K)
        out = mean_depth_errors(rows)
        pose = self._pose_summary(lambda seq: relative[seq.name])
        out["ate"] = pose["ate_mean"]
        out["re"] = pose["re_mean"]
        out["ate_nonneg"] = pose["ate_nonneg_mean"]
        out["negative_scale_fraction"] = pose["negative_scale_fraction"]
        out["n_snippets"] = pose["n_snippets"]
        out["pose_score"] = pose_selection_score(pose, self.pose_baselines["static"])
        return out

    @torch.no_grad()
    def predict_images(self, model: DepthPoseNet) -> list[np.ndarray]:
        """Predicted depth ``[h, w]`` of each :attr:`images` frame (median-scaled to its GT)."""
        model.eval()
        out = []
        for image in self.images:
            pred = predict_depth(model, image.raw[None], self.params)[0]
            valid = (image.gt > self.min_depth) & (image.gt < self.max_depth)
            if valid.any():  # monocular scale: show the prediction at the GT's median
                pred = pred * float(np.median(image.gt[valid]) / np.median(pred))
            out.append(pred.astype(np.float32))
        return out
