"""Resuming an interrupted training run from ``last.pt``.

DVC keeps ``checkpoints/<scene>`` across runs (``persist: true``), so after a crash or
``kill -9`` the next ``dvc repro`` finds the last completed epoch there. Training continues from
it only when the checkpoint belongs to *this* run: the same ``model``, ``loss``, ``train`` and
``mapping`` params and validation depth caps (:func:`resume_keys`), the same input data, and
not yet finished. Anything else starts fresh; the old checkpoints are moved aside (the newest
``train.keep_previous`` set-aside runs are kept, older ones deleted), and the reason is printed.
A change of the library code is reported, not enforced (a fixed comment should not throw away
hours of training).

Why this is enough for an exact resume: ``last.pt`` is written (atomically) at the end of every
epoch and holds the weights, the optimizer state and the counters; every random draw of an epoch
(sample order, augmentation) comes from generators seeded by ``(seed, epoch, ...)`` rather than
from a global stream, so epoch ``e`` sees the same batches whether or not the process restarted
before it.

What ``last.pt`` does *not* hold is provenance that differs between two runs of the same params
and data: the MLflow run id (lineage goes the other way: the training run is tagged with the
sha256 of every checkpoint it wrote, :mod:`thermodepth.tracking`) and the wall time of each
epoch (:func:`epoch_times_path`, a file beside the checkpoint folder). So a resumed run writes
checkpoints byte-identical to an uninterrupted one, and DVC records the same hash for both.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
import shutil
import time
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import thermodepth
from thermodepth import config
from thermodepth.checkpoint import CheckpointError, checkpoint_path, load_checkpoint
from thermodepth.fileio import write_json
from thermodepth.params import Params

# Keys that cannot change the trained weights or the checkpoint choice: DataLoader workers
# (every sample has its own generator), the process counts of other stages and the
# torch.distributed transport (gloo and nccl all-reduce the same gradients).
_IRRELEVANT = (
    "train.num_workers",
    "mapping.workers",
    "train.keep_previous",
    "train.distributed.backend",
)


def resume_keys(params: dict[str, Any], scene: str) -> dict[str, Any]:
    """The flattened params a run's result depends on: ``model``, ``loss``, ``train``,
    ``mapping`` (this scene's clip limit only) and the validation depth caps of ``eval``."""
    flat = config.flatten({k: params.get(k, {}) for k in ("model", "loss", "train", "mapping")})
    for key in _IRRELEVANT:
        flat.pop(key, None)
    for key in [k for k in flat if k.startswith("mapping.clip_limit.")]:
        if key != f"mapping.clip_limit.{scene}":
            flat.pop(key)
    ev = params.get("eval", {})
    flat["eval.min_depth"] = ev.get("min_depth")
    flat["eval.max_depth"] = (ev.get("max_depth") or {}).get(scene)
    return flat


@dataclass(frozen=True)
class ResumeDecision:
    """What :func:`decide_resume` found: the checkpoint to continue from (or None) and why."""

    state: dict[str, Any] | None
    message: str
    moved_to: Path | None = None


def fingerprint_files(paths: Iterable[Path], root: Path | None = None) -> str:
    """SHA-256 over the names (relative to ``root``, which need not contain them; else as given)
    and contents of ``paths``, sorted."""
    digest = hashlib.sha256()
    for path in sorted(Path(p) for p in paths):
        name = os.path.relpath(path, root) if root is not None else str(path)
        digest.update(name.encode())
        digest.update(b"\0")
        digest.update(path.read_bytes() if path.is_file() else b"<missing>")
        digest.update(b"\0")
    return digest.hexdigest()


def code_fingerprint() -> str:
    """SHA-256 of the ``thermodepth`` package sources (a code change means a different run)."""
    package = Path(thermodepth.__file__).resolve().parent
    return fingerprint_files(package.rglob("*.py"), package)


def _differences(stored: dict[str, Any], current: dict[str, Any], scene: str) -> list[str]:
    flat_old = resume_keys(stored, scene)
    flat_new = resume_keys(current, scene)
    keys = sorted(set(flat_old) | set(flat_new))
    return [
        f"{k}: {flat_old.get(k)!r} -> {flat_new.get(k)!r}"
        for k in keys
        if flat_old.get(k) != flat_new.get(k)
    ]


def set_aside(checkpoint_dir: Path, keep: int | None = None) -> Path | None:
    """Move the ``.pt`` files of ``checkpoint_dir`` to ``<checkpoint_dir>.previous/<UTC time>/``.

    Outside the DVC output on purpose: DVC would otherwise cache every set-aside copy.
    ``keep`` (``train.keep_previous``): how many set-aside runs to keep, this one included; the
    oldest others are deleted (:func:`prune_previous`). None keeps all.
    Returns the new folder, or None when there was nothing to move (or ``keep`` is 0).
    """
    files = sorted(checkpoint_dir.glob("*.pt")) if checkpoint_dir.is_dir() else []
    if not files:
        return None
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    dest = previous_dir(checkpoint_dir) / stamp
    n = 1
    while dest.exists():
        n += 1
        dest = dest.with_name(f"{stamp}-{n}")
    dest.mkdir(parents=True)
    for f in files:
        shutil.move(str(f), dest / f.name)
    if keep is not None:
        prune_previous(checkpoint_dir, keep)
    return dest if dest.exists() else None


def previous_dir(checkpoint_dir: Path) -> Path:
    """``<checkpoint_dir>.previous``: where :func:`set_aside` keeps older runs."""
    return checkpoint_dir.with_name(f"{checkpoint_dir.name}.previous")


def epoch_times_path(checkpoint_dir: Path) -> Path:
    """``<checkpoint_dir>.epoch_seconds.json``: the wall seconds of the epochs behind ``last.pt``.

    Beside the folder, not in it: the folder is a DVC output whose hash must depend on the
    params and the data only, and a wall time differs on every run. Written after every
    ``last.pt`` (:func:`write_epoch_times`), read on resume (:func:`read_epoch_times`), shown
    in the curves TSV (``seconds``) and ``metrics/timing.json``.
    """
    return checkpoint_dir.with_name(f"{checkpoint_dir.name}.epoch_seconds.json")


def write_epoch_times(checkpoint_dir: Path, last_sha256: str, seconds: list[float]) -> None:
    """Record ``seconds`` (one per completed epoch) as belonging to the ``last.pt`` whose bytes
    hash to ``last_sha256`` (atomically: a kill leaves the previous record or this one)."""
    write_json(
        epoch_times_path(checkpoint_dir),
        {"last_sha256": last_sha256, "epoch_seconds": [float(s) for s in seconds]},
    )


def read_epoch_times(
    checkpoint_dir: Path, last_sha256: str, epochs: int, stored: list[float] | None = None
) -> list[float]:
    """The wall seconds of the ``epochs`` epochs of the ``last.pt`` hashing to ``last_sha256``.

    From :func:`epoch_times_path` when it was written for that very file; else ``stored`` (the
    ``history.epoch_seconds`` that checkpoints written before this file existed carry); else
    NaN (unknown: e.g. a kill between ``last.pt`` and this file, or the file removed).
    """
    seconds: list[float] = []
    try:
        record = json.loads(epoch_times_path(checkpoint_dir).read_text())
        if isinstance(record, dict) and record.get("last_sha256") == last_sha256:
            seconds = [float(s) for s in record["epoch_seconds"]]
    except (OSError, ValueError, KeyError, TypeError):
        seconds = []
    if not seconds and stored:
        seconds = [float(s) for s in stored]
    seconds = seconds[:epochs]
    return seconds + [math.nan] * (epochs - len(seconds))


_STAMP = re.compile(r"^(\d{8}T\d{6}Z)(?:-(\d+))?$")


def prune_previous(checkpoint_dir: Path, keep: int) -> list[Path]:
    """Delete all but the ``keep`` newest set-aside runs of ``checkpoint_dir``; return them.

    Only folders named as :func:`set_aside` names them (``<UTC stamp>[-n]``) are touched, oldest
    first by (stamp, n); anything else in ``.previous`` is left alone.
    """
    if keep < 0:
        raise ValueError(f"keep must be >= 0, got {keep}")
    root = previous_dir(checkpoint_dir)
    runs = []
    for path in root.iterdir() if root.is_dir() else []:
        match = _STAMP.match(path.name)
        if match and path.is_dir():
            runs.append(((match.group(1), int(match.group(2) or 1)), path))
    runs.sort()
    doomed = [path for _, path in runs[: max(len(runs) - keep, 0)]]
    for path in doomed:
        shutil.rmtree(path)
    return doomed


def decide_resume(
    checkpoint_dir: Path,
    params: Params,
    scene: str,
    data_fingerprint: str,
    keep_complete: bool = False,
) -> ResumeDecision:
    """Continue from ``last.pt`` if it is an unfinished run of the same params and data.

    Otherwise move existing checkpoints aside (:func:`set_aside`) and start fresh; the returned
    message says which and why (printed by the training loop). A *finished* run of the same
    params and data is retrained (what a DVC rerun of the stage asks for), unless
    ``keep_complete``: then it is continued like an unfinished one, with no epoch left to train
    (the loop only writes its outputs again; ``pipeline/train.py --keep-complete``, used by
    ``tools/run_profile.py``).
    """
    last = checkpoint_path(checkpoint_dir, "last")
    if not last.exists():
        # best_*.pt of an older run without last.pt
        moved, note = _set_aside_note(checkpoint_dir, params.train.keep_previous)
        return ResumeDecision(None, f"starting a new run (no {last}){note}", moved)
    reason: str | None = None
    state: dict[str, Any] | None = None
    try:
        state = load_checkpoint(last)
    except CheckpointError as err:
        reason = f"unreadable checkpoint ({err})"
    complete = state is not None and int(state["epoch"]) >= params.train.epochs
    if state is not None:
        current = config.to_dict(params)
        diffs = _differences(state["params"], current, scene)
        if diffs:
            shown = "; ".join(diffs[:3]) + (f"; +{len(diffs) - 3} more" if len(diffs) > 3 else "")
            reason = f"params changed ({shown})"
        elif state.get("data_fingerprint") != data_fingerprint:
            reason = "the processed data or the mapping cache changed"
        elif complete and not keep_complete:
            reason = (
                f"the run in {checkpoint_dir} is complete ({state['epoch']} epochs); retraining"
            )
    if reason is None and state is not None:
        note = ""
        if state.get("code_fingerprint") != code_fingerprint():
            note = (
                "; note: the thermodepth code changed since this checkpoint (remove "
                f"{checkpoint_dir} to start fresh with the new code)"
            )
        if complete:
            what = (
                f"the run in {checkpoint_dir} is complete ({state['epoch']} epochs) with these "
                "params and data: kept, not retrained (its outputs are written again)"
            )
        else:
            what = f"resuming from {last} (epoch {state['epoch']}/{params.train.epochs})"
        return ResumeDecision(state, what + note)
    moved, note = _set_aside_note(checkpoint_dir, params.train.keep_previous)
    return ResumeDecision(None, f"starting a new run: {reason}{note}", moved)


def _set_aside_note(checkpoint_dir: Path, keep: int) -> tuple[Path | None, str]:
    had = checkpoint_dir.is_dir() and any(checkpoint_dir.glob("*.pt"))
    moved = set_aside(checkpoint_dir, keep)
    if moved is not None:
        return moved, f"; previous checkpoints moved to {moved} (keeping the newest {keep})"
    if had:
        return None, "; previous checkpoints deleted (train.keep_previous: 0)"
    return None, ""
