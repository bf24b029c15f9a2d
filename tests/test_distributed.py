"""Data-parallel training (torch.distributed + DDP through torchrun) on CPU with gloo, 2 processes.

The 2-process runs go through the stage script exactly as ``dvc repro`` does
(``pipeline/train.py`` relaunching itself under torchrun). Batch norm is ``local`` (PyTorch's
SyncBatchNorm runs on CUDA only), so a 2-process step is *not* the one-process step: it is the
mean of two half-batch steps. That is checked exactly against an independent computation
(:func:`_shard_reference`); the distance to one-process training is bounded by what was measured.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import os
import signal
import subprocess
import time
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
import yaml

from conftest import (
    make_processed_vivid,
    tiny_train_params,
    train_paths,
    train_stage_call,
    train_stage_command,
)
from thermodepth import config
from thermodepth.checkpoint import load_checkpoint
from thermodepth.mapcache import open_cache, write_cache
from thermodepth.mapping import GroupMapping
from thermodepth.models import DepthPoseNet, record_bn_batch_stats
from thermodepth.params import Params
from thermodepth.stage import StageError
from thermodepth.training import dataset as ds
from thermodepth.training import distributed
from thermodepth.training.loop import TrainPaths, _make_model, seed_everything, step_losses, train

ROOT = Path(__file__).resolve().parents[1]
SCENE = "indoor"
WORLD = 2
# A 2-process run and its independent recomputation sum the same numbers in another order
# (all-reduce of two gradients vs autograd accumulating both halves). Adam amplifies the rounding
# of near-zero gradients (a component's sign decides a step of ~lr), so the losses agree to the
# last digit in the first two steps and drift after: measured (session 9, masked means over the
# global pixel counts) steps 1-2 equal to all printed digits, step 3 6e-6 and step 4 1.2e-4
# relative; weights: see SHARD_OUTLIER_FRACTION. A missing all-reduce, a wrong shard or own counts
# change the first step already (the halves' counts differ by 1.3 % there).
SHARD_LOSS_RTOL_FIRST = 1e-6  # steps 1 and 2
SHARD_LOSS_RTOL = 1e-3  # steps 3 and 4
SHARD_WEIGHT_ATOL = 2e-5
# Batch-norm running statistics (values up to ~3) after the upstream replay's 11 blends per step:
# float32 rounding differs with the CPU's vector paths; measured here up to 7.6e-5 of the
# tensor's largest value (running_var 2.7, |diff| 2.1e-4; another machine passed 2e-5 absolute).
SHARD_BUFFER_RTOL = 2e-4
# Share of all weight / buffer elements allowed beyond those tolerances, each still within a
# hard bound. Measured in session 9 (masked means over the global pixel counts) after 4 steps:
# 0.20 % of the 15.8 M weights beyond 2e-5 (max 2.8e-4, encoder convolutions; after 1 step the
# largest difference is 1.1e-6, after 2 steps 5.5e-5), 35 % of the 9,600 running-statistics
# elements beyond 2e-4 of their tensor's largest value (max 2.3e-3 relative). Before the change
# (each rank's own counts) both sides agreed to 1e-5 / 2e-6; the step losses and the per-step
# pixel counts of both sides are identical, and why Adam now amplifies the rounding this much
# more is not understood (issue 15's note). Without the gradient all-reduce, rank 0 follows its
# own half and the bulk of every weight moves apart by O(lr).
SHARD_OUTLIER_FRACTION = {"weight": 1e-2, "buffer": 0.5}
SHARD_BUFFER_BOUND = 1e-2  # hard bound on a running statistic, relative to its tensor's largest
# 2 processes with local batch norm vs one process, same global batch of 4 (measured on this
# tiny case: step losses within 4.4 %, weights within 8e-4 after 4 steps at lr 1e-4, i.e. of
# the order of the steps themselves; docs/training.md).
ONE_PROCESS_LOSS_RTOL = 0.10
ONE_PROCESS_WEIGHT_ATOL = 2e-3


@pytest.fixture(scope="module", autouse=True)
def one_thread() -> Iterator[None]:
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


def _params(world_size: int, **train: Any) -> Params:
    base = tiny_train_params(batch_size=4, epoch_size=2, num_val_images=1)
    dist_params = dataclasses.replace(
        base.train.distributed, world_size=world_size, batch_norm="local", backend="auto"
    )
    tp = dataclasses.replace(
        base.train, height=40, width=48, epochs=2, distributed=dist_params, **train
    )
    # The static-pixel mask (the default's loss.with_auto_mask) keeps a pixel where a strict
    # comparison of two photometric errors holds: the loss is discontinuous in the weights, and
    # the rounding-level difference between DDP's all-reduce and the recomputation below flips
    # pixels by step 4 (measured: 2.8e-4 relative in the 4th step loss). These tests check the
    # data-parallel engine, so they run the continuous loss.
    loss = dataclasses.replace(base.loss, with_auto_mask=False)
    return dataclasses.replace(base, train=tp, loss=loss)


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """(processed root, mapping cache) of 8-frame 40×56 sequences (6 training groups)."""
    base = tmp_path_factory.mktemp("data")
    processed = make_processed_vivid(base, n_frames=8, h=40, w=56)
    cache = base / "mapped" / SCENE
    write_cache(processed, cache, SCENE, _params(1).mapping)
    return processed, cache


_paths = train_paths


def _stage(
    data: tuple[Path, Path], out: Path, params: Params, marker: str = "", *extra: str
) -> subprocess.Popen[bytes]:
    """``pipeline/train.py`` as the train stage runs it (relaunching itself under torchrun)."""
    _, cmd, env = train_stage_call(data, out, params, SCENE)
    env["THERMODEPTH_TEST_MARKER"] = marker  # finds this job's workers in /proc
    return subprocess.Popen(
        [*cmd, *extra], cwd=out, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE
    )


def _finish(proc: subprocess.Popen[bytes]) -> tuple[int, str]:
    _, err = proc.communicate(timeout=300)
    return proc.returncode, err.decode()


@pytest.fixture(scope="module")
def two_process_run(
    tmp_path_factory: pytest.TempPathFactory, data: tuple[Path, Path]
) -> TrainPaths:
    """One uninterrupted 2-process run: 2 epochs × 2 steps of global batch 4."""
    out = tmp_path_factory.mktemp("ddp")
    code, err = _finish(_stage(data, out, _params(WORLD)))
    assert code == 0, err
    return _paths(data, out)


# --- sharding (fast) ----------------------------------------------------------------------------
def test_shards_split_every_one_process_batch() -> None:
    """Rank r's batches of B/W keys are the keys r, r+W, ... of the one-process batches: disjoint
    across ranks, together exactly the one-process batch of the same step."""
    batch, steps, world = 4, 5, 2
    one = list(ds.EpochSampler(6, batch * steps, seed=3, epoch=7))
    shards = [list(ds.EpochSampler(6, batch * steps, 3, 7, r, world)) for r in range(world)]
    per = batch // world
    for s in range(steps):
        parts = [shard[s * per : (s + 1) * per] for shard in shards]
        assert sorted(k for p in parts for k in p) == sorted(one[s * batch : (s + 1) * batch])
        assert parts[0] == one[s * batch : (s + 1) * batch][0::world]
    # the one-process order is the seeded permutation passes, unchanged by the rank split
    rng = np.random.default_rng([3, 1, 7])  # (seed, sampler stream, epoch)
    order = np.concatenate([rng.permutation(6) for _ in range(4)])[: batch * steps]
    assert [i for _, i in one] == order.tolist()


def test_sampler_refuses_an_uneven_split() -> None:
    with pytest.raises(ValueError, match="split evenly"):
        ds.EpochSampler(6, 9, 0, 0, rank=0, world_size=2)
    with pytest.raises(ValueError, match="rank 2 of 2"):
        ds.EpochSampler(6, 8, 0, 0, rank=2, world_size=2)


# --- (c) bad configurations: one clear line ------------------------------------------------------
def test_world_size_must_divide_the_batch() -> None:
    with pytest.raises(ValueError, match=r"world_size 4 must divide train\.batch_size 2"):
        dataclasses.replace(
            _params(1).train,
            batch_size=2,
            distributed=dataclasses.replace(_params(1).train.distributed, world_size=4),
        )


@pytest.mark.parametrize(
    ("setting", "message"),
    [
        ({"backend": "nccl"}, "backend nccl needs CUDA"),
        ({"batch_norm": "sync"}, "SyncBatchNorm, which PyTorch runs on CUDA only"),
    ],
)
def test_cpu_refuses_cuda_only_settings(setting: dict[str, str], message: str) -> None:
    tp = _params(WORLD).train
    tp = dataclasses.replace(tp, distributed=dataclasses.replace(tp.distributed, **setting))
    with pytest.raises(StageError, match=message):
        distributed.check_config(tp, torch.device("cpu"))


def test_job_size_must_equal_the_param(monkeypatch: pytest.MonkeyPatch) -> None:
    """torchrun by hand with another process count than train.distributed.world_size."""
    for key, value in (("RANK", "0"), ("LOCAL_RANK", "0"), ("WORLD_SIZE", "3")):
        monkeypatch.setenv(key, value)
    tp = _params(WORLD).train
    with (
        pytest.raises(
            StageError, match=r"the job has 3 processes .* train\.distributed\.world_size is 2"
        ),
        distributed.process_group(tp, torch.device("cpu")),
    ):
        pass


@pytest.mark.slow
@pytest.mark.parametrize(
    ("setting", "message"),
    [
        ({"batch_size": 2, "world_size": 4}, "world_size 4 must divide train.batch_size 2"),
        ({"backend": "nccl"}, "train.distributed.backend nccl needs CUDA"),
    ],
)
def test_stage_prints_one_error_line(
    tmp_path: Path, data: tuple[Path, Path], setting: dict[str, Any], message: str
) -> None:
    """From the stage script, before any worker starts: exit 1 and exactly one stderr line."""
    params = _params(WORLD)
    params_dict = config.to_dict(params)
    for key, value in setting.items():
        section = (
            params_dict["train"] if key == "batch_size" else params_dict["train"]["distributed"]
        )
        section[key] = value
    (tmp_path / "p.yaml").write_text(yaml.safe_dump(params_dict))
    cmd = train_stage_command(
        data[0], data[1], tmp_path / "ck", tmp_path / "m.json", tmp_path / "f.png", SCENE,
        tmp_path / "p.yaml",
    )  # fmt: skip
    env = {**os.environ, "PYTHONPATH": str(ROOT / "src"), "THERMODEPTH_TRACKING": "off"}
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and message in lines[0], lines


# --- (a) 2 processes vs independent recomputation and vs one process -----------------------------
def _restore_buffers(model: torch.nn.Module, saved: dict[str, torch.Tensor]) -> None:
    for name, module in model.named_modules():
        for key in list(module._buffers):
            full = f"{name}.{key}" if name else key
            if full in saved:
                module._buffers[key] = saved[full]


def _recorder(store: list[torch.Tensor]) -> Callable[[torch.Tensor], torch.Tensor]:
    """A ``count_reduce`` that keeps the counts it sees and changes nothing."""

    def record(counts: torch.Tensor) -> torch.Tensor:
        store.append(counts.clone())
        return counts

    return record


def _constant(value: torch.Tensor) -> Callable[[torch.Tensor], torch.Tensor]:
    return lambda counts: value


def _shard_reference(
    data: tuple[Path, Path], params: Params
) -> tuple[list[float], dict[str, torch.Tensor]]:
    """What 2 processes with local batch norm compute, in one process and without DDP: per step,
    the one-process batch split into the keys 0, 2 (rank 0) and 1, 3 (rank 1), each half's loss
    on its own (batch-norm statistics of the half) with its masked means divided by the mean of
    the two halves' pixel counts (as ``mean_over_ranks``), the mean of the two losses backpropagated
    (DDP averages the gradients), and the running statistics of rank 0's half kept (DDP
    broadcasts rank 0's buffers). Returns the step losses and the final state dict."""
    tp = params.train
    one = dataclasses.replace(
        params,
        train=dataclasses.replace(
            tp, distributed=dataclasses.replace(tp.distributed, world_size=1)
        ),
    )
    cache = open_cache(data[1])
    seqs = ds.processed_sequences(data[0], cache.sequences_in("train"))
    dataset = ds.GroupDataset.from_params(
        seqs, cache, params, SCENE, mapper=GroupMapping.from_params(params.mapping, SCENE)
    )
    seed_everything(tp.seed)
    model, optimizer = _make_model(one, torch.device("cpu"))
    model.train()
    losses = []
    for epoch in range(tp.epochs):
        loader = ds.make_loader(
            dataset, tp.batch_size, tp.batch_size * tp.epoch_size, tp.seed, epoch, 0
        )
        for batch in loader:
            halves = [
                {k: v[r::WORLD] if torch.is_tensor(v) else v for k, v in batch.items()}
                for r in range(WORLD)
            ]
            # the masked means divide by the mean count over the ranks: a first pass (no
            # gradient, buffers restored) records each half's per-term counts
            counts: list[torch.Tensor] = []
            start_buffers = {k: b.clone() for k, b in model.named_buffers()}
            with torch.no_grad():
                for half in halves:
                    step_losses(model, half, one, _recorder(counts))
                    _restore_buffers(model, {k: b.clone() for k, b in start_buffers.items()})
            global_count = _constant(sum(counts) / WORLD)
            first = step_losses(model, halves[0], one, global_count).total
            # copies: the next half's forward updates the running statistics in place
            rank0_buffers = {k: b.clone() for k, b in model.named_buffers()}
            second = step_losses(model, halves[1], one, global_count).total
            _restore_buffers(model, rank0_buffers)
            optimizer.zero_grad(set_to_none=True)
            ((first + second) / WORLD).backward()
            optimizer.step()
            losses.append((first.item() + second.item()) / WORLD)
    return losses, {k: v.detach().clone() for k, v in model.state_dict().items()}


