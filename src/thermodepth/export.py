"""The depth network as one ONNX file, for ONNX Runtime on a robot's CPU (``thermodepth export``).

Graph contract (``docs/inference.md``):

* input ``raw``: uint16 ``[N, H, W]`` raw values in the checkpoint's ``model.input_units``
  (14-bit counts by default), N, H and W dynamic (H and W multiples of 8,
  :data:`thermodepth.models.SIZE_MULTIPLE`). The input normalization of the checkpoint
  (``model.input_normalization``: ``fixed`` or ``robust``, :func:`thermodepth.data.preprocess.
  raw_to_input`) is *inside* the graph, so the file alone turns camera counts into depth and a
  user cannot apply the wrong convention. Resizing is not: frames go in at the resolution they
  should be processed at — the checkpoint's training resolution for the accuracy it was
  trained for (``thermodepth infer`` resizes with the one :func:`~thermodepth.data.preprocess.
  resize_thermal`; OpenCV's area averaging has no exact ONNX equivalent).
* output ``depth``: float32 ``[N, H, W]`` = 1 / finest disparity, the same as
  :func:`thermodepth.predict.depth_from_inputs` (arbitrary monocular scale).
* metadata (``metadata_props``): :data:`META_FORMAT`, the checkpoint's resolved params as JSON
  (:data:`META_PARAMS`), its epoch and file name, a one-line description of the input, and the
  training input range (:data:`META_INPUT_RANGE`, JSON, :class:`thermodepth.data.units.
  InputRange`) when the checkpoint has one (``infer`` checks frames against it).

The graph is written by PyTorch's TorchScript-based exporter (``dynamo=False``): the
torch.export-based one needs the ``onnxscript`` package besides ``onnx``. That exporter has no
uint16 tensors, so the graph is traced on float counts and a ``Cast`` from uint16 is put in
front of it (:func:`_uint16_input`).
"""

from __future__ import annotations

import json
import tempfile
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from torch import Tensor, nn

from thermodepth import config
from thermodepth.data.preprocess import ROBUST_MIN_SPREAD
from thermodepth.data.units import InputRange, full_scale
from thermodepth.params import InputNormalization, InputUnits, Params

if TYPE_CHECKING:  # onnx is imported where a graph is built or read
    import onnx

    from thermodepth.models import DepthPoseNet

# The lowest opset with every op the graph uses in the form the exporter writes (e.g. Resize).
ONNX_OPSET = 17
INPUT_NAME = "raw"
OUTPUT_NAME = "depth"
# Metadata keys; META_FORMAT's value changes when the graph contract above changes.
META_FORMAT = "thermodepth.format"
FORMAT_VALUE = "thermodepth-depth-onnx/1"
META_PARAMS = "thermodepth.params"
META_EPOCH = "thermodepth.epoch"
META_SOURCE = "thermodepth.checkpoint"
META_INPUT = "thermodepth.input"
META_QUANTIZATION = "thermodepth.quantization"
META_INPUT_RANGE = "thermodepth.input_range"
INPUT_DESCRIPTION = (
    "raw uint16 values [N, H, W] in params.model.input_units (H, W multiples of 8; the training "
    "resolution is params.train.height x width); normalization model.input_normalization is in "
    "the graph; "
    "output depth float32 [N, H, W], arbitrary monocular scale"
)
# The three quartiles of the robust normalization (raw_to_input's np.percentile).
_QUARTILES = (0.25, 0.5, 0.75)


