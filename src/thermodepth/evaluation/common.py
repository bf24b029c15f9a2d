"""What the depth and the pose evaluation share: the evaluated checkpoint and its description."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from thermodepth.checkpoint import checkpoint_path, load_checkpoint, load_model
from thermodepth.config import to_dict
from thermodepth.params import Params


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
) -> tuple[Any, Params, int, str | None]:
    """Model, its params, its epoch and the MLflow run id of its training (None: untracked).

    Sets the intra-op thread count to the one the model was trained with (``train.threads`` of
    its params): test metrics, too, should not depend on the machine's core count.
    """
    path = checkpoint_path(checkpoint_dir, name)
    model, params = load_model(path, device)
    torch.set_num_threads(params.train.threads)
    state = load_checkpoint(path)
    return model, params, int(state["epoch"]), state.get("mlflow_run_id")


def run_params(params: Params, out: dict[str, Any]) -> dict[str, Any]:
    """The MLflow params of an eval run: the ``eval`` section, the checkpoint and its method.

    ``out``: the stage's metrics dict (``checkpoint``, ``epoch``, ``method``)."""
    return {
        "eval": to_dict(params.eval),
        "checkpoint": {"name": out["checkpoint"], "epoch": out["epoch"]},
        "method": out["method"],
    }
