"""Checkpoint save/load (format in docs/architecture.md) and model construction from a checkpoint.

A checkpoint is a plain dict written with ``torch.save`` and read with ``weights_only=True``
(no pickled classes, so a checkpoint from elsewhere cannot execute code on load)::

    {"format": "thermodepth-checkpoint/1", "model": state_dict, "optimizer": state_dict,
     "epoch": completed_epochs, "global_step": int,
     "rng": {"torch": ByteTensor, "numpy": {...}, "python": {...}},
     "params": config.to_dict(Params), "metrics": {...last validation...},
     "best": {"abs_rel": float, "ate": float},
     "input_range": {...},   # training input range (thermodepth.data.units.InputRange);
                             # written by training since the sensor-conventions work
     "devices": ["cpu:portable"]}  # kinds of device the epochs ran on (training.loop.device_label)

There is no CUDA RNG state: after the weights are initialized (on the CPU, before the move to the
device) training draws no torch random numbers; its sample order and augmentation come from numpy
generators seeded per (seed, epoch, sample), so a resume on any device sees the same batches.

Writes are atomic (:func:`thermodepth.fileio.atomic_path`): a run killed while saving leaves the
previous checkpoint intact, which is what makes resuming after ``kill -9`` safe.

Example:
    >>> path = "checkpoints/indoor/best_depth.pt"
    >>> model, params = load_model(path, torch.device("cpu"))  # doctest: +SKIP
"""

from __future__ import annotations

import random
import sys
from pathlib import Path
from typing import Any

import numpy as np
import torch

from thermodepth import config
from thermodepth.config import ParamsError
from thermodepth.data.units import InputRange
from thermodepth.fileio import atomic_path
from thermodepth.params import Params, params_from_dict

FORMAT = "thermodepth-checkpoint/1"
CHECKPOINT_NAMES: tuple[str, ...] = ("last", "best_depth", "best_pose")
_REQUIRED_KEYS = ("format", "model", "epoch", "global_step", "params")
# Params keys added after checkpoints of format /1 were first written, with the value that
# reproduces the behaviour before the key existed. A stored params dict without one of them gets
# that value (and only then), so older checkpoints keep loading; any other missing key is an error.
KEYS_ADDED: dict[tuple[str, str], Any] = {
    ("synth", "layout"): "unseen_rooms",
    ("synth", "sensor"): "flir14",
    ("synth", "street"): "straight",
    ("model", "input_normalization"): "fixed",
    ("model", "input_units"): "counts14",
    ("model", "pose_net"): "squeeze_each",
    ("model", "pose_scale"): 0.01,
    ("model", "pose_inputs"): "both_orders",
    ("model", "encoder_bn_updates"): "once",
    ("model", "pose_prior"): "none",
    ("model", "pose_input_scale"): 1,
    ("model", "alignment_levels"): 3,
    ("loss", "image_normalization"): "unit",
    ("loss", "out_of_view"): "blend",
    ("loss", "smoothness"): "target_disparity",
    ("loss", "static_mask_ssim"): "as_pe",
    ("train", "loss_image_order"): "map_then_augment",
    ("train", "pose_lr_scale"): 1.0,
    # Before train.threads the count was PyTorch's per-machine default; 1 is what evaluation of
    # such a checkpoint then uses (a result-invariant choice for eval up to float summation order).
    ("train", "threads"): 1,
    ("train", "keep_previous"): 2,
    # before train.cpu_kernels every run used the kernels the libraries chose for its CPU
    ("train", "cpu_kernels"): "native",
    # one process (no torch.distributed) before data-parallel training existed
    ("train", "distributed"): {"world_size": 1, "batch_norm": "sync", "backend": "auto"},
}


class CheckpointError(ValueError):
    """A checkpoint is missing, foreign or incompatible; the message is one line naming the file."""


def checkpoint_path(checkpoint_dir: str | Path, name: str) -> Path:
    """``<checkpoint_dir>/<name>.pt`` for ``name`` in :data:`CHECKPOINT_NAMES`."""
    if name not in CHECKPOINT_NAMES:
        raise ValueError(f"checkpoint name must be one of {list(CHECKPOINT_NAMES)}, got {name!r}")
    return Path(checkpoint_dir) / f"{name}.pt"


# --- RNG state (kept as plain types so weights_only loading accepts it) -----------------------
def capture_rng() -> dict[str, Any]:
    """Global RNG states of torch, numpy (legacy global) and python ``random``."""
    # The legacy global stream is what third-party code draws from; keep it too.
    np_state = np.random.get_state(legacy=False)  # noqa: NPY002
    py_version, py_internal, py_gauss = random.getstate()
    return {
        "torch": torch.get_rng_state(),
        "numpy": {
            "bit_generator": np_state["bit_generator"],
            "key": torch.from_numpy(np.asarray(np_state["state"]["key"], dtype=np.int64)),
            "pos": int(np_state["state"]["pos"]),
            "has_gauss": int(np_state["has_gauss"]),
            "gauss": float(np_state["gauss"]),
        },
        "python": {"version": py_version, "internal": list(py_internal), "gauss": py_gauss},
    }