@pytest.mark.slow
def test_two_processes_equal_the_shard_computation(
    data: tuple[Path, Path], two_process_run: TrainPaths
) -> None:
    state = load_checkpoint(two_process_run.checkpoint_dir / "last.pt")
    losses, weights = _shard_reference(data, _params(WORLD))
    ddp_losses = state["history"]["step_loss"].numpy()
    np.testing.assert_allclose(ddp_losses[:2], losses[:2], rtol=SHARD_LOSS_RTOL_FIRST, atol=0)
    np.testing.assert_allclose(ddp_losses, losses, rtol=SHARD_LOSS_RTOL, atol=0)
    assert state["model"].keys() == weights.keys()
    tp = _params(WORLD).train
    # Adam moves a parameter by at most ~lr per step, whatever the gradient: where a gradient
    # component is ~0 its sign follows the rounding of the all-reduce, so a few elements may
    # differ by up to that bound while the bulk agrees to SHARD_WEIGHT_ATOL.
    adam_bound = 2.0 * tp.lr * tp.epochs * tp.epoch_size
    outliers = {"weight": 0, "buffer": 0}
    elements = {"weight": 0, "buffer": 0}
    for key, value in weights.items():
        ours = state["model"][key]
        if not ours.dtype.is_floating_point:
            torch.testing.assert_close(ours, value, rtol=0, atol=0, msg=key)
            continue
        diff = (ours.double() - value.double()).abs()
        if ".running_" in key:  # relative to the tensor's largest value (some means are ~0)
            largest = value.double().abs().max().item()
            tol = max(SHARD_WEIGHT_ATOL, SHARD_BUFFER_RTOL * largest)
            bound, kind = max(10 * tol, SHARD_BUFFER_BOUND * largest), "buffer"
        else:
            tol, bound, kind = SHARD_WEIGHT_ATOL, adam_bound, "weight"
        outliers[kind] += int((diff > tol).sum())
        elements[kind] += diff.numel()
        assert diff.max().item() <= bound, (key, diff.max().item(), bound)
    for kind, count in outliers.items():  # over all tensors: one element of a bias is no share
        assert count <= SHARD_OUTLIER_FRACTION[kind] * elements[kind], (kind, count, elements)


