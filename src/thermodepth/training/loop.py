"""The training loop of the train stage: self-supervised (paper) or supervised (upper bound).

One call, :func:`train`, does a whole stage execution: resume or start fresh, ``train.epochs`` ×
``train.epoch_size`` iterations of Adam on the total loss Eq. (3), per-epoch validation,
``last`` / ``best_depth`` / ``best_pose`` checkpoints, MLflow logging, and the stage outputs
``metrics/train_<scene>.json`` and ``docs/figures/train_<scene>.png``.
"""

from __future__ import annotations

import hashlib
import math
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import yaml
from tqdm import tqdm

from thermodepth import config, tracking
from thermodepth.checkpoint import (
    CHECKPOINT_NAMES,
    checkpoint_path,
    load_state_strict,
    restore_rng,
    save_checkpoint,
)
from thermodepth.cpu_kernels import apply_cpu_kernels, cpu_kind
from thermodepth.data.layout import PROC_CAM, PROC_POSES, read_split, split_file
from thermodepth.data.processed import ProcessedSequence
from thermodepth.data.units import InputRange, training_input_range
from thermodepth.fileio import sha256_file, write_json
from thermodepth.losses import compute_losses, supervised_loss
from thermodepth.mapcache import MANIFEST, MappingCache, open_cache
from thermodepth.models import DepthPoseNet, PoseFrames
from thermodepth.params import Params
from thermodepth.predict import resolve_device
from thermodepth.rotation_alignment import shallow_pyramid_note
from thermodepth.stage import StageError
from thermodepth.training import distributed
from thermodepth.training.dataset import (
    GroupDataset,
    make_loader,
    processed_sequences,
    set_epoch,
)
from thermodepth.training.figures import (
    save_training_curves,
    save_validation_panel,
    write_training_curves_tsv,
)
from thermodepth.training.resume import (
    code_fingerprint,
    decide_resume,
    fingerprint_files,
    read_epoch_times,
    write_epoch_times,
)
from thermodepth.training.validation import Validator

# Validation metrics kept per epoch, logged and plotted (depth: Eigen; pose: 5-frame ATE/RE,
# the best_pose criterion and the share of snippets whose ATE scale flipped the prediction).
_VAL_KEYS = (
    *("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3"),
    *("ate", "re", "pose_score", "negative_scale_fraction"),
)


@dataclass(frozen=True)
class TrainPaths:
    """Inputs and outputs of one train stage execution (the paths of dvc.yaml's cmd/outs)."""

    processed_root: Path
    cache_dir: Path
    checkpoint_dir: Path
    metrics_path: Path
    figure_path: Path
    # per-epoch curves as data (dvc plots); None: beside metrics_path, as ``.tsv``
    curves_path: Path | None = None

    @property
    def curves(self) -> Path:
        return self.curves_path or self.metrics_path.with_suffix(".tsv")


class TimeLimitReached(tracking.Interrupted):
    """Training stopped at its time limit (``train(time_limit_s=...)``) after a whole epoch.

    ``last.pt`` holds that epoch; nothing final (metrics, curves, figure) was written, and the
    same call without the limit (or with a new one) resumes from it. ``pipeline/train.py`` exits
    with :attr:`exit_code`.
    """

    # EX_TEMPFAIL (sysexits.h): stopped, resumable; what schedulers requeue on
    exit_code = 75

    def __init__(self, scene: str, epoch: int, epochs: int, elapsed_s: float, limit_s: float):
        self.epoch, self.epochs, self.elapsed_s = epoch, epochs, elapsed_s
        super().__init__(
            f"train {scene}: time limit {limit_s / 60:.1f} min: stopped after epoch "
            f"{epoch}/{epochs} ({elapsed_s / 60:.1f} min; the next epoch would not end in "
            "time); last.pt holds it, run the same command again to resume"
        )


def time_limit_stop(remaining_s: float, last_epoch_s: float) -> bool:
    """Whether to stop after an epoch: the next one, as long as the last, would end past the
    limit (an epoch is never cut: a first epoch longer than the limit still ends)."""
    return last_epoch_s > remaining_s


@dataclass
class TrainState:
    """Counters and history carried by ``last.pt`` across a resume."""

    epoch: int = 0
    global_step: int = 0
    best: dict[str, float] = field(
        default_factory=lambda: {
            "abs_rel": math.inf,
            "abs_rel_epoch": 0,
            # best_pose: validation.pose_selection_score (sees direction; ATE alone does not),
            # with the ATE and RE of that epoch
            "pose_score": math.inf,
            "pose_score_epoch": 0,
            "ate": math.inf,
            "re": math.inf,
        }
    )
    epochs: list[dict[str, float]] = field(default_factory=list)
    step_loss: list[float] = field(default_factory=list)
    metrics: dict[str, float] = field(default_factory=dict)
    # wall seconds per epoch (curves TSV only: machine-dependent, so never in the metrics, and
    # not in last.pt either, whose bytes must not depend on the run: resume.epoch_times_path)
    epoch_seconds: list[float] = field(default_factory=list)
    # the kinds of device (device_label: "cpu:portable", "cpu:AVX2", "cuda") whose epochs are in
    # this run, sorted; a run resumed on another device type adds in another float order (cuDNN,
    # TF32, atomics) than one that stayed, and a CPU with other vector instructions rounds in
    # other kernels, so last.pt says so and a resume prints a note. "cpu" / "cuda" alone: a
    # last.pt from before the instruction set was recorded (it matches by device type).
    # "unknown": before the record existed (then no note: nothing to compare with).
    devices: list[str] = field(default_factory=list)