def restore_rng(state: dict[str, Any]) -> None:
    """Inverse of :func:`capture_rng`."""
    torch.set_rng_state(state["torch"])
    np_state = state["numpy"]
    np.random.set_state(  # noqa: NPY002
        {
            "bit_generator": np_state["bit_generator"],
            "state": {
                "key": np_state["key"].numpy().astype(np.uint32),
                "pos": np_state["pos"],
            },
            "has_gauss": np_state["has_gauss"],
            "gauss": np_state["gauss"],
        }
    )
    py = state["python"]
    random.setstate((py["version"], tuple(py["internal"]), py["gauss"]))


# --- save / load ------------------------------------------------------------------------------
def save_checkpoint(
    path: str | Path,
    *,
    model: torch.nn.Module,
    optimizer: torch.optim.Optimizer | None,
    epoch: int,
    global_step: int,
    params: Params,
    metrics: dict[str, float],
    best: dict[str, float],
    extra: dict[str, Any] | None = None,
) -> Path:
    """Write a checkpoint atomically (temporary file + rename) and return its path.

    Args:
        epoch: number of *completed* epochs (resume continues at this epoch index).
        metrics: the last validation metrics (plain floats).
        best: best validation values so far, ``{"abs_rel": ..., "ate": ...}``.
        extra: further plain entries (training stores ``history`` and input fingerprints);
            they may not replace the format's own keys.
    """
    state = {
        "format": FORMAT,
        # state_dict tensors may live on the GPU; store them on the CPU so any machine loads them.
        "model": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "optimizer": _to_cpu(optimizer.state_dict()) if optimizer is not None else None,
        "epoch": int(epoch),
        "global_step": int(global_step),
        "rng": capture_rng(),
        "params": config.to_dict(params),
        "metrics": {k: float(v) for k, v in metrics.items()},
        "best": {k: float(v) for k, v in best.items()},
    }
    clash = sorted(set(extra or {}) & set(state))
    if clash:
        raise ValueError(f"save_checkpoint: extra entries {clash} clash with the format's keys")
    state.update(extra or {})
    state = _canonical(state)
    path = Path(path)
    # Through a file object: torch.save(state, <path>) names the zip archive's root folder after
    # the (random) temporary file name, so identical checkpoints would differ in bytes and DVC
    # would record a new hash on every run; with a file object the root is always "archive".
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        try:
            torch.save(state, f)
        except RuntimeError as err:
            # torch's zip writer turns a failed write (a full disk) into a RuntimeError
            # ("unexpected pos ...") raised while handling the OSError: report the OSError.
            cause = err.__context__
            if isinstance(cause, OSError):
                raise OSError(cause.errno, cause.strerror or str(cause), str(path)) from None
            raise OSError(f"checkpoint write failed ({str(err).strip()[:200]})") from None
    return path


def _canonical(obj: Any) -> Any:
    """A copy of ``obj`` whose pickle depends on its values only: fresh containers and interned
    strings. Pickle writes a repeated object as a back-reference, so whether two equal strings
    were one object (fresh run) or two (strings read back from ``last.pt`` on resume) changed
    the bytes, and DVC recorded another hash for an identical checkpoint."""
    if isinstance(obj, str):
        return sys.intern(str(obj))
    if isinstance(obj, dict):
        return {_canonical(k): _canonical(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_canonical(v) for v in obj]
    if isinstance(obj, tuple):
        return tuple(_canonical(v) for v in obj)
    return obj


def _check_structure(state: dict[str, Any], path: Path) -> None:
    """Type-check the entries a loader relies on, and refuse non-finite weights."""
    model = state["model"]
    if not isinstance(model, dict) or not all(
        isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in model.items()
    ):
        raise CheckpointError(
            f"{path}: malformed checkpoint: 'model' must map parameter names to tensors, got "
            f"{type(model).__name__}"
        )
    for key in ("epoch", "global_step"):
        if not isinstance(state[key], int) or isinstance(state[key], bool) or state[key] < 0:
            raise CheckpointError(
                f"{path}: malformed checkpoint: '{key}' must be an integer >= 0, got "
                f"{config.short_repr(state[key])}"
            )
    if not isinstance(state["params"], dict):
        raise CheckpointError(
            f"{path}: malformed checkpoint: 'params' must be a mapping, got "
            f"{type(state['params']).__name__}"
        )
    for key, kinds in (("optimizer", (dict, type(None))), ("metrics", dict), ("best", dict)):
        if key in state and not isinstance(state[key], kinds):
            raise CheckpointError(
                f"{path}: malformed checkpoint: '{key}' has type {type(state[key]).__name__}"
            )
    # (tensors read onto the meta device have no values to check: eval reads the params so)
    bad = [
        k
        for k, v in model.items()
        if v.is_floating_point() and not v.is_meta and not bool(torch.isfinite(v).all())
    ]
    if bad:
        raise CheckpointError(
            f"{path}: {len(bad)} weight tensors hold NaN or inf (e.g. {bad[0]}); the training "
            "that wrote this checkpoint diverged"
        )


def _to_cpu(obj: Any) -> Any:
    if isinstance(obj, torch.Tensor):
        return obj.detach().cpu()
    if isinstance(obj, dict):
        return {k: _to_cpu(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_to_cpu(v) for v in obj]
    return obj


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Read and check a checkpoint dict (``weights_only=True``); problems are one-line errors.

    ``map_location="meta"`` reads the structure and params without the tensors' values (and
    without computing anything: evaluation fixes its CPU kernels after that read)."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: checkpoint not found (run the train stage first)")
    try:
        state = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as err:  # any unpickling failure means "not one of ours"
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise CheckpointError(
            f"{path}: not a thermodepth checkpoint (cannot be read with weights_only=True: {first})"
        ) from None
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        found = state.get("format") if isinstance(state, dict) else type(state).__name__
        raise CheckpointError(
            f"{path}: not a thermodepth checkpoint (format {config.short_repr(found)}, expected "
            f"{FORMAT!r})"
        )
    missing = [k for k in _REQUIRED_KEYS if k not in state]
    if missing:
        raise CheckpointError(f"{path}: incomplete checkpoint (missing {', '.join(missing)})")
    _check_structure(state, path)
    return state


