"""Resuming an interrupted training run from ``last.pt``.

DVC keeps ``checkpoints/<scene>`` across runs (``persist: true``), so after a crash or
``kill -9`` the next ``dvc repro`` finds the last completed epoch there. Training continues from
it only when the checkpoint belongs to *this* run: the same ``model``, ``loss``, ``train`` and
``mapping`` params and validation depth caps (:func:`resume_keys`), the same input data, and
not yet finished. Anything else starts fresh; the old checkpoints are moved aside, never
deleted, and the reason is printed. A change of the library code is reported, not enforced
(a fixed comment should not throw away hours of training).

Why this is enough for an exact resume: ``last.pt`` is written (atomically) at the end of every
epoch and holds the weights, the optimizer state and the counters; every random draw of an epoch
(sample order, augmentation) comes from generators seeded by ``(seed, epoch, ...)`` rather than
from a global stream, so epoch ``e`` sees the same batches whether or not the process restarted
before it.
"""

from __future__ import annotations

import hashlib
import shutil
import time
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import thermodepth
from thermodepth import config
from thermodepth.checkpoint import CheckpointError, checkpoint_path, load_checkpoint
from thermodepth.params import Params

# Keys that cannot change the trained weights or the checkpoint choice: DataLoader workers
# (every sample has its own generator) and the process counts of other stages.
_IRRELEVANT = ("train.num_workers", "mapping.workers")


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
    """SHA-256 over the names (relative to ``root``) and contents of ``paths``, sorted."""
    digest = hashlib.sha256()
    for path in sorted(Path(p) for p in paths):
        name = str(path.relative_to(root)) if root is not None else str(path)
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


def set_aside(checkpoint_dir: Path) -> Path | None:
    """Move the ``.pt`` files of ``checkpoint_dir`` to ``<checkpoint_dir>.previous/<UTC time>/``.

    Outside the DVC output on purpose: DVC would otherwise cache every set-aside copy.
    Returns the new folder, or None when there was nothing to move.
    """
    files = sorted(checkpoint_dir.glob("*.pt")) if checkpoint_dir.is_dir() else []
    if not files:
        return None
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    dest = checkpoint_dir.with_name(f"{checkpoint_dir.name}.previous") / stamp
    n = 1
    while dest.exists():
        n += 1
        dest = dest.with_name(f"{stamp}-{n}")
    dest.mkdir(parents=True)
    for f in files:
        shutil.move(str(f), dest / f.name)
    return dest


def decide_resume(
    checkpoint_dir: Path, params: Params, scene: str, data_fingerprint: str
) -> ResumeDecision:
    """Continue from ``last.pt`` if it is an unfinished run of the same params and data.

    Otherwise move existing checkpoints aside (:func:`set_aside`) and start fresh; the returned
    message says which and why (printed by the training loop).
    """
    last = checkpoint_path(checkpoint_dir, "last")
    if not last.exists():
        moved = set_aside(checkpoint_dir)  # best_*.pt of an older run without last.pt
        note = f"; moved older checkpoints to {moved}" if moved else ""
        return ResumeDecision(None, f"starting a new run (no {last}){note}", moved)
    reason: str | None = None
    state: dict[str, Any] | None = None
    try:
        state = load_checkpoint(last)
    except CheckpointError as err:
        reason = f"unreadable checkpoint ({err})"
    if state is not None:
        current = config.to_dict(params)
        diffs = _differences(state["params"], current, scene)
        if diffs:
            shown = "; ".join(diffs[:3]) + (f"; +{len(diffs) - 3} more" if len(diffs) > 3 else "")
            reason = f"params changed ({shown})"
        elif state.get("data_fingerprint") != data_fingerprint:
            reason = "the processed data or the mapping cache changed"
        elif int(state["epoch"]) >= params.train.epochs:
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
        return ResumeDecision(
            state,
            f"resuming from {last} (epoch {state['epoch']}/{params.train.epochs}){note}",
        )
    moved = set_aside(checkpoint_dir)
    return ResumeDecision(
        None, f"starting a new run: {reason}; previous checkpoints moved to {moved}", moved
    )