def seed_everything(seed: int) -> None:
    """Seed the global generators (model initialisation draws from torch's)."""
    import random

    torch.manual_seed(seed)
    np.random.seed(seed % 2**32)  # noqa: NPY002 (the legacy stream of third-party code)
    random.seed(seed)


def data_fingerprint(paths: TrainPaths, scene: str, sequences: list[ProcessedSequence]) -> str:
    """Cheap identity of the inputs: cache manifest and index files, split files, poses and
    intrinsics of the sequences used (frame contents are implied by the cache's provenance).

    Files are named relative to the cache folder and the processed root, so the same data in
    another place (a moved project, a container's mount) has the same fingerprint: a resume
    still resumes, and ``last.pt`` keeps the same bytes (and DVC hash) wherever it is written.
    """
    cache = [paths.cache_dir / MANIFEST, *sorted(paths.cache_dir.glob("*.index.npy"))]
    processed = [split_file(paths.processed_root, s, scene) for s in ("train", "val")]
    for seq in sequences:
        processed += [seq.path / PROC_POSES, seq.path / PROC_CAM]
    digest = hashlib.sha256()
    digest.update(fingerprint_files(cache, paths.cache_dir).encode())
    digest.update(fingerprint_files(processed, paths.processed_root).encode())
    return digest.hexdigest()


def _dvc_input_hashes(project_root: Path, inputs: list[Path]) -> dict[str, str]:
    """md5 of each input as the *upstream* stage's outs in dvc.lock (current while we run,
    unlike this stage's own deps entry, which DVC rewrites only after we finish)."""
    try:
        lock = yaml.safe_load((project_root / "dvc.lock").read_text())
        stages = lock["stages"]
    except (OSError, yaml.YAMLError, KeyError, TypeError):
        return {}
    wanted = {}
    for p in inputs:
        try:
            wanted[str(p.resolve().relative_to(project_root.resolve()))] = p
        except ValueError:
            continue
    out = {}
    for stage in stages.values():
        for entry in stage.get("outs", []) if isinstance(stage, dict) else []:
            if isinstance(entry, dict) and entry.get("path") in wanted and "md5" in entry:
                out[f"dvc.input.{entry['path']}"] = str(entry["md5"])
    return out


def _batch_to(batch: dict[str, Any], device: torch.device) -> dict[str, Any]:
    return {
        k: v.to(device, non_blocking=True) if torch.is_tensor(v) else v for k, v in batch.items()
    }


def step_losses(
    model: DepthPoseNet,
    batch: dict[str, Any],
    params: Params,
    count_reduce: Callable[[torch.Tensor], torch.Tensor] | None = None,
) -> Any:
    """The loss terms of one training step on a batch (forward passes and losses, no update).

    Each frame of the group is encoded once and its features feed both the depth decoder and
    the pose decoder (``DepthPoseNet.predict_group``); upstream ran the encoder 11 times
    (``model.encoder_bn_updates: upstream`` reproduces its batch-norm statistics).
    ``count_reduce``: the masked means' denominators (:func:`thermodepth.losses.compute_losses`;
    data-parallel training: the mean count over the ranks).
    """
    inputs, images, K = batch["inputs"], batch["images"], batch["K"]
    if inputs.ndim != 5 or inputs.shape[2] != 1:
        raise ValueError(f"train_step: inputs must be [B, L, 1, h, w], got {tuple(inputs.shape)}")
    length = inputs.shape[1]
    t = length // 2
    refs = [i for i in range(length) if i != t]
    if params.train.mode == "supervised":
        disps = model.depth(model.encode(inputs[:, t]))
        terms: Any = supervised_loss([1.0 / d for d in disps], batch["depth"], params.loss)
    else:
        pose_frames = None
        if "pose_inputs" in batch:  # model.pose_input_scale > 1
            hi = batch["pose_inputs"]
            pose_frames = PoseFrames(hi[:, t], [hi[:, i] for i in refs], batch["pose_K"])
        pred = model.predict_group(inputs[:, t], [inputs[:, i] for i in refs], K, pose_frames)
        terms = compute_losses(
            images[:, t],
            [images[:, i] for i in refs],
            pred.tgt_depths,
            pred.ref_depths,
            pred.poses,
            pred.poses_inv,
            K,
            params.loss,
            count_reduce,
        )
    return terms