def normalize_raw(
    raw: Tensor, mean: float, std: float, normalization: InputNormalization, units: InputUnits
) -> Tensor:
    """The torch twin of :func:`thermodepth.data.preprocess.raw_to_input`, for the graph.

    ``raw_to_input`` (numpy) stays the one implementation training, eval and the torch engine
    use; this one exists because an ONNX graph cannot call numpy. The test suite checks the two
    agree on both normalizations. The quartiles are numpy's ``linear`` percentiles: a full sort
    (ONNX ``TopK``) and the interpolation between the two neighbouring order statistics; on
    integer counts below 2^16 every step is exact in float32.

    Args:
        raw: float32 raw counts ``[N, H, W]``.

    Returns:
        float32 ``[N, H, W]``.
    """
    if normalization == "fixed":
        return (raw / float(full_scale(units)) - mean) / std
    if normalization != "robust":
        raise ValueError(f"unknown input normalization {normalization!r} (fixed | robust)")
    flat = raw.reshape(raw.shape[0], -1)
    ordered = torch.sort(flat, dim=1).values
    last = flat.shape[1] - 1
    quartiles = []
    for q in _QUARTILES:
        pos = torch.tensor(last, dtype=torch.float32) * q
        lo = torch.floor(pos)
        frac = pos - lo
        lo_i = lo.to(torch.int64)
        hi_i = torch.clamp(lo_i + 1, max=last)
        a = ordered.index_select(1, lo_i.reshape(1))
        b = ordered.index_select(1, hi_i.reshape(1))
        quartiles.append(a + (b - a) * frac)  # [N, 1]
    p25, p50, p75 = quartiles
    spread = torch.clamp(p75 - p25, min=ROBUST_MIN_SPREAD)
    return torch.asinh((flat - p50) / spread).reshape(raw.shape)


class RawDepthGraph(nn.Module):
    """What the ONNX file computes: raw counts ``[N, H, W]`` → depth ``[N, H, W]``.

    Normalization (:func:`normalize_raw`) + depth encoder + depth decoder, finest scale only
    (the coarser disparities are training outputs), depth = 1 / disparity.
    """

    def __init__(self, model: DepthPoseNet, params: Params) -> None:
        super().__init__()
        self.encoder = model.encoder
        self.depth_decoder = model.depth_decoder
        self.mean = params.model.input_mean
        self.std = params.model.input_std
        self.normalization: InputNormalization = params.model.input_normalization
        self.units: InputUnits = params.model.input_units

    def forward(self, raw: Tensor) -> Tensor:
        x = normalize_raw(raw, self.mean, self.std, self.normalization, self.units)
        disparity = self.depth_decoder(self.encoder(x[:, None]))[0]
        return 1.0 / disparity[:, 0]


@contextmanager
def _asinh_symbolic() -> Iterator[None]:
    """Map ``aten::asinh`` to ONNX ``Asinh`` (opset 9+) while exporting: the TorchScript
    exporter has no symbolic for it, ONNX Runtime implements the op."""
    from torch.onnx import register_custom_op_symbolic, unregister_custom_op_symbolic

    register_custom_op_symbolic("aten::asinh", lambda g, x: g.op("Asinh", x), ONNX_OPSET)
    try:
        yield
    finally:
        unregister_custom_op_symbolic("aten::asinh", ONNX_OPSET)


def _uint16_input(model: onnx.ModelProto) -> None:
    """Make the float ``raw`` input a uint16 one, cast to float inside the graph."""
    from onnx import TensorProto, helper

    (old,) = model.graph.input
    dims = [d.dim_param or d.dim_value for d in old.type.tensor_type.shape.dim]
    new = helper.make_tensor_value_info(INPUT_NAME, TensorProto.UINT16, dims)
    float_name = f"{INPUT_NAME}_float"
    for node in model.graph.node:
        node.input[:] = [float_name if name == old.name else name for name in node.input]
    model.graph.node.insert(
        0, helper.make_node("Cast", [INPUT_NAME], [float_name], to=TensorProto.FLOAT)
    )
    del model.graph.input[:]
    model.graph.input.append(new)


