"""The trained depth network as an MLflow ``pyfunc`` model (``models:/thermodepth-<scene>@best``).

The train stage logs each scene's ``best_depth.pt`` with :func:`thermodepth.tracking.Run.
log_depth_model`, which registers it as ``thermodepth-<scene>`` with the alias ``best``. Loaded
with ``mlflow.pyfunc.load_model`` or served with ``mlflow models serve``, it maps raw uint16
thermal frames ``[N, H, W]`` to float32 depth ``[N, train.height, train.width]`` by the same
prediction path as ``thermodepth infer`` (:func:`thermodepth.predict.predict_depth`).

This module imports mlflow at import time (a pyfunc model is a subclass of its
``PythonModel``); only model logging and loading import it, never a stage that merely tracks.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from mlflow.pyfunc.model import PythonModel

CHECKPOINT_ARTIFACT = "checkpoint"
BATCH_SIZE = 8  # frames per forward pass: thermodepth infer's default


class DepthModel(PythonModel):
    """pyfunc wrapper of a thermodepth checkpoint (artifact ``checkpoint``); CPU inference."""

    def load_context(self, context: Any) -> None:
        import torch

        from thermodepth.checkpoint import load_model

        path = context.artifacts[CHECKPOINT_ARTIFACT]
        self._model, self._params = load_model(path, torch.device("cpu"))

    def predict(
        self, context: Any, model_input: np.ndarray, params: dict | None = None
    ) -> np.ndarray:
        """Depth of raw frames.

        Args:
            model_input: uint16 ``[N, H, W]`` raw counts (any H, W: resized to the model's
                resolution, as ``thermodepth infer`` does).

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
        return predict_depth(self._model, raws, self._params, BATCH_SIZE)