class StepLoss(torch.nn.Module):
    """:func:`step_losses` as a module's ``forward``, the unit DistributedDataParallel wraps:
    DDP all-reduces the gradients of what ran inside its forward (``predict_group`` with its
    batch-norm replay, or the supervised depth pass), whatever methods of the model it calls.
    Its masked means divide by the mean pixel count over the ranks
    (:func:`thermodepth.training.distributed.mean_over_ranks`)."""

    def __init__(self, model: DepthPoseNet, params: Params) -> None:
        super().__init__()
        self.model = model
        self.params = params

    def forward(self, batch: dict[str, Any]) -> tuple[torch.Tensor, Any]:
        """``(total loss, loss terms)``: the total as a top-level tensor, so that DDP's output
        hook (unused-parameter search) sees it; backpropagate this one."""
        terms = step_losses(self.model, batch, self.params, distributed.mean_over_ranks)
        return terms.total, terms


def train_step(
    model: DepthPoseNet,
    optimizer: torch.optim.Optimizer,
    batch: dict[str, Any],
    params: Params,
    parallel: torch.nn.Module | None = None,
) -> dict[str, float]:
    """One optimisation step on a batch of :class:`~thermodepth.training.dataset.GroupDataset`.

    Args:
        parallel: the DDP-wrapped :class:`StepLoss` of ``model`` in data-parallel training
            (gradients averaged over the ranks during ``backward``); None in one process.

    Returns:
        detached floats: ``loss`` and its terms, ``valid_fraction``, ``valid_pixels``,
        ``degenerate_terms`` (see :class:`thermodepth.losses.LossTerms`) of this process's batch.
    """
    if parallel is not None:
        total, terms = parallel(batch)
    else:
        terms = step_losses(model, batch, params)
        total = terms.total
    if not torch.isfinite(total):
        raise StageError(f"training: non-finite loss ({float(total)}); check lr and inputs")
    optimizer.zero_grad(set_to_none=True)
    total.backward()
    optimizer.step()
    out = terms.log_dict()
    out["valid_pixels"] = float(terms.valid_pixels)
    return out


def _make_model(params: Params, device: torch.device) -> tuple[DepthPoseNet, torch.optim.Adam]:
    """The network and Adam with two parameter groups: everything the depth uses (a shared
    encoder included) at ``train.lr``, the pose-only parameters at ``lr · train.pose_lr_scale``
    (upstream: one group, i.e. scale 1; Adam is per-parameter, so scale 1 is the same math)."""
    model = DepthPoseNet(params.model).to(device)
    pose_ids = {id(p) for p in model.pose_parameters()}
    groups: list[dict[str, Any]] = [
        {"params": [p for p in model.parameters() if id(p) not in pose_ids]},
        {"params": model.pose_parameters(), "lr": params.train.lr * params.train.pose_lr_scale},
    ]
    optimizer = torch.optim.Adam(
        groups,
        lr=params.train.lr,
        betas=params.train.betas,
        weight_decay=params.train.weight_decay,
    )
    return model, optimizer


def device_label(device: torch.device) -> str:
    """The kind of device an epoch ran on, as the checkpoint's ``devices`` record keeps it.

    A CPU with the kernels it computed with (:func:`thermodepth.cpu_kernels.cpu_kind`):
    ``"cpu:portable"`` under ``train.cpu_kernels: portable``, else its vector instruction set
    (``"cpu:AVX2"``, ``"cpu:AVX512"``, ...), by which PyTorch and oneDNN choose their kernels;
    these round differently, so the same seed gives the same bytes only on the same kind
    (README "Threads and CPU kernels"). Any other device: its type (``"cuda"``, ``"mps"``).
    """
    if device.type == "cpu":
        return f"cpu:{cpu_kind()}"
    return device.type


def _same_kind(recorded: str, label: str) -> bool:
    """Whether a ``devices`` entry is the kind ``label`` names; an entry without an instruction
    set (a last.pt from before it was recorded) matches by device type."""
    if ":" not in recorded:
        return recorded == label.split(":", 1)[0]
    return recorded == label


def _restore(
    state: dict[str, Any], model: DepthPoseNet, optimizer: torch.optim.Optimizer, path: Path
) -> TrainState:
    load_state_strict(model, state["model"], path)
    if state.get("optimizer") is not None:
        optimizer.load_state_dict(state["optimizer"])
    restore_rng(state["rng"])
    history = state.get("history", {})
    return TrainState(
        epoch=int(state["epoch"]),
        global_step=int(state["global_step"]),
        best=dict(state["best"]),
        epochs=[dict(e) for e in history.get("epochs", [])],
        step_loss=[float(x) for x in history.get("step_loss", torch.zeros(0)).tolist()],
        metrics=dict(state.get("metrics", {})),
        devices=[str(d) for d in state.get("devices", ["unknown"] if state["epoch"] else [])],
    )