def build_onnx(
    model: DepthPoseNet, params: Params, metadata: dict[str, str] | None = None
) -> onnx.ModelProto:
    """The checked ONNX model of ``model``'s depth path (contract: module docstring).

    Args:
        model: a DepthPoseNet (moved to the CPU and set to eval mode here).
        params: its resolved params (stored in the metadata; the normalization is baked in).
        metadata: further ``metadata_props`` entries.
    """
    import onnx

    graph = RawDepthGraph(model.cpu().eval(), params).eval()
    level = full_scale(params.model.input_units) / 2
    sample = torch.full((1, params.train.height, params.train.width), level)
    sample += torch.arange(sample[0].numel(), dtype=torch.float32).reshape(sample.shape) % 97
    dims = {0: "N", 1: "H", 2: "W"}
    with (
        tempfile.TemporaryDirectory() as scratch,
        warnings.catch_warnings(),
        _asinh_symbolic(),
        torch.no_grad(),
    ):
        # The exporter warns that it is the legacy one and about Slice steps it cannot fold.
        warnings.simplefilter("ignore")
        torch.onnx.export(
            graph,
            (sample,),
            Path(scratch) / "graph.onnx",
            dynamo=False,
            opset_version=ONNX_OPSET,
            input_names=[INPUT_NAME],
            output_names=[OUTPUT_NAME],
            dynamic_axes={INPUT_NAME: dims, OUTPUT_NAME: dims},
        )
        proto = onnx.load(str(Path(scratch) / "graph.onnx"))
    _uint16_input(proto)
    entries = {
        META_FORMAT: FORMAT_VALUE,
        META_PARAMS: json.dumps(config.to_dict(params), sort_keys=True),
        META_INPUT: INPUT_DESCRIPTION,
        **(metadata or {}),
    }
    for key, value in entries.items():
        prop = proto.metadata_props.add()
        prop.key, prop.value = key, value
    proto.producer_name = "thermodepth"
    proto.doc_string = "thermodepth depth network: " + INPUT_DESCRIPTION
    onnx.checker.check_model(proto, full_check=True)
    return proto


def calibration_frames(
    processed: str | Path, scene: str, count: int, size: tuple[int, int]
) -> np.ndarray:
    """``count`` raw frames spread evenly over the training split ``train_<scene>.txt`` of a
    processed dataset, resized to ``size`` (uint16 ``[count, h, w]``): int8 calibration data."""
    from thermodepth.data.layout import read_split
    from thermodepth.data.preprocess import resize_thermal
    from thermodepth.data.processed import load_sequence

    sequences = [load_sequence(processed, n) for n in read_split(processed, "train", scene)]
    index = [(seq, i) for seq in sequences for i in range(len(seq))]
    if not index or count < 1:
        raise ValueError(f"{processed}: no training frames of scene {scene!r} to calibrate on")
    picks = np.linspace(0, len(index) - 1, min(count, len(index))).round().astype(int)
    return np.stack([resize_thermal(index[k][0].read_thermal(index[k][1]), *size) for k in picks])


def quantize_int8(proto: onnx.ModelProto, frames: np.ndarray) -> onnx.ModelProto:
    """Static int8 quantization (ONNX Runtime, QDQ format) of the graph's convolutions: weights
    per output channel (int8), activations (uint8) calibrated on ``frames`` (uint16
    ``[N, h, w]``, one frame per calibration batch, min/max). The normalization and the
    decoder's non-conv ops stay float. Measured on the indoor checkpoint: 2–4× faster than the
    float graph at a +0.03–0.06 % relative change of AbsRel (docs/inference.md)."""
    import logging

    import onnx
    from onnxruntime.quantization import (
        CalibrationDataReader,
        QuantFormat,
        QuantType,
        quantize_static,
    )

    class Frames(CalibrationDataReader):
        def __init__(self) -> None:
            self._frames = iter(frames)

        def get_next(self) -> dict[str, np.ndarray] | None:
            frame = next(self._frames, None)
            return None if frame is None else {INPUT_NAME: frame[None]}

    root_level = logging.getLogger().level
    with tempfile.TemporaryDirectory() as tmp:
        src, dst = Path(tmp) / "float.onnx", Path(tmp) / "int8.onnx"
        src.write_bytes(proto.SerializeToString())
        logging.getLogger().setLevel(logging.ERROR)  # its "consider pre-processing" advice
        try:
            quantize_static(
                str(src),
                str(dst),
                Frames(),
                quant_format=QuantFormat.QDQ,
                op_types_to_quantize=["Conv"],
                per_channel=True,
                activation_type=QuantType.QUInt8,
                weight_type=QuantType.QInt8,
            )
        finally:
            logging.getLogger().setLevel(root_level)
        quantized = onnx.load(str(dst))
    del quantized.metadata_props[:]
    quantized.metadata_props.extend(proto.metadata_props)
    return quantized


