"""Inference engines of ``thermodepth infer --engine``: eager PyTorch or ONNX Runtime (CPU).

Both map raw uint16 frames ``[N, H, W]`` of any size to depth at the model's resolution
``[N, train.height, train.width]`` the same way: :func:`thermodepth.data.preprocess.
resize_thermal` to the model's resolution, then the checkpoint's input normalization and the
depth network — in numpy + PyTorch for ``torch`` (:func:`thermodepth.predict.predict_depth`),
inside the exported graph for ``onnx`` (:mod:`thermodepth.export`). They agree to 1e-4 relative
(tests/test_export.py).
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Literal, Protocol

import numpy as np

from thermodepth.params import Params

if TYPE_CHECKING:
    import onnxruntime

    from thermodepth.data.units import InputRange

EngineName = Literal["torch", "onnx"]
ENGINES: tuple[EngineName, ...] = ("torch", "onnx")
# ONNX Runtime graph optimization levels by name (SessionOptions.graph_optimization_level).
OPTIMIZATION_LEVELS = ("disable", "basic", "extended", "all")


class DepthEngine(Protocol):
    """What ``infer`` needs from an engine."""

    name: str
    params: Params
    # the checkpoint's training input range (None: a checkpoint from before it was stored)
    input_range: InputRange | None

    def predict(self, raws: np.ndarray) -> np.ndarray:
        """uint16 ``[N, H, W]`` raw counts → float32 depth ``[N, train.height, train.width]``."""
        ...


def require_onnx(module: str = "onnxruntime") -> None:
    """One-line error (ValueError) when an optional ONNX package is not installed."""
    import importlib.util

    if importlib.util.find_spec(module) is None:
        raise ValueError(
            f"the {module} package is not installed (it is pinned in requirements.lock: "
            "pip install -r requirements.lock)"
        )


def resize_to_model(raws: np.ndarray, params: Params) -> np.ndarray:
    """uint16 ``[N, H, W]`` → ``[N, train.height, train.width]`` (the one resize_thermal)."""
    from thermodepth.data.preprocess import resize_thermal

    raws = np.asarray(raws)
    if raws.ndim != 3 or raws.dtype != np.uint16:
        raise ValueError(f"expected raw uint16 frames [N, H, W], got {raws.dtype} {raws.shape}")
    height, width = params.train.height, params.train.width
    if raws.shape[1:] == (height, width):
        return np.ascontiguousarray(raws)
    return np.stack([resize_thermal(r, height, width) for r in raws])


class TorchEngine:
    """Eager PyTorch on a checkpoint (:func:`thermodepth.checkpoint.load_model`)."""

    name = "torch"

    def __init__(self, checkpoint: str | Path, device: str = "cpu", threads: int = 0) -> None:
        import torch

        from thermodepth.checkpoint import load_checkpoint, model_from_state, stored_input_range
        from thermodepth.predict import resolve_device

        if threads > 0:
            torch.set_num_threads(threads)
        state = load_checkpoint(checkpoint)
        self.model, self.params = model_from_state(state, checkpoint, resolve_device(device))
        self.input_range = stored_input_range(state, checkpoint)

    def predict(self, raws: np.ndarray) -> np.ndarray:
        from thermodepth.predict import predict_depth

        return predict_depth(self.model, raws, self.params, batch_size=max(len(raws), 1))


def session_options(threads: int = 0, optimization: str = "all") -> onnxruntime.SessionOptions:
    """ONNX Runtime options: ``threads`` intra-op threads (0 = its default, one per core),
    one inter-op thread, graph optimization level by name (:data:`OPTIMIZATION_LEVELS`)."""
    import onnxruntime as ort

    levels = {
        "disable": ort.GraphOptimizationLevel.ORT_DISABLE_ALL,
        "basic": ort.GraphOptimizationLevel.ORT_ENABLE_BASIC,
        "extended": ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED,
        "all": ort.GraphOptimizationLevel.ORT_ENABLE_ALL,
    }
    if optimization not in levels:
        raise ValueError(f"optimization must be one of {OPTIMIZATION_LEVELS}, got {optimization!r}")
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.graph_optimization_level = levels[optimization]
    options.log_severity_level = 3  # errors only: its warnings are not the user's business
    return options


class OnnxEngine:
    """ONNX Runtime, CPU execution provider, on a file written by ``thermodepth export``.

    Args:
        model: the ``.onnx`` file, or a ``.pt`` checkpoint (exported in memory first).
    """

    name = "onnx"

    def __init__(self, model: str | Path, threads: int = 0, optimization: str = "all") -> None:
        require_onnx("onnx")
        require_onnx("onnxruntime")
        import onnxruntime as ort

        from thermodepth.export import INPUT_NAME, onnx_input_range, onnx_params

        model = Path(model)
        content: str | bytes
        if model.suffix == ".pt":
            import torch

            from thermodepth.checkpoint import (
                load_checkpoint,
                model_from_state,
                stored_input_range,
            )
            from thermodepth.export import build_onnx

            state = load_checkpoint(model)
            net, self.params = model_from_state(state, model, torch.device("cpu"))
            self.input_range = stored_input_range(state, model)
            content = build_onnx(net, self.params).SerializeToString()
        else:
            self.params = onnx_params(model)
            self.input_range = onnx_input_range(model)
            content = str(model)
        self.session = ort.InferenceSession(
            content, session_options(threads, optimization), providers=["CPUExecutionProvider"]
        )
        self._input = INPUT_NAME

    def predict(self, raws: np.ndarray) -> np.ndarray:
        frames = resize_to_model(raws, self.params)
        (depth,) = self.session.run(None, {self._input: frames})
        return np.asarray(depth, dtype=np.float32)


def open_engine(name: str, model: str | Path, device: str = "cpu", threads: int = 0) -> DepthEngine:
    """The engine ``name`` (:data:`ENGINES`) on ``model`` (a ``.pt`` checkpoint; ``onnx`` also
    takes an exported ``.onnx`` file). ``threads`` 0: the engine's default."""
    model = Path(model)
    if name == "torch":
        if model.suffix == ".onnx":
            raise ValueError(f"{model}: an ONNX file needs --engine onnx")
        return TorchEngine(model, device, threads)
    if name == "onnx":
        if device == "cuda":
            raise ValueError("--engine onnx runs on the CPU (the CPU execution provider)")
        return OnnxEngine(model, threads)
    raise ValueError(f"engine must be one of {ENGINES}, got {name!r}")