def _save_all(
    paths: TrainPaths,
    model: DepthPoseNet,
    optimizer: torch.optim.Optimizer,
    params: Params,
    st: TrainState,
    improved: dict[str, bool],
    fingerprints: dict[str, str | None],
    input_range: InputRange,
) -> list[str]:
    """best_* first, last.pt last: a kill in between re-runs the epoch and rewrites the same.

    Only what the params, the data and the kind of device determine goes in (no run id, no
    wall times), so that a resumed or repeated run on the same kind writes the same bytes.
    Returns the names written, ``last`` last.
    """
    extra = {
        **fingerprints,
        "devices": list(st.devices),
        # what `infer` checks frames against (thermodepth.data.units.InputCheck)
        "input_range": input_range.to_dict(),
        "history": {
            "epochs": st.epochs,
            "step_loss": torch.tensor(st.step_loss, dtype=torch.float64),
        },
    }
    common: dict[str, Any] = {
        "model": model,
        "epoch": st.epoch,
        "global_step": st.global_step,
        "params": params,
        "metrics": st.metrics,
        "best": st.best,
        "extra": extra,
    }
    written = []
    for name, key in (("best_depth", "abs_rel"), ("best_pose", "pose_score")):
        if improved[key]:
            save_checkpoint(checkpoint_path(paths.checkpoint_dir, name), optimizer=None, **common)
            written.append(name)
    save_checkpoint(checkpoint_path(paths.checkpoint_dir, "last"), optimizer=optimizer, **common)
    return [*written, "last"]


def _record_checkpoints(
    paths: TrainPaths, names: list[str], st: TrainState, run: tracking.Run, hashes: dict[str, str]
) -> None:
    """Provenance of the checkpoints just written, kept outside their bytes: the epoch wall
    times beside the folder (keyed by ``last.pt``'s sha256, for a resume) and, when tracking,
    the sha256 of every checkpoint as tags of this run (the eval stages find the run by it)."""
    for name in names:
        if name == "last" or run.enabled:
            hashes[name] = sha256_file(checkpoint_path(paths.checkpoint_dir, name))
    write_epoch_times(paths.checkpoint_dir, hashes["last"], st.epoch_seconds)
    run.set_tags({tracking.checkpoint_tag(name): digest for name, digest in hashes.items()})


def _open_inputs(
    paths: TrainPaths, scene: str, params: Params
) -> tuple[MappingCache, list[ProcessedSequence], list[ProcessedSequence]]:
    cache = open_cache(paths.cache_dir)
    cache.check_params(params.mapping, scene)
    train_names = cache.sequences_in("train")
    if not train_names:
        raise StageError(f"{paths.cache_dir}: no training sequences in the mapping cache")
    val_names = read_split(paths.processed_root, "val", scene)
    train_seqs = processed_sequences(paths.processed_root, train_names)
    val_seqs = processed_sequences(paths.processed_root, val_names)
    if params.train.mode == "supervised":
        lacking = next((s for s in train_seqs if not s.has_depth()), None)
        if lacking is not None:
            raise StageError(
                f"{lacking.path}: train.mode supervised needs GT depth, this training sequence "
                "has none (a source without GT trains self_supervised)"
            )
    return cache, train_seqs, val_seqs


def _input_range(train_seqs: list[ProcessedSequence], params: Params) -> InputRange:
    """The training input range stored in every checkpoint (a few frames: well under a second;
    draws no random number, so the training is what it was without it)."""
    try:
        return training_input_range(
            [len(s) for s in train_seqs],
            lambda s, i: train_seqs[s].read_thermal(i),
            params.model.input_units,
        )
    except ValueError as err:
        raise StageError(f"{train_seqs[0].path.parent}: {err}") from None


def _epoch_record(
    epoch: int, train_means: dict[str, float], val: dict[str, float], baselines: dict[str, float]
) -> dict[str, float]:
    record = {"epoch": float(epoch)}
    record.update(
        {f"train_{k}" if not k.startswith("loss") else k: v for k, v in train_means.items()}
    )
    record.update({k: float(val[k]) for k in _VAL_KEYS})
    record.update(baselines)  # Validator.baseline_metrics (baseline_abs_rel, static_ate, ...)
    return record


