"""The trained depth network as an MLflow ``pyfunc`` model (``models:/thermodepth-<scene>@best``).

The train stage logs each scene's ``best_depth.pt`` with :func:`thermodepth.tracking.Run.
log_depth_model`, which registers it as ``thermodepth-<scene>`` with the alias ``best``. Loaded
with ``mlflow.pyfunc.load_model`` or served with ``mlflow models serve``, it maps raw uint16
thermal frames ``[N, H, W]`` to float32 depth ``[N, train.height, train.width]`` by the same
prediction path as ``thermodepth infer`` (:func:`thermodepth.predict.predict_depth`), with
``infer``'s input checks (:class:`thermodepth.data.units.InputCheck`, against the checkpoint's
``model.input_units`` and stored training range): values the units cannot hold are refused with
a ``ValueError`` (one line, what to set), a frame level outside the training range is logged as
one warning per loaded model.

This module imports mlflow at import time (a pyfunc model is a subclass of its
``PythonModel``); only model logging and loading import it, never a stage that merely tracks.
"""

from __future__ import annotations

import logging
from typing import Any

import numpy as np
from mlflow.pyfunc.model import PythonModel

CHECKPOINT_ARTIFACT = "checkpoint"
BATCH_SIZE = 8  # frames per forward pass: thermodepth infer's default
LOG = logging.getLogger(__name__)


class DepthModel(PythonModel):
    """pyfunc wrapper of a thermodepth checkpoint (artifact ``checkpoint``); CPU inference."""

    def load_context(self, context: Any) -> None:
        import torch

        from thermodepth.checkpoint import load_checkpoint, model_from_state, stored_input_range
        from thermodepth.data.units import InputCheck

        path = context.artifacts[CHECKPOINT_ARTIFACT]
        state = load_checkpoint(path)
        self._model, self._params = model_from_state(state, path, torch.device("cpu"))
        m = self._params.model
        self._check = InputCheck(
            m.input_units,
            m.input_normalization,
            m.input_std,
            None,  # a pyfunc request carries no units: the checkpoint's
            stored_input_range(state, path),
            f"{CHECKPOINT_ARTIFACT} artifact {path}",
        )
        self._warned = False

    def predict(
        self, context: Any, model_input: np.ndarray, params: dict | None = None
    ) -> np.ndarray:
        """Depth of raw frames.

        Args:
            model_input: uint16 ``[N, H, W]`` raw counts (any H, W: resized to the model's
                resolution, as ``thermodepth infer`` does) in the checkpoint's
                ``model.input_units``.

        Raises:
            ValueError: values the checkpoint's units cannot hold (e.g. 16-bit TLinear frames
                for a ``counts14`` model), negative or > 16-bit values, or not ``[N, H, W]``.

        Returns:
            float32 ``[N, train.height, train.width]`` depth (arbitrary monocular scale).
        """
        from thermodepth.predict import predict_depth

        if isinstance(model_input, dict) and len(model_input) == 1:  # a named-tensor request
            (model_input,) = model_input.values()
        raws = np.asarray(model_input)
        if raws.ndim == 2:
            raws = raws[None]
        if raws.dtype != np.uint16:  # e.g. int64 from a JSON request: only lossless casts
            if raws.size and (raws.min() < 0 or raws.max() > np.iinfo(np.uint16).max):
                raise ValueError("DepthModel: expected raw uint16 counts, got values out of range")
            raws = raws.astype(np.uint16)
        if raws.ndim != 3:
            raise ValueError(f"DepthModel: expected frames [N, H, W], got shape {raws.shape}")
        for i, frame in enumerate(raws):
            self._check.frame(frame, f"DepthModel input frame {i}")
        if self._check.warning is not None and not self._warned:
            LOG.warning(self._check.warning)
            self._warned = True
        return predict_depth(self._model, raws, self._params, BATCH_SIZE)