def export_onnx(
    checkpoint: str | Path,
    output: str | Path,
    calibration: str | Path | None = None,
    scene: str = "indoor",
    num_calibration: int = 64,
) -> Path:
    """``thermodepth export --format onnx``: write ``checkpoint``'s depth network to ``output``.

    With ``calibration`` (a processed dataset root) the convolutions are quantized to int8
    (:func:`quantize_int8`) on ``num_calibration`` frames of its ``train_<scene>.txt`` split at
    the checkpoint's resolution. The file is written atomically
    (:func:`thermodepth.fileio.atomic_path`): a failure leaves ``output`` as it was.

    Raises:
        CheckpointError: missing, foreign or incompatible checkpoint (one line).
        ValueError: ``output`` is the checkpoint or a directory; no calibration frames.
        OSError: ``output`` cannot be written (one line naming it).
    """
    from thermodepth.checkpoint import load_checkpoint, model_from_state, stored_input_range
    from thermodepth.engines import require_onnx
    from thermodepth.fileio import atomic_path, check_disjoint

    require_onnx("onnx")
    checkpoint, output = Path(checkpoint), Path(output)
    check_disjoint([output], [checkpoint] + ([Path(calibration)] if calibration else []))
    state = load_checkpoint(checkpoint)
    model, params = model_from_state(state, checkpoint, torch.device("cpu"))
    meta = {
        META_EPOCH: str(state["epoch"]),
        META_SOURCE: checkpoint.name,
        META_QUANTIZATION: "none",
        **input_range_metadata(stored_input_range(state, checkpoint)),
    }
    frames = None
    if calibration is not None:
        size = (params.train.height, params.train.width)
        frames = calibration_frames(calibration, scene, num_calibration, size)
        meta[META_QUANTIZATION] = (
            f"int8 static (QDQ, Conv), calibrated on {len(frames)} frames of train_{scene}"
        )
    proto = build_onnx(model, params, meta)
    if frames is not None:
        proto = quantize_int8(proto, frames)
    data = proto.SerializeToString()
    with atomic_path(output) as tmp:
        tmp.write_bytes(data)
    return output


def read_metadata(path: str | Path) -> dict[str, str]:
    """The ``metadata_props`` of a thermodepth ONNX file, checked for :data:`META_FORMAT`.

    Raises:
        ValueError: not an ONNX file, or one that ``thermodepth export`` did not write.
    """
    import onnx

    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: ONNX file not found")
    try:
        proto = onnx.load(str(path), load_external_data=False)
    except Exception as err:  # protobuf's DecodeError and friends: "not an ONNX file"
        raise ValueError(f"{path}: not an ONNX model ({type(err).__name__})") from None
    meta = {p.key: p.value for p in proto.metadata_props}
    if meta.get(META_FORMAT) != FORMAT_VALUE:
        raise ValueError(
            f"{path}: not a thermodepth depth export (metadata {META_FORMAT}="
            f"{config.short_repr(meta.get(META_FORMAT))}, expected {FORMAT_VALUE!r})"
        )
    return meta


def onnx_params(path: str | Path) -> Params:
    """The checkpoint params stored in a thermodepth ONNX file (:func:`read_metadata`)."""
    meta = read_metadata(path)
    from thermodepth.checkpoint import checkpoint_params

    try:
        stored: Any = json.loads(meta[META_PARAMS])
    except (KeyError, json.JSONDecodeError) as err:
        raise ValueError(f"{path}: unreadable {META_PARAMS} metadata ({err})") from None
    # The checkpoint's reader: keys added since the export get their former behaviour's value.
    return checkpoint_params({"params": stored}, path)


def input_range_metadata(input_range: InputRange | None) -> dict[str, str]:
    """The :data:`META_INPUT_RANGE` entry of a training input range (none without one)."""
    if input_range is None:
        return {}
    return {META_INPUT_RANGE: json.dumps(input_range.to_dict(), sort_keys=True)}


def onnx_input_range(path: str | Path) -> InputRange | None:
    """The training input range stored in a thermodepth ONNX file (None if it has none)."""
    meta = read_metadata(path)
    if META_INPUT_RANGE not in meta:
        return None
    try:
        stored = json.loads(meta[META_INPUT_RANGE])
    except json.JSONDecodeError as err:
        raise ValueError(f"{path}: unreadable {META_INPUT_RANGE} metadata ({err})") from None
    return InputRange.from_dict(stored, f"{path} ({META_INPUT_RANGE})")
