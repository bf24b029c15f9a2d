"""Per-epoch validation: depth against GT (Eigen metrics), 5-frame pose ATE/RE, and the
median-scaled constant-depth baseline on the same frames.

Everything goes through the shared prediction and metric code (:mod:`thermodepth.predict`,
:mod:`thermodepth.metrics`) that the eval stages use, so a validation number means the same as
an evaluation number on other frames.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from thermodepth.data.processed import ProcessedSequence
from thermodepth.mapcache import MappingCache
from thermodepth.metrics import NoValidPixelsError, depth_errors, mean_depth_errors, pose_errors
from thermodepth.params import Params
from thermodepth.predict import (
    chain_relative_poses,
    consecutive_relative_poses,
    poses_relative_to_first,
    predict_depth,
    snippet_windows,
)

# SfMLearner's 5-frame snippets (the paper's Table II protocol). A constant rather than
# eval.pose_snippet, so that editing eval.* never retrains (only the depth caps are shared).
VAL_POSE_SNIPPET = 5


@dataclass(frozen=True)
class ValidationImage:
    """One validation frame shown per epoch: raw uint16 ``[H, W]``, mapped uint8 ``[H, W]``
    (the cached loss image of its group's target), GT depth float32 ``[H, W]``."""

    label: str
    raw: np.ndarray
    mapped: np.ndarray
    gt: np.ndarray


class Validator:
    """Validation over the ``val_<scene>`` sequences.

    Depth: every frame of every validation sequence, Eigen metrics after per-image median
    scaling, caps ``eval.min_depth`` / ``eval.max_depth[scene]``. Pose: all 5-frame
    (:data:`VAL_POSE_SNIPPET`) windows of consecutive frames, ATE/RE as SfMLearner.
    The constant baseline predicts one depth everywhere; after median scaling it is
    ``median(gt)`` per image — what a network that learned nothing about structure scores.
    """

    def __init__(
        self,
        sequences: Sequence[ProcessedSequence],
        params: Params,
        scene: str,
        cache: MappingCache | None = None,
    ) -> None:
        if not sequences:
            raise ValueError(f"validation: no val_{scene} sequences")
        self.sequences = list(sequences)
        self.params = params
        self.min_depth = params.eval.min_depth
        self.max_depth = params.eval.max_depth[scene]
        self.snippet = VAL_POSE_SNIPPET
        self.images = self._pick_images(cache, params.train.num_val_images)
        self.constant_baseline = self._constant_baseline()

    def _errors(self, gt: np.ndarray, pred: np.ndarray) -> dict[str, float] | None:
        try:
            return depth_errors(gt, pred, self.min_depth, self.max_depth)
        except NoValidPixelsError:
            return None  # a frame with no GT in range (e.g. all sky) says nothing about depth

    def _constant_baseline(self) -> dict[str, float]:
        rows = []
        for seq in self.sequences:
            for i in range(len(seq)):
                gt = seq.read_depth(i)
                row = self._errors(gt, np.ones_like(gt))
                if row is not None:
                    rows.append(row)
        if not rows:
            raise ValueError(
                f"validation: no GT depth inside ({self.min_depth}, {self.max_depth}) m in any "
                "validation frame"
            )
        return mean_depth_errors(rows)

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
    def run(self, model: torch.nn.Module) -> dict[str, float]:
        """Validation metrics of ``model`` (put in eval mode here; the caller restores train mode).

        Returns:
            ``abs_rel, sq_rel, rmse, rmse_log, a1, a2, a3`` (+ ``ratio_median``, ``ratio_std``,
            ``n_images``), ``ate``, ``re`` and ``n_snippets``.
        """
        model.eval()
        rows = []
        ates: list[float] = []
        res: list[float] = []
        for seq in self.sequences:
            raws = seq.thermal_stack()  # read once, kept for the next epochs
            preds = predict_depth(model, raws, self.params)
            for i, pred in enumerate(preds):
                row = self._errors(seq.read_depth(i), pred)
                if row is not None:
                    rows.append(row)
            if len(seq) >= self.snippet:
                relative = consecutive_relative_poses(model, raws, self.params)
                for window in snippet_windows(len(seq), self.snippet):
                    pred_poses = chain_relative_poses(relative[window.start : window.stop - 1])
                    gt_poses = poses_relative_to_first(seq.poses[window.start : window.stop])
                    ate, re = pose_errors(gt_poses, pred_poses[:, :3])
                    ates.append(ate)
                    res.append(re)
        out = mean_depth_errors(rows)
        out["ate"] = float(np.mean(ates)) if ates else float("nan")
        out["re"] = float(np.mean(res)) if res else float("nan")
        out["n_snippets"] = len(ates)
        return out

    @torch.no_grad()
    def predict_images(self, model: torch.nn.Module) -> list[np.ndarray]:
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
