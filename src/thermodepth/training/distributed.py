"""Data-parallel training: torch.distributed + DistributedDataParallel, launched by torchrun.

``train.distributed.world_size`` processes share each global batch of ``train.batch_size``
samples; rank ``r`` loads the keys ``r, r + W, ...`` of the epoch's seeded order
(:class:`~thermodepth.training.dataset.EpochSampler`), so together the ranks see exactly the
one-process batch of every step. DDP averages the gradients (an all-reduce per bucket during
``backward``), every rank applies the same Adam step, and rank 0 alone validates, writes
checkpoints, metrics and figures, and logs to MLflow.

What stays as in one process, and what does not:

* the samples, their augmentation and the step count (the keys seed the augmentation);
* ``batch_norm: sync`` (torch.nn.SyncBatchNorm, CUDA only): batch statistics over the global
  batch, as in one process; ``local``: each rank normalizes with its shard's statistics (the
  forward pass differs; the checkpoint keeps rank 0's running statistics, which DDP broadcasts
  to the other ranks before every forward);
* the loss of a step is the mean of the ranks' losses. The photometric and geometry terms are
  masked means over the valid pixels of a batch, so the mean of per-shard masked means weighs
  the shards equally where one process weighs them by their valid-pixel counts: a small
  difference even with ``sync`` (measured in docs/training.md).

The launch: ``pipeline/train.py`` relaunches itself as ``torchrun --standalone
--nproc-per-node W`` when ``world_size > 1`` and it was not started by torchrun
(:func:`torchrun_command`); on several machines torchrun is started by hand on each with a
rendezvous endpoint (README). A killed rank makes torchrun stop the others; the next run resumes
every rank from rank 0's ``last.pt`` (broadcast, so nodes need no shared checkpoint folder).
"""

from __future__ import annotations

import datetime
import os
import sys
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import torch
import torch.distributed as dist

from thermodepth.params import TrainParams
from thermodepth.stage import StageError

# The environment torchrun gives each worker.
_ENV_KEYS = ("RANK", "WORLD_SIZE", "LOCAL_RANK")
# Rank 0 validates and writes checkpoints while the others wait in the next collective:
# longer than PyTorch's default (10 min with NCCL) so a long validation is not taken for a hang.
COLLECTIVE_TIMEOUT = datetime.timedelta(hours=2)
# Logged per-step values that are counts over the batch (summed over ranks); the rest are means.
_SUMMED_LOGS = ("valid_pixels",)


@dataclass(frozen=True)
class Ranks:
    """This process's place in the job; the default is the single-process run."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def is_main(self) -> bool:
        """Rank 0: the one that validates, writes outputs and logs."""
        return self.rank == 0

    @property
    def enabled(self) -> bool:
        """More than one process (torch.distributed is initialized)."""
        return self.world_size > 1


def launched_by_torchrun() -> bool:
    """True inside a worker started by torchrun (its ``RANK``/``WORLD_SIZE``/``LOCAL_RANK``)."""
    return all(k in os.environ for k in _ENV_KEYS)


def env_rank() -> int:
    """This worker's global rank (0 outside torchrun)."""
    return int(os.environ.get("RANK", "0"))


def torchrun_command(world_size: int, argv: Sequence[str]) -> list[str]:
    """The command that reruns ``argv`` (script and arguments) as ``world_size`` local workers.

    ``python -m torch.distributed.run`` is the ``torchrun`` console script, from this
    interpreter (the venv's ``torchrun`` need not be on PATH); ``--standalone`` picks a free
    local rendezvous port. ``--max-restarts 0``: a failed worker stops the job, and the next run
    resumes from ``last.pt`` (by hand, ``--max-restarts N`` makes torchrun do that itself).
    """
    return [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--standalone",
        f"--nproc-per-node={world_size}",
        "--max-restarts=0",
        *argv,
    ]


def resolve_backend(backend: str, device: torch.device) -> str:
    """``auto``: ``nccl`` on CUDA, ``gloo`` on CPU; an explicit choice as given."""
    if backend == "auto":
        return "nccl" if device.type == "cuda" else "gloo"
    return backend


def check_config(tp: TrainParams, device: torch.device) -> None:
    """One-line ``StageError`` for a data-parallel setting that cannot run on ``device``.

    (A world size that does not divide the batch is refused when params.yaml is read.)
    """
    d = tp.distributed
    if d.world_size == 1:
        return
    backend = resolve_backend(d.backend, device)
    if backend == "nccl" and device.type != "cuda":
        raise StageError(
            "train.distributed.backend nccl needs CUDA, but training runs on the CPU "
            f"(train.device {tp.device}; CUDA available: {torch.cuda.is_available()}); "
            "use backend gloo or auto"
        )
    if d.batch_norm == "sync" and device.type != "cuda":
        raise StageError(
            "train.distributed.batch_norm sync uses torch.nn.SyncBatchNorm, which PyTorch runs "
            "on CUDA only, but training runs on the CPU; use batch_norm local (per-process "
            "statistics, docs/training.md)"
        )


