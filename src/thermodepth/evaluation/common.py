"""What the depth and the pose evaluation share: the evaluated checkpoint and its description."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from thermodepth.checkpoint import (
    checkpoint_params,
    checkpoint_path,
    load_checkpoint,
    model_from_state,
)
from thermodepth.config import to_dict
from thermodepth.cpu_kernels import apply_cpu_kernels
from thermodepth.fileio import sha256_file
from thermodepth.params import Params


@dataclass(frozen=True)
class Evaluated:
    """Which checkpoint an eval stage evaluates, for the lineage of its MLflow run.

    ``sha256``: of the file's bytes; the training run that wrote it carries it as a tag
    (``tracking.checkpoint_tag``), which is how the eval run finds that run. ``stored_run_id``:
    the ``mlflow_run_id`` that checkpoints of older versions carry (None in current ones: a run
    id in the checkpoint made every retrain's bytes differ)."""

    name: str
    sha256: str
    stored_run_id: str | None


def method_info(params: Params) -> dict[str, Any]:
    """What was run, from the checkpoint's own params (for the results table)."""
    return {
        "mapping": params.mapping.method,
        "mode": params.train.mode,
        "encoder": params.model.encoder,
        "resolution": f"{params.train.height}x{params.train.width}",
        "epochs": params.train.epochs,
    }


def load_evaluated(
    checkpoint_dir: str | Path, name: str, device: torch.device
) -> tuple[Any, Params, int, Evaluated]:
    """Model, its params, its epoch and its identity (:class:`Evaluated`).

    Sets the CPU kernels and the intra-op thread count to those the model was trained with
    (``train.cpu_kernels``, ``train.threads`` of its params), before anything is computed: test
    metrics, too, should not depend on the machine's CPU or core count. The params are read
    first onto the meta device, which computes nothing (loading tensors onto the CPU would fix
    PyTorch's kernels before :func:`~thermodepth.cpu_kernels.apply_cpu_kernels` ran).
    """
    path = checkpoint_path(checkpoint_dir, name)
    trained = checkpoint_params(load_checkpoint(path, map_location="meta"), path)
    apply_cpu_kernels(trained.train.cpu_kernels)
    torch.set_num_threads(trained.train.threads)
    state = load_checkpoint(path)
    model, params = model_from_state(state, path, device)
    stored = state.get("mlflow_run_id")
    evaluated = Evaluated(name, sha256_file(path), stored if isinstance(stored, str) else None)
    return model, params, int(state["epoch"]), evaluated


def run_params(params: Params, out: dict[str, Any]) -> dict[str, Any]:
    """The MLflow params of an eval run: the ``eval`` section, the checkpoint and its method.

    ``out``: the stage's metrics dict (``checkpoint``, ``epoch``, ``method``)."""
    return {
        "eval": to_dict(params.eval),
        "checkpoint": {"name": out["checkpoint"], "epoch": out["epoch"]},
        "method": out["method"],
    }