def train(
    paths: TrainPaths,
    scene: str,
    params: Params,
    *,
    project_root: Path | None = None,
    stop_after_epoch: int | None = None,
    progress: bool = True,
    keep_complete: bool = False,
    time_limit_s: float | None = None,
) -> dict[str, Any]:
    """Run (or resume) training of one scene type and write the stage outputs.

    Args:
        paths: processed data, mapping cache, checkpoint folder, metrics JSON, curves PNG.
        scene: ``indoor`` or ``outdoor``.
        params: the resolved params.yaml.
        project_root: for MLflow and dvc.lock (default: :func:`tracking.find_project_root`).
        stop_after_epoch: test hook — return right after the checkpoint of this epoch is written,
            as if the process had been killed there (no final outputs).
        progress: show tqdm bars.
        keep_complete: a finished run of the same params and data in ``paths.checkpoint_dir``
            is kept and its outputs written again, instead of retrained
            (:func:`~thermodepth.training.resume.decide_resume`).
        time_limit_s: wall seconds from this call; after an epoch whose successor (as long
            as it) would end past them, stop and raise :class:`TimeLimitReached` (a cluster's
            wall-time limit; ``pipeline/train.py --time-limit``, exit code 75). Every rank of a
            data-parallel run stops after the same epoch (rank 0 decides).

    Returns:
        The metrics written to ``paths.metrics_path`` (empty when stopped early, and on every
        rank but 0 of a data-parallel run).

    With ``train.distributed.world_size > 1`` every torchrun worker calls this; rank 0 alone
    decides the resume, validates, writes and logs (:mod:`thermodepth.training.distributed`).
    """
    tp = params.train
    # (deadline, limit): monotonic seconds at which time_limit_s runs out, and the limit
    deadline = None if time_limit_s is None else (time.monotonic() + time_limit_s, time_limit_s)
    # Fixed kernels and intra-op thread count, before anything is computed: the weights depend
    # on both (train.cpu_kernels, train.threads; params.yaml).
    apply_cpu_kernels(tp.cpu_kernels)
    torch.set_num_threads(tp.threads)
    # the one device rule (train, eval, infer); each rank of a CUDA job takes GPU LOCAL_RANK
    with distributed.process_group(tp, resolve_device(tp.device)) as (ranks, device):
        return _train(
            paths, scene, params, ranks, device, project_root, stop_after_epoch, progress,
            keep_complete, deadline,
        )  # fmt: skip