def checkpoint_params(state: dict[str, Any], path: str | Path) -> Params:
    """The resolved :class:`Params` stored in a checkpoint (one-line error on a schema change).

    Keys of :data:`KEYS_ADDED` that the stored params lack get their former behaviour's value.
    """
    stored = state["params"]
    if isinstance(stored, dict):
        stored = {k: dict(v) if isinstance(v, dict) else v for k, v in stored.items()}
        for (section, key), value in KEYS_ADDED.items():
            if isinstance(stored.get(section), dict) and key not in stored[section]:
                stored[section][key] = value
    try:
        return params_from_dict(stored, source=f"{path} (stored params)")
    except ParamsError as err:
        raise CheckpointError(
            f"{err} — the checkpoint was written by an incompatible version"
        ) from None


def load_state_strict(
    model: torch.nn.Module, state_dict: dict[str, torch.Tensor], path: str | Path
) -> None:
    """``model.load_state_dict(strict=True)`` with a one-line summary of any mismatch."""
    own = model.state_dict()
    missing = [k for k in own if k not in state_dict]
    unexpected = [k for k in state_dict if k not in own]
    shape = [
        k for k in own if k in state_dict and tuple(own[k].shape) != tuple(state_dict[k].shape)
    ]
    if missing or unexpected or shape:
        parts = []
        if missing:
            parts.append(f"{len(missing)} missing keys (e.g. {missing[0]})")
        if unexpected:
            parts.append(f"{len(unexpected)} unexpected keys (e.g. {unexpected[0]})")
        if shape:
            k = shape[0]
            parts.append(
                f"{len(shape)} shape mismatches (e.g. {k}: checkpoint {tuple(state_dict[k].shape)}"
                f" vs model {tuple(own[k].shape)})"
            )
        raise CheckpointError(f"{path}: architecture mismatch: {'; '.join(parts)}")
    model.load_state_dict(state_dict, strict=True)


def load_model(path: str | Path, device: torch.device) -> tuple[Any, Params]:
    """Rebuild the :class:`~thermodepth.models.DepthPoseNet` stored in ``path`` (eval mode).

    The network is constructed from the checkpoint's own ``model`` params (not the current
    params.yaml), so a checkpoint always loads into the architecture it was trained with.

    Returns:
        ``(model, params)``: the network on ``device`` in eval mode, and the stored params.
    """
    return model_from_state(load_checkpoint(path), path, device)


def model_from_state(
    state: dict[str, Any], path: str | Path, device: torch.device
) -> tuple[Any, Params]:
    """:func:`load_model` on a checkpoint already read by :func:`load_checkpoint`."""
    from thermodepth.models import DepthPoseNet  # the networks module is heavy; import on use

    params = checkpoint_params(state, path)
    # Never read the ImageNet file here: the checkpoint provides every weight.
    model = DepthPoseNet(params.model, load_pretrained=False)
    load_state_strict(model, state["model"], path)
    model.to(device)
    model.eval()
    return model, params


def stored_input_range(state: dict[str, Any], path: str | Path) -> InputRange | None:
    """The training input range a checkpoint stores (None: written before it was stored)."""
    if "input_range" not in state:
        return None
    try:
        return InputRange.from_dict(state["input_range"], str(path))
    except ValueError as err:
        raise CheckpointError(str(err)) from None