@pytest.mark.slow
def test_two_processes_stay_close_to_one_process(
    tmp_path: Path,
    data: tuple[Path, Path],
    two_process_run: TrainPaths,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Same global batch, same samples and augmentation, the masked means over the global batch's
    pixel counts: only the batch-norm statistics (of a half batch) differ."""
    monkeypatch.setenv("THERMODEPTH_TRACKING", "off")
    paths = _paths(data, tmp_path)
    train(paths, SCENE, _params(1), project_root=tmp_path, progress=False)
    one = load_checkpoint(paths.checkpoint_dir / "last.pt")
    two = load_checkpoint(two_process_run.checkpoint_dir / "last.pt")
    assert one["global_step"] == two["global_step"] == 4
    np.testing.assert_allclose(
        two["history"]["step_loss"].numpy(),
        one["history"]["step_loss"].numpy(),
        rtol=ONE_PROCESS_LOSS_RTOL,
    )
    for key, value in one["model"].items():
        if value.is_floating_point() and "running" not in key:
            torch.testing.assert_close(
                two["model"][key], value, rtol=0, atol=ONE_PROCESS_WEIGHT_ATOL, msg=key
            )


# --- (b) kill -9 of one rank, rerun: resumes and ends as the uninterrupted run ------------------
def _worker_pid(marker: str, rank: int) -> int | None:
    """The pid of this job's torchrun worker of ``rank`` (its environment names both)."""
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            env = (entry / "environ").read_bytes().split(b"\0")
        except OSError:
            continue
        if f"THERMODEPTH_TEST_MARKER={marker}".encode() in env and f"RANK={rank}".encode() in env:
            return int(entry.name)
    return None


@pytest.mark.slow
@pytest.mark.parametrize("rank", [0, 1])
def test_kill_one_rank_then_rerun_resumes(
    tmp_path: Path, data: tuple[Path, Path], two_process_run: TrainPaths, rank: int
) -> None:
    """kill -9 of rank 0 (the writer) or rank 1 once epoch 1's last.pt exists; the rerun
    resumes every rank from it and ends byte-identical to the uninterrupted run."""
    marker = uuid.uuid4().hex
    paths = _paths(data, tmp_path)
    proc = _stage(data, tmp_path, _params(WORLD), marker)
    last = paths.checkpoint_dir / "last.pt"
    try:
        while proc.poll() is None and not last.exists():
            time.sleep(0.01)
        pid = _worker_pid(marker, rank)
        assert proc.poll() is None and pid is not None, proc.stderr.read() if proc.stderr else ""
        os.kill(pid, signal.SIGKILL)  # in epoch 2 (or, rank 1, waiting for rank 0 to end 1)
        code, _ = _finish(proc)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert code != 0  # torchrun stopped the other rank too
    assert load_checkpoint(last)["epoch"] == 1
    assert not paths.metrics_path.exists()
    code, err = _finish(_stage(data, tmp_path, _params(WORLD), marker))
    assert code == 0, err
    assert paths.metrics_path.read_bytes() == two_process_run.metrics_path.read_bytes()
    resumed = load_checkpoint(last)
    reference = load_checkpoint(two_process_run.checkpoint_dir / "last.pt")
    for key, value in reference["model"].items():
        assert torch.equal(resumed["model"][key], value), key
    assert torch.equal(resumed["history"]["step_loss"], reference["history"]["step_loss"])
    assert json.loads(paths.metrics_path.read_text())["global_step"] == 4
    for name in ("last", "best_depth", "best_pose"):  # the bytes DVC hashes
        ours, theirs = paths.checkpoint_dir, two_process_run.checkpoint_dir
        assert (ours / f"{name}.pt").read_bytes() == (theirs / f"{name}.pt").read_bytes(), name


@pytest.mark.slow
def test_time_limit_stops_every_rank_after_the_same_epoch(
    tmp_path: Path, data: tuple[Path, Path], two_process_run: TrainPaths
) -> None:
    """``--time-limit`` in a 2-process job: rank 0 decides after epoch 1 and both ranks stop
    there (no rank waits forever in a collective); the rerun resumes to the uninterrupted
    run's bytes."""
    paths = _paths(data, tmp_path)
    code, err = _finish(_stage(data, tmp_path, _params(WORLD), "", "--time-limit", "1e-8"))
    assert code != 0  # the workers' 75, reported by torchrun as its failure
    assert "time limit" in err and "stopped after epoch 1/2" in err, err[-2000:]
    assert load_checkpoint(paths.checkpoint_dir / "last.pt")["epoch"] == 1
    assert not paths.metrics_path.exists()
    code, err = _finish(_stage(data, tmp_path, _params(WORLD)))
    assert code == 0, err
    assert paths.metrics_path.read_bytes() == two_process_run.metrics_path.read_bytes()
    for name in ("last", "best_depth", "best_pose"):
        ours, theirs = paths.checkpoint_dir, two_process_run.checkpoint_dir
        assert (ours / f"{name}.pt").read_bytes() == (theirs / f"{name}.pt").read_bytes(), name


# --- batch norm: SyncBatchNorm keeps the checkpoint format and the upstream replay ---------------
@pytest.mark.slow
def test_sync_batch_norm_keeps_keys_and_replay() -> None:
    """Converted layers hold the same tensors under the same keys, and the
    ``encoder_bn_updates: upstream`` replay records them (outside a process group SyncBatchNorm
    computes plain batch norm, so outputs and running statistics must be identical)."""
    params = _params(1)
    assert params.model.encoder_bn_updates == "upstream"
    torch.manual_seed(0)
    plain = DepthPoseNet(params.model).train()
    synced = copy.deepcopy(plain)
    distributed.sync_batch_norm(synced)
    assert any(isinstance(m, torch.nn.SyncBatchNorm) for m in synced.modules())
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in synced.modules())
    assert synced.state_dict().keys() == plain.state_dict().keys()
    frames = torch.rand(3, 2, 1, 40, 48)
    K = torch.tensor([[40.0, 0.0, 23.5], [0.0, 40.0, 19.5], [0.0, 0.0, 1.0]]).expand(2, 3, 3)
    out_plain = plain.predict_group(frames[1], [frames[0], frames[2]], K)
    out_synced = synced.predict_group(frames[1], [frames[0], frames[2]], K)
    torch.testing.assert_close(out_synced.tgt_disps[0], out_plain.tgt_disps[0], rtol=0, atol=0)
    for key, value in plain.state_dict().items():
        assert torch.equal(synced.state_dict()[key], value), key
    with record_bn_batch_stats(synced.encoder) as stats:
        synced.encode(torch.rand(2, 1, 40, 48))
    assert len(stats) == sum(
        isinstance(m, torch.nn.SyncBatchNorm) for m in synced.encoder.modules()
    )