def _train(
    paths: TrainPaths,
    scene: str,
    params: Params,
    ranks: distributed.Ranks,
    device: torch.device,
    project_root: Path | None,
    stop_after_epoch: int | None,
    progress: bool,
    keep_complete: bool,
    deadline: tuple[float, float] | None,
) -> dict[str, Any]:
    tp = params.train
    main = ranks.is_main
    progress = progress and main
    root = Path(project_root) if project_root is not None else tracking.find_project_root()
    cache, train_seqs, val_seqs = _open_inputs(paths, scene, params)
    fingerprints: dict[str, str | None] = {}
    resume_message, resume_state = "", None
    input_range = _input_range(train_seqs, params) if main else None
    if main:
        data_hash = data_fingerprint(paths, scene, train_seqs + val_seqs)
        fingerprints = {"data_fingerprint": data_hash, "code_fingerprint": code_fingerprint()}
        decision = decide_resume(paths.checkpoint_dir, params, scene, data_hash, keep_complete)
        print(f"train {scene}: {decision.message}")
        paths.checkpoint_dir.mkdir(parents=True, exist_ok=True)
        resume_message, resume_state = decision.message, decision.state
    # every rank continues from rank 0's last.pt (the other nodes need not see its folder)
    resume_state = distributed.broadcast(resume_state, ranks)

    seed_everything(tp.seed)
    model, optimizer = _make_model(params, device)
    st = TrainState()
    if resume_state is not None:
        last = checkpoint_path(paths.checkpoint_dir, "last")
        st = _restore(resume_state, model, optimizer, last)
        if main:
            # the wall times of the epochs behind this last.pt (NaN where unknown); a last.pt
            # of an older version carries them itself (history.epoch_seconds)
            stored = resume_state.get("history", {}).get("epoch_seconds")
            st.epoch_seconds = read_epoch_times(
                paths.checkpoint_dir, sha256_file(last), st.epoch, stored
            )
            known = st.devices and "unknown" not in st.devices
            label = device_label(device)
            here = any(_same_kind(recorded, label) for recorded in st.devices)
            if known and not here and st.epoch < tp.epochs:
                print(
                    f"train {scene}: note: {last} was trained on {', '.join(st.devices)}; its "
                    f"remaining epochs run on {label}, so the weights will differ in the last "
                    "digits from those of a run that stayed on one kind of device"
                )
    parallel = _data_parallel(model, params, ranks, device)

    dataset = GroupDataset.from_params(train_seqs, cache, params, scene)
    # epoch_size 0: one pass over the training groups per epoch (upstream's --epoch-size 0).
    iterations = tp.epoch_size or max(1, len(dataset) // tp.batch_size)
    if not main:
        return _train_other_rank(
            dataset, model, optimizer, params, ranks, st, iterations, parallel, deadline
        )
    validator = Validator(val_seqs, params, scene, cache, train_sequences=train_seqs)
    baseline = validator.constant_baseline
    baselines = validator.baseline_metrics()
    print(
        f"train {scene}: {len(dataset)} training groups from {len(train_seqs)} sequences, "
        f"{baseline['n_images']} validation frames from {len(val_seqs)} sequences, "
        f"device {device}; baselines: AbsRel constant {baseline['abs_rel']:.4f}, layout prior "
        f"{baselines['layout_prior_abs_rel']:.4f}; ATE/RE static {baselines['static_ate']:.4f}/"
        f"{baselines['static_re']:.4f}, constant velocity "
        f"{baselines['constant_velocity_ate']:.4f}/{baselines['constant_velocity_re']:.4f}"
    )
    if params.model.pose_prior != "none":
        note = shallow_pyramid_note(params.model.alignment_levels, tp.height, tp.width)
        if note is not None:
            print(f"train {scene}: note: {note}")

    tags = {
        "scene": scene,
        "mode": tp.mode,
        "device": str(device),
        "device_kind": device_label(device),  # the CPU's kernels: "cpu:portable", "cpu:AVX2"
        "resumed_from_epoch": st.epoch,
        "resume": resume_message,
        **_dvc_input_hashes(root, [paths.processed_root, paths.cache_dir]),
    }
    lock_hash = tracking.dvc_lock_hash(root, f"train@{scene}")
    if lock_hash:
        tags["dvc.lock.deps_sha256_previous_run"] = lock_hash
    started = time.monotonic()
    with tracking.start_run(
        experiment=tracking.scene_experiment(scene),
        run_name="train",
        project_root=root,
        tags=tags,
    ) as run:
        run.log_params(config.to_dict(params))
        # lineage: this run is tagged with the sha256 of every checkpoint in the folder it
        # continues (resumed: those of the earlier run) and of every one it writes; the eval
        # stages find it by the hash of the checkpoint they load (tracking.log_eval_run)
        checkpoint_hashes: dict[str, str] = {}
        if run.enabled and resume_state is not None:
            for name in CHECKPOINT_NAMES:
                path = checkpoint_path(paths.checkpoint_dir, name)
                if path.is_file():
                    checkpoint_hashes[name] = sha256_file(path)
            run.set_tags({tracking.checkpoint_tag(n): h for n, h in checkpoint_hashes.items()})
        run.log_metrics({f"baseline_{k}": float(v) for k, v in baseline.items()}, step=0)
        loader = _train_loader(dataset, params, ranks, iterations, st.epoch)
        epoch_bar = tqdm(
            range(st.epoch, tp.epochs),
            desc=f"train {scene}",
            unit="epoch",
            initial=st.epoch,
            total=tp.epochs,
            disable=not progress,
        )
        for epoch in epoch_bar:
            epoch_started = time.monotonic()
            means = _train_epoch(
                loader, model, optimizer, params, ranks, parallel, st, iterations, epoch, run,
                progress,
            )  # fmt: skip
            st.devices = sorted({*st.devices, device_label(device)})
            val = validator.run(model)
            model.train()
            st.epoch = epoch + 1
            st.metrics = {k: float(v) for k, v in val.items()}
            improved = {
                "abs_rel": val["abs_rel"] < st.best["abs_rel"],
                # .get: a last.pt written before the pose score existed has no such key
                "pose_score": val["pose_score"] < st.best.get("pose_score", math.inf),
            }
            if improved["abs_rel"]:
                st.best.update(abs_rel=float(val["abs_rel"]), abs_rel_epoch=st.epoch)
            if improved["pose_score"]:
                st.best.update(
                    pose_score=float(val["pose_score"]),
                    pose_score_epoch=st.epoch,
                    ate=float(val["ate"]),
                    re=float(val["re"]),
                )
            record = _epoch_record(st.epoch, means, val, baselines)
            st.epochs.append(record)
            st.epoch_seconds.append(time.monotonic() - epoch_started)
            assert input_range is not None  # rank 0 (main) only
            written = _save_all(
                paths, model, optimizer, params, st, improved, fingerprints, input_range
            )
            _record_checkpoints(paths, written, st, run, checkpoint_hashes)
            run.log_metrics({f"val/{k}": float(val[k]) for k in _VAL_KEYS}, step=st.epoch)
            run.log_metrics({f"val/{k}": v for k, v in baselines.items()}, step=st.epoch)
            _log_val_images(run, validator, model, scene, st.epoch)
            line = (
                f"epoch {st.epoch}/{tp.epochs}: loss {means.get('loss', float('nan')):.4f}  "
                f"val AbsRel {val['abs_rel']:.4f} (constant {baseline['abs_rel']:.4f})  "
                f"a1 {val['a1']:.3f}  ATE {val['ate']:.4f}  RE {val['re']:.4f} "
                f"(static {baselines['static_ate']:.4f} / {baselines['static_re']:.4f})"
            )
            (epoch_bar.write if progress else print)(line)
            distributed.barrier(ranks)  # the others wait in it while this rank validates
            if stop_after_epoch is not None and st.epoch >= stop_after_epoch:
                return {}
            if deadline is not None and st.epoch < tp.epochs:
                end, limit = deadline
                remaining = end - time.monotonic()
                if distributed.broadcast(time_limit_stop(remaining, st.epoch_seconds[-1]), ranks):
                    epoch_bar.close()
                    run.set_tags({"thermodepth.stopped": f"time limit after epoch {st.epoch}"})
                    raise TimeLimitReached(scene, st.epoch, tp.epochs, limit - remaining, limit)
        epoch_bar.close()
        result = _final_metrics(scene, params, st, validator)
        write_json(paths.metrics_path, result)
        loss_label = (
            "scale-invariant log loss" if tp.mode == "supervised" else "training loss (Eq. 3)"
        )
        save_training_curves(
            st.epochs,
            np.asarray(st.step_loss),
            paths.figure_path,
            f"train {scene} ({tp.mode})",
            loss_label,
        )
        write_training_curves_tsv(st.epochs, st.epoch_seconds, paths.curves)
        run.log_artifact(paths.metrics_path)
        run.log_artifact(paths.curves)
        run.log_artifact(paths.figure_path)
        run.set_tags(
            {k: result[k] for k in result if k.startswith("beats_")}  # constant, layout, pose
        )
        best_depth = checkpoint_path(paths.checkpoint_dir, "best_depth")
        model_uri = None
        if run.enabled and best_depth.is_file():
            # models:/thermodepth-<scene>@best; the example: one processed validation frame
            example = (val_seqs or train_seqs)[0].read_thermal(0)[None]
            model_uri = run.log_depth_model(best_depth, scene, example)
            if model_uri:
                print(f"train {scene}: best depth model registered as {model_uri} (alias best)")
        # best_depth.pt travels inside the logged model; a second copy under checkpoints/ only
        # where the model could not be logged (tens of MB per run)
        for name in ("best_pose",) if model_uri else ("best_depth", "best_pose"):
            path = checkpoint_path(paths.checkpoint_dir, name)
            if path.is_file():
                run.log_artifact(path, "checkpoints")
    _print_summary(scene, result, paths, time.monotonic() - started)
    return result


def _train_loader(
    dataset: GroupDataset, params: Params, ranks: distributed.Ranks, iterations: int, epoch: int
) -> torch.utils.data.DataLoader:
    """This rank's loader: ``iterations`` global batches of ``train.batch_size`` per epoch, from
    ``epoch`` on (:func:`~thermodepth.training.dataset.set_epoch`; its workers persist)."""
    tp = params.train
    return make_loader(
        dataset,
        tp.batch_size,
        tp.batch_size * iterations,
        tp.seed,
        epoch,
        tp.num_workers,
        ranks.rank,
        ranks.world_size,
    )


def _train_epoch(
    loader: torch.utils.data.DataLoader,
    model: DepthPoseNet,
    optimizer: torch.optim.Optimizer,
    params: Params,
    ranks: distributed.Ranks,
    parallel: torch.nn.Module | None,
    st: TrainState,
    iterations: int,
    epoch: int,
    run: tracking.Run,
    progress: bool,
) -> dict[str, float]:
    """The ``iterations`` steps of one epoch (every rank); returns the mean logs of the epoch.

    ``st.global_step`` and ``st.step_loss`` advance; per-step logs (means over the global batch
    in data-parallel training) go to ``run``."""
    device = next(model.parameters()).device
    model.train()
    sums: dict[str, float] = {}
    bar = tqdm(
        set_epoch(loader, epoch),
        desc=f"epoch {epoch + 1}/{params.train.epochs}",
        unit="it",
        leave=False,
        disable=not progress,
    )
    for n, batch in enumerate(bar, start=1):
        logs = train_step(model, optimizer, _batch_to(batch, device), params, parallel)
        logs = distributed.reduce_logs(logs, ranks)  # the global batch's
        st.global_step += 1
        st.step_loss.append(logs["loss"])
        for k, v in logs.items():
            sums[k] = sums.get(k, 0.0) + v
        bar.set_postfix(loss=f"{sums['loss'] / n:.4f}")
        run.log_metrics({f"train/{k}": v for k, v in logs.items()}, step=st.global_step)
    return {k: v / iterations for k, v in sums.items()}


def _train_other_rank(
    dataset: GroupDataset,
    model: DepthPoseNet,
    optimizer: torch.optim.Optimizer,
    params: Params,
    ranks: distributed.Ranks,
    st: TrainState,
    iterations: int,
    parallel: torch.nn.Module | None,
    deadline: tuple[float, float] | None,
) -> dict[str, Any]:
    """Ranks 1..W-1: the same steps as rank 0 (the collectives must match one for one), then
    wait at the end of every epoch while rank 0 validates and writes; nothing is written.
    Under a time limit they stop after the epoch rank 0 stops after."""
    silent = tracking.Run(None, None, "disabled")
    epochs = params.train.epochs
    loader = _train_loader(dataset, params, ranks, iterations, st.epoch)
    for epoch in range(st.epoch, epochs):
        _train_epoch(
            loader, model, optimizer, params, ranks, parallel, st, iterations, epoch, silent,
            progress=False,
        )  # fmt: skip
        st.epoch = epoch + 1
        distributed.barrier(ranks)
        if deadline is not None and st.epoch < epochs and distributed.broadcast(None, ranks):
            end, limit = deadline
            elapsed = limit - (end - time.monotonic())
            raise TimeLimitReached(f"rank {ranks.rank}", st.epoch, epochs, elapsed, limit)
    return {}


def _data_parallel(
    model: DepthPoseNet, params: Params, ranks: distributed.Ranks, device: torch.device
) -> torch.nn.Module | None:
    """The DDP-wrapped :class:`StepLoss` of ``model`` (None in one process).

    ``batch_norm: sync`` converts the model's batch norms in place first (the BN replay of
    ``model.encoder_bn_updates: upstream`` records SyncBatchNorm calls too).
    ``find_unused_parameters``: some parameters never get a gradient — the disparity heads of
    the scales the loss does not use (``loss`` scales), the whole pose network in supervised
    mode — and which ones depends on the params, so DDP searches the graph every step (cheap
    beside the convolutions; without it DDP stops at the second step waiting for them).
    """
    if not ranks.enabled:
        return None
    if params.train.distributed.batch_norm == "sync":
        distributed.sync_batch_norm(model)
    return distributed.data_parallel(StepLoss(model, params), ranks, device, True)


def _log_val_images(
    run: tracking.Run, validator: Validator, model: DepthPoseNet, scene: str, epoch: int
) -> None:
    """The validation panel of this epoch, as an MLflow artifact (only when tracking is on)."""
    if not run.enabled or not validator.images:
        return
    preds = validator.predict_images(model)
    model.train()
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / f"val_epoch_{epoch:03d}.png"
        save_validation_panel(validator.images, preds, path, f"{scene} validation, epoch {epoch}")
        run.log_artifact(path, "val_images")


def _final_metrics(
    scene: str, params: Params, st: TrainState, validator: Validator
) -> dict[str, Any]:
    baseline = validator.constant_baseline
    final = dict(st.epochs[-1]) if st.epochs else {}
    for key in ("epoch", *validator.baseline_metrics()):
        final.pop(key, None)  # the baselines have their own sections below
    return {
        "scene": scene,
        "mode": params.train.mode,
        "epochs": st.epoch,
        "global_step": st.global_step,
        "final": final,
        "best": {k: int(v) if k.endswith("_epoch") else float(v) for k, v in st.best.items()},
        "constant_baseline": {k: float(v) for k, v in baseline.items()},
        "beats_constant_baseline": bool(final.get("abs_rel", math.inf) < baseline["abs_rel"]),
        # 1 − AbsRel / baseline AbsRel: how much better than "no structure" (0 = the same).
        "abs_rel_gain_over_baseline": 1.0 - final.get("abs_rel", math.inf) / baseline["abs_rel"],
        **validator.verdicts(final),  # layout prior, pose baselines and beats_* flags
    }


def _print_summary(scene: str, result: dict[str, Any], paths: TrainPaths, seconds: float) -> None:
    final, best, base = result["final"], result["best"], result["constant_baseline"]
    verdict = "beats" if result["beats_constant_baseline"] else "DOES NOT beat"
    layout, pose = result["layout_prior"], result["pose_baselines"]
    print(
        f"\ntrain {scene} done: {result['epochs']} epochs, {result['global_step']} iterations, "
        f"{seconds:.0f} s\n"
        f"  final val AbsRel {final['abs_rel']:.4f}  a1 {final['a1']:.3f}  "
        f"ATE {final['ate']:.4f}  RE {final['re']:.4f}\n"
        f"  constant-depth baseline AbsRel {base['abs_rel']:.4f}  a1 {base['a1']:.3f} -> the model "
        f"{verdict} it (AbsRel {100 * result['abs_rel_gain_over_baseline']:+.1f}% better)\n"
        f"  layout prior AbsRel {layout['abs_rel']:.4f} -> beaten: {result['beats_layout_prior']}\n"
        f"  static ATE {pose['static']['ate_mean']:.4f} RE {pose['static']['re_mean']:.4f}, "
        f"constant velocity ATE {pose['constant_velocity']['ate_mean']:.4f} "
        f"RE {pose['constant_velocity']['re_mean']:.4f} -> static beaten (ATE and RE): "
        f"{result['beats_static_pose']}, constant velocity beaten (ATE): "
        f"{result['beats_constant_velocity_ate']}\n"
        f"  best AbsRel {best['abs_rel']:.4f} (epoch {int(best['abs_rel_epoch'])}), "
        f"best pose score {best.get('pose_score', math.nan):.3f} (static 2; epoch "
        f"{int(best.get('pose_score_epoch', 0))}: ATE {best['ate']:.4f} "
        f"RE {best.get('re', math.nan):.4f})\n"
        f"  checkpoints in {paths.checkpoint_dir}, metrics {paths.metrics_path}, "
        f"curves {paths.figure_path}"
    )
