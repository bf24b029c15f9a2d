"""Depth and ego-motion of a frame stream, each frame through the depth encoder once.

What ``thermodepth infer --trajectory`` runs (:class:`StreamingOdometry`). It lives apart from
:mod:`thermodepth.predict`, which the train and eval stages depend on, so that this serving path
can change without retraining the pipeline; it computes what :func:`~thermodepth.predict.
predict_depth` and :func:`~thermodepth.predict.consecutive_relative_poses` compute, the pair
poses by the same :func:`~thermodepth.predict.consecutive_pair_poses` (tests/test_eval.py checks
it).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import torch

from thermodepth.camera import scale_intrinsics
from thermodepth.predict import consecutive_pair_poses, prepare_inputs

if TYPE_CHECKING:
    from thermodepth.models import DepthPoseNet
    from thermodepth.params import Params


class StreamingOdometry:
    """Depth and consecutive relative poses of a frame stream that arrives in batches.

    What ``thermodepth infer --trajectory`` runs: each call to :meth:`add` takes the next frames
    and returns their depth and the poses of the pairs that end in them (the first frame of a
    batch pairs with the last of the batch before, so the batches together give every pair
    ``(i, i+1)`` once). With a shared-encoder pose head (``model.pose_net`` ``concat_squeeze`` or
    ``squeeze_each``) every frame is encoded once, for its depth and both of its pairs; the
    encoder is per frame and runs in eval mode, so this equals
    :func:`~thermodepth.predict.predict_depth` and
    :func:`~thermodepth.predict.consecutive_relative_poses` of the whole stack
    (tests/test_eval.py). A separate pose encoder sees each pair stacked, at
    ``model.pose_input_scale`` × the model's size.

    Args:
        model: a DepthPoseNet in eval mode.
        params: the model's params (``train.height/width``, ``model.input_*``).
        K: float ``[3, 3]`` intrinsics at the frames' ``frame_size``; required by any
            ``model.pose_prior`` but ``none``.
        frame_size: ``(H, W)`` of the raw frames every batch must have.
    """

    def __init__(
        self,
        model: DepthPoseNet,
        params: Params,
        K: np.ndarray | None,
        frame_size: tuple[int, int],
    ) -> None:
        if model.pose_prior != "none" and K is None:
            raise ValueError(f"StreamingOdometry: model.pose_prior {model.pose_prior} needs K")
        self.model, self.params = model, params
        self.frame_size = (int(frame_size[0]), int(frame_size[1]))
        self.device = next(model.parameters()).device
        scale = model.pose_input_scale
        self.pose_size = (scale * params.train.height, scale * params.train.width)
        self.K = None
        if K is not None:
            K_pose = scale_intrinsics(K, self.frame_size, self.pose_size)
            self.K = torch.from_numpy(K_pose).float().to(self.device)
        # the pose inputs [1, 1, h, w] (and encoder maps) of the last frame of the batch before
        self._last: tuple[torch.Tensor, list[torch.Tensor] | None] | None = None

    def _inputs(self, raws: np.ndarray, size: tuple[int, int]) -> torch.Tensor:
        m = self.params.model
        chunk = prepare_inputs(raws, *size, m.input_mean, m.input_std, m.input_normalization,
                               m.input_units)  # fmt: skip
        return torch.from_numpy(chunk).to(self.device)

    @torch.no_grad()
    def add(self, raws: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The next frames of the stream.

        Args:
            raws: ``[n, H, W]`` uint16 raw frames (``n >= 1``, ``(H, W)`` = ``frame_size``).

        Returns:
            depth float32 ``[n, train.height, train.width]`` (as
            :func:`~thermodepth.predict.predict_depth`), and
            float64 ``[m, 4, 4]`` ``(i+1)_T_i`` of the pairs that end in ``raws``: ``m = n``,
            or ``n − 1`` for the stream's first batch.
        """
        raws = np.asarray(raws)
        if raws.ndim != 3 or len(raws) == 0 or raws.shape[1:] != self.frame_size:
            raise ValueError(
                f"StreamingOdometry.add: expected [n >= 1, {self.frame_size[0]}, "
                f"{self.frame_size[1]}] frames, got shape {raws.shape}"
            )
        model = self.model
        inputs = self._inputs(raws, (self.params.train.height, self.params.train.width))
        features = model.encode(inputs)
        depth = 1.0 / model.depth(features)[0]  # as depth_from_inputs
        pose_inputs = inputs  # a shared-encoder head reads the same frames and maps
        pose_features: list[torch.Tensor] | None = features if model.shares_encoder else None
        if model.pose_input_scale != 1:  # separate_encoder only (ModelParams)
            pose_inputs = self._inputs(raws, self.pose_size)
        if self._last is not None:
            last_inputs, last_features = self._last
            pose_inputs = torch.cat([last_inputs, pose_inputs])
            if pose_features is not None and last_features is not None:
                pairs = zip(last_features, pose_features, strict=True)
                pose_features = [torch.cat(pair) for pair in pairs]
        relative = np.zeros((0, 4, 4))
        if len(pose_inputs) >= 2:
            relative = consecutive_pair_poses(model, pose_inputs, pose_features, self.K)
        self._last = (
            pose_inputs[-1:],
            None if pose_features is None else [f[-1:] for f in pose_features],
        )
        return depth[:, 0].float().cpu().numpy(), relative