@contextmanager
def process_group(tp: TrainParams, device: torch.device) -> Iterator[tuple[Ranks, torch.device]]:
    """Join the torchrun job (or stay alone) for the block; yields this rank and its device.

    With ``world_size: 1`` nothing is initialized and ``device`` is returned unchanged.
    Under torchrun the job's ``WORLD_SIZE`` must equal ``train.distributed.world_size`` (it
    changes the results, so params.yaml — not the launcher — decides it). On CUDA each rank
    uses GPU ``LOCAL_RANK``.
    """
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world != tp.distributed.world_size:
        raise StageError(
            f"the job has {world} processes (torchrun: nnodes x nproc-per-node) but "
            f"train.distributed.world_size is {tp.distributed.world_size}; they must agree "
            "(the world size changes the results, so it is a param)"
        )
    if world == 1:
        yield Ranks(), device
        return
    check_config(tp, device)
    ranks = Ranks(int(os.environ["RANK"]), world, int(os.environ["LOCAL_RANK"]))
    if device.type == "cuda":
        torch.cuda.set_device(ranks.local_rank)
        device = torch.device("cuda", ranks.local_rank)
    dist.init_process_group(
        resolve_backend(tp.distributed.backend, device), timeout=COLLECTIVE_TIMEOUT
    )
    try:
        yield ranks, device
    finally:
        dist.destroy_process_group()


def data_parallel(
    module: torch.nn.Module, ranks: Ranks, device: torch.device, find_unused_parameters: bool
) -> torch.nn.parallel.DistributedDataParallel:
    """``module`` wrapped in DDP (parameters and buffers broadcast from rank 0 here).

    ``broadcast_buffers`` (DDP's default) copies rank 0's batch-norm running statistics to the
    other ranks before every forward, so all ranks hold rank 0's (what the checkpoint stores).
    """
    return torch.nn.parallel.DistributedDataParallel(
        module,
        device_ids=[ranks.local_rank] if device.type == "cuda" else None,
        find_unused_parameters=find_unused_parameters,
    )


def sync_batch_norm(model: torch.nn.Module) -> None:
    """Replace every ``BatchNorm*d`` inside ``model`` by a ``SyncBatchNorm``, in place: the same
    parameter and buffer tensors (the optimizer's groups stay valid) and state-dict keys (the
    checkpoint loads into the plain model)."""
    if isinstance(model, torch.nn.modules.batchnorm._BatchNorm):
        raise TypeError("sync_batch_norm: converts the batch norms inside a model, not one")
    converted = torch.nn.SyncBatchNorm.convert_sync_batchnorm(model)
    assert converted is model  # a non-BN root is converted in place


def broadcast(obj: Any, ranks: Ranks) -> Any:
    """Rank 0's ``obj`` on every rank (pickled; no shared file system needed)."""
    if not ranks.enabled:
        return obj
    box = [obj if ranks.is_main else None]
    dist.broadcast_object_list(box, src=0)
    return box[0]


def reduce_logs(logs: dict[str, float], ranks: Ranks) -> dict[str, float]:
    """Per-step logs over the global batch: means over the ranks (counts summed).

    Every rank gets the same numbers (all-reduce in float64, keys in sorted order)."""
    if not ranks.enabled:
        return logs
    keys = sorted(logs)
    values = torch.tensor([logs[k] for k in keys], dtype=torch.float64)
    if dist.get_backend() == "nccl":  # NCCL reduces CUDA tensors only: this rank's GPU
        values = values.to(torch.device("cuda", ranks.local_rank))
    dist.all_reduce(values)
    return {
        k: float(v) if k in _SUMMED_LOGS else float(v) / ranks.world_size
        for k, v in zip(keys, values.cpu().tolist(), strict=True)
    }


def mean_over_ranks(counts: torch.Tensor) -> torch.Tensor:
    """The mean of ``counts`` (any shape, detached) over the ranks: every rank gets the same.

    The denominators of the masked means in data-parallel training
    (:func:`thermodepth.losses.compute_losses`'s ``count_reduce``): with each rank dividing its
    sums by the mean count, DDP's average of the ranks' gradients is the gradient of the sums of
    the global batch divided by its counts, as in one process. Dividing by its own count instead
    would weight every rank equally, whatever its share of the valid pixels.
    """
    total = counts.detach().clone()
    dist.all_reduce(total)
    return total / dist.get_world_size()


def barrier(ranks: Ranks) -> None:
    """Wait for every rank (no-op in one process)."""
    if ranks.enabled:
        dist.barrier()
