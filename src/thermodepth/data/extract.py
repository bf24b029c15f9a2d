"""The extract stage: raw ViViD layout (or an already-processed ViViD root) → processed layout.

Per sequence (in parallel, one process per sequence):

* frames are subsampled by upstream's speed rule (:func:`select_frames`);
* thermal frames are resized to ``(extract.height, extract.width)`` with
  :func:`thermodepth.data.preprocess.resize_thermal`, intrinsics scaled with
  :func:`thermodepth.camera.scale_intrinsics`, GT depth carried with the masked nearest
  :func:`thermodepth.data.resample.resize_depth`;
* kept frames keep their original six-digit stems; ``poses_T.txt`` row ``i`` is the ``i``-th kept
  frame; ``cam_T.txt`` is the scaled 3×3 ``K``.

Then the split lists (:mod:`thermodepth.data.splits`) and ``manifest.json`` are written. Every
input is validated while it is read; the first problem aborts the stage with one line naming the
file, and — everything being written into a temporary directory renamed at the end — leaves no
partial output behind.
"""

from __future__ import annotations

import functools
import logging
import os
import shutil
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np

from thermodepth import vivid
from thermodepth.camera import scale_intrinsics
from thermodepth.config import to_dict
from thermodepth.data import layout, processed, raw, splits
from thermodepth.data.files import (
    check_intrinsics_for_size,
    png_size,
    read_depth_npy,
    read_depth_png,
    read_thermal_png,
)
from thermodepth.data.preprocess import resize_thermal
from thermodepth.data.resample import resize_depth
from thermodepth.data.sources import READERS, SourceSequence
from thermodepth.fileio import atomic_dir, check_disjoint, write_json, write_text
from thermodepth.parallel import run_jobs
from thermodepth.params import ExtractParams

log = logging.getLogger("thermodepth.extract")

MANIFEST = "manifest.json"
MANIFEST_FORMAT = "thermodepth-processed/1"
WRITER = "extract"  # the marker atomic_dir leaves in the processed root (thermodepth.fileio)
# Upstream deletes a prepared sequence with fewer than 3 frames (prepare_train_data_VIVID.py):
# it cannot form a single group of target + references.
MIN_KEPT_FRAMES = 3


def select_frames(speeds: np.ndarray, min_speed: float) -> np.ndarray:
    """Indices of the frames kept by upstream's speed rule (``VIVIDRawLoader.get_scene_imgs``).

    The speeds of frames are summed, starting from the frame after the last kept one and
    including the current frame; a frame is kept once that sum exceeds ``min_speed`` (strictly),
    and the sum restarts. With ``min_speed = 0`` every frame with a non-zero speed is kept.

    Args:
        speeds: ``[N]`` per-frame average speeds (``avg_velocity_thermal.txt``).

    Example:
        >>> select_frames(np.array([0.1, 0.1, 0.2, 0.05, 0.05, 0.05, 0.5]), 0.15).tolist()
        [1, 2, 5, 6]
    """
    speeds = np.asarray(speeds, dtype=np.float64)
    if speeds.ndim != 1:
        raise ValueError(f"select_frames: expected speeds [N], got shape {speeds.shape}")
    keep: list[int] = []
    cum = 0.0
    for i, v in enumerate(speeds):
        cum += v
        if abs(cum) > min_speed:  # upstream: np.linalg.norm of the (scalar) running sum
            keep.append(i)
            cum = 0.0
    return np.asarray(keep, dtype=np.int64)


def read_frame_list(path: str | Path) -> list[str]:
    """Frame stems listed in a file (one per line, or whitespace-separated; integers or stems).

    Upstream's ``well_lit_from_varying.txt`` holds frame numbers (``np.genfromtxt(...).astype
    (int)``); they are normalized to six-digit stems (``12 → "000012"``).
    """
    path = Path(path)
    try:
        tokens = path.read_text().split()
    except FileNotFoundError:
        raise ValueError(
            f"{path}: well-lit frame list not found (extract.well_lit_frames)"
        ) from None
    except (OSError, UnicodeDecodeError) as err:
        cause = err.strerror if isinstance(err, OSError) else "not a text file"
        raise ValueError(
            f"{path}: cannot read the well-lit frame list (extract.well_lit_frames): {cause}"
        ) from None
    stems: list[str] = []
    for tok in tokens:
        stem = Path(tok).stem
        try:
            stems.append(layout.frame_name(int(float(stem))))
        except ValueError:
            raise ValueError(f"{path}: '{tok}' is not a frame number or stem") from None
    if not stems:
        raise ValueError(f"{path}: well-lit frame list is empty")
    return stems


@dataclass(frozen=True)
class SequenceJob:
    """One output sequence to produce (picklable: sent to a worker process).

    Attributes:
        source: ``"raw"`` (raw ViViD layout) or ``"processed"`` (already-processed root).
        root: the source root.
        name: source sequence name.
        out_name: output sequence name (differs for the well-lit subset).
        height, width: processed size.
        min_speed: speed threshold of :func:`select_frames` (raw sources only).
        K: float64 ``[3, 3]`` raw intrinsics (raw sources only; processed ones carry their own).
        only_stems: if set, only these frame stems are kept (after speed subsampling).
    """

    source: Literal["raw", "processed"]
    root: Path
    name: str
    out_name: str
    height: int
    width: int
    min_speed: float
    K: np.ndarray | None
    only_stems: frozenset[str] | None = None


def _link_or_copy(src: Path, dst: Path) -> None:
    # A hard link costs no space and no time; across file systems fall back to a copy.
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


def _write_png(path: Path, image: np.ndarray) -> None:
    if not cv2.imwrite(str(path), image):
        raise OSError(f"{path}: cannot write PNG")


def _write_sequence_meta(out: Path, poses: np.ndarray | None, K: np.ndarray) -> None:
    if poses is not None:  # a source without GT poses has no poses_T.txt
        np.savetxt(out / layout.PROC_POSES, poses.reshape(-1, 12), fmt="%.9e")
    np.savetxt(out / layout.PROC_CAM, K, fmt="%.9e")


def process_sequence(job: SequenceJob, out_root: Path) -> dict[str, Any]:
    """Produce ``<out_root>/<job.out_name>`` from one source sequence; returns its statistics.

    Nothing is written when fewer than :data:`MIN_KEPT_FRAMES` frames are kept (the caller
    drops the sequence with a warning).
    """
    size = (job.height, job.width)
    if job.source == "raw":
        if job.K is None:
            raise ValueError(f"{job.root}: raw source without calibration")
        seq = raw.load_raw_sequence(job.root, job.name)
        frames, poses, K_src = seq.frames, seq.poses, job.K
        keep = select_frames(seq.speeds, job.min_speed)
        depth_paths = [seq.depth_path(i) for i in range(len(frames))]
    else:
        pseq = processed.load_sequence(job.root, job.name)
        frames, poses, K_src = pseq.frames, pseq.poses, pseq.K  # its own K, at its own size
        keep = np.arange(len(frames))  # already subsampled
        depth_paths = [pseq.depth_path(i) for i in range(len(frames))]
    if job.only_stems is not None:
        keep = np.asarray([i for i in keep if frames[i].stem in job.only_stems], dtype=np.int64)
    stats: dict[str, Any] = {"source_frames": len(frames), "kept_frames": len(keep)}
    if len(keep) < MIN_KEPT_FRAMES:
        return stats
    src_shape = _common_frame_size([frames[i] for i in keep])
    depth_shape = _depth_shape(job, depth_paths[keep[0]], src_shape)
    stats["source_size"] = list(src_shape)
    where = str(job.root / layout.RAW_CALIB) if job.source == "raw" else str(job.root / job.name)
    K = scale_intrinsics(check_intrinsics_for_size(K_src, src_shape, where), src_shape, size)
    out = out_root / job.out_name
    (out / layout.PROC_THERMAL_DIR).mkdir(parents=True)
    (out / layout.PROC_DEPTH_DIR).mkdir()
    for i in keep:
        thermal = read_thermal_png(frames[i], src_shape)  # validates every kept frame
        depth = read_depth_npy(depth_paths[i], depth_shape)
        png = out / layout.PROC_THERMAL_DIR / frames[i].name
        npy = out / layout.PROC_DEPTH_DIR / f"{frames[i].stem}.npy"
        if job.source == "processed" and src_shape == size:
            _link_or_copy(frames[i], png)  # already at size: carry the validated file as it is
        else:
            _write_png(png, resize_thermal(thermal, *size))
        if job.source == "processed" and depth_shape == size and _is_canonical(depth_paths[i]):
            _link_or_copy(depth_paths[i], npy)
        else:
            np.save(npy, resize_depth(depth, *size))
    _write_sequence_meta(out, poses[keep], K)
    return stats


@dataclass(frozen=True)
class SourceJob:
    """One sequence of a non-ViViD source (``extract.format``) to produce (picklable)."""

    seq: SourceSequence
    height: int
    width: int
    min_speed: float


def process_source(job: SourceJob, out_root: Path) -> dict[str, Any]:
    """Produce ``<out_root>/<seq.name>`` from one :class:`SourceSequence`; returns statistics.

    As :func:`process_sequence`: frames kept by :func:`select_frames` on the sequence's motion
    (every frame when it has no GT poses), resized, ``K`` scaled; GT depth and poses written
    only where the source has them. Nothing is written below :data:`MIN_KEPT_FRAMES` frames.
    """
    seq, size = job.seq, (job.height, job.width)
    n = len(seq.frames)
    keep = select_frames(seq.motion, job.min_speed) if seq.motion is not None else np.arange(n)
    stats: dict[str, Any] = {"source_frames": n, "kept_frames": len(keep)}
    stats["ground_truth"] = {"depth": seq.depth is not None, "poses": seq.poses is not None}
    if len(keep) < MIN_KEPT_FRAMES:
        return stats
    src_shape = _common_frame_size([seq.frames[i] for i in keep])
    if seq.size is not None and seq.size != src_shape:
        raise ValueError(
            f"{seq.K_source}: intrinsics belong to {seq.size[1]}x{seq.size[0]} frames, but the "
            f"frames of {seq.frames[0].parent} are {src_shape[1]}x{src_shape[0]}"
        )
    stats["source_size"] = list(src_shape)
    K = scale_intrinsics(check_intrinsics_for_size(seq.K, src_shape, seq.K_source), src_shape, size)
    out = out_root / seq.name
    (out / layout.PROC_THERMAL_DIR).mkdir(parents=True)
    if seq.depth is not None:
        (out / layout.PROC_DEPTH_DIR).mkdir()
    for i in keep:
        thermal = read_thermal_png(seq.frames[i], src_shape)
        png = out / layout.PROC_THERMAL_DIR / f"{seq.stems[i]}.png"
        _write_png(png, resize_thermal(thermal, *size))
        if seq.depth is not None:
            depth = read_depth_png(seq.depth[i], seq.depth_scale, src_shape)
            np.save(out / layout.PROC_DEPTH_DIR / f"{seq.stems[i]}.npy", resize_depth(depth, *size))
    _write_sequence_meta(out, None if seq.poses is None else seq.poses[keep], K)
    return stats


def _common_frame_size(frames: list[Path]) -> tuple[int, int]:
    """The frame size of a sequence: that of most of its frames (read from the PNG headers, so
    the odd frame is the one blamed even when it comes first)."""
    sizes = [png_size(f) for f in frames]
    common = Counter(sizes).most_common(1)[0][0]
    for frame, hw in zip(frames, sizes, strict=True):
        if hw != common:
            n = sizes.count(common)
            raise ValueError(
                f"{frame}: thermal frame has shape {hw}, but {n} of the sequence's {len(frames)} "
                f"frames have {common} (one size per sequence)"
            )
    return common


def _is_canonical(depth_path: Path) -> bool:
    """Whether a (validated) depth file is stored as float32 ``[H, W]`` (else it is rewritten)."""
    stored = np.load(depth_path, mmap_mode="r", allow_pickle=False)
    return stored.dtype == np.float32 and stored.ndim == 2


def _depth_shape(job: SequenceJob, first: Path, thermal_shape: tuple[int, int]) -> tuple[int, int]:
    """Expected GT depth size of a sequence: the thermal size for raw sources (depth warped into
    the thermal camera); for processed roots, that of its first depth map, which must have the
    thermal aspect ratio (upstream's preparation stores ``Depth_T`` unresized, at the raw size,
    beside resized thermal frames)."""
    if job.source == "raw":
        return thermal_shape
    dh, dw = read_depth_npy(first).shape
    th, tw = thermal_shape
    if abs(dh * tw - dw * th) > 0.01 * dh * tw:
        raise ValueError(
            f"{first}: depth size {(dh, dw)} does not have the aspect ratio of the thermal "
            f"frames {thermal_shape}"
        )
    return (dh, dw)


def _discover(root: Path) -> tuple[Literal["raw", "processed"], list[str]]:
    if not root.exists():
        raise ValueError(f"{root}: raw root not found (set extract.raw_root in params.yaml)")
    if not root.is_dir():
        raise ValueError(f"{root}: raw root is not a directory")
    if raw.is_raw_root(root):
        return "raw", raw.list_sequences(root)
    if processed.is_processed_root(root):
        return "processed", processed.list_sequences(root)
    raise ValueError(
        f"{root}: neither a raw ViViD root (no {layout.RAW_CALIB}, no "
        f"<seq>/{layout.RAW_THERMAL_DIR}) nor a processed root (no <seq>/{layout.PROC_CAM})"
    )


def _warn(message: str, collected: list[str]) -> None:
    log.warning("extract: %s", message)
    collected.append(message)


def _well_lit_source(
    root: Path, source: str, names: list[str], params: ExtractParams, warns: list[str]
) -> tuple[str | None, frozenset[str] | None]:
    """Where the well-lit subset comes from: ``(source sequence, listed stems)``, or ``None``.

    From the ``extract.well_lit_frames`` list (cut from the varying sequence), else — processed
    roots only — the subset already there (ours, or upstream's ``..._well_lit`` folder).
    """
    if vivid.VARYING_SEQ not in names:
        if params.well_lit_frames is not None:
            _warn(f"{params.well_lit_frames}: {vivid.VARYING_SEQ} not found, no subset", warns)
        return None, None
    if params.well_lit_frames is not None:
        stems = frozenset(read_frame_list(params.well_lit_frames))
        thermal = layout.RAW_THERMAL_DIR if source == "raw" else Path(layout.PROC_THERMAL_DIR)
        src_dir = root / vivid.VARYING_SEQ / thermal
        unknown = sorted(stems - {p.stem for p in layout.sorted_frames(src_dir, ".png")})
        if unknown:
            raise ValueError(
                f"{params.well_lit_frames}: {len(unknown)} listed frames are not frames of "
                f"{src_dir} (first: {unknown[0]})"
            )
        return vivid.VARYING_SEQ, stems
    if source == "processed":
        for candidate in (vivid.WELL_LIT_SEQ, vivid.UPSTREAM_WELL_LIT_SEQ):
            if candidate in names:
                return candidate, None
    return None, None


def _write_splits(
    out: Path, plan: dict[str, splits.SceneSplit], dropped: set[str], root: Path, min_speed: float
) -> dict[str, list[str]]:
    """Write every split file without the ``dropped`` sequences; returns ``{stem: names}``."""
    files = {
        stem: [n for n in names if n not in dropped]
        for stem, names in splits.split_files(plan).items()
    }
    for scene in plan:
        for split in ("train", "val", "test"):
            if not files[f"{split}_{scene}"]:
                raise ValueError(
                    f"{root}: scene type '{scene}' has no {split} sequence left after "
                    f"subsampling (too few frames pass min_speed {min_speed})"
                )
    for stem, names in files.items():
        write_text(out / f"{stem}.txt", "".join(f"{n}\n" for n in names))
    return files


def extract(raw_root: str | Path, out_dir: str | Path, params: ExtractParams) -> dict[str, Any]:
    """Run the extract stage: ``raw_root`` (raw or processed ViViD layout) → ``out_dir``.

    Returns:
        The manifest written to ``<out_dir>/manifest.json``.

    Raises:
        ValueError: any invalid input (one line naming the file and the cause); ``out_dir`` is
            then left as it was (absent, or the previous complete output).
    """
    root, out = Path(raw_root), Path(out_dir)
    try:
        check_disjoint([out], [root, params.well_lit_frames])
    except ValueError as err:
        # A processed root is accepted as input, but never the stage's own output: DVC removes
        # a stage's outputs before running it, so the input would be gone.
        raise ValueError(
            f"{err} (extract.raw_root may be an already-processed root, but not this output or "
            "a folder around or inside it)"
        ) from None
    if params.format != "vivid":
        return _extract_source(root, out, params)
    source, names = _discover(root)
    warns: list[str] = []
    subsets = (vivid.WELL_LIT_SEQ, vivid.UPSTREAM_WELL_LIT_SEQ)
    for name in names:
        if not splits.known_sequence(name) and not (source == "processed" and name in subsets):
            _warn(f"{root / name}: not a ViViD sequence name, ignored", warns)
    lit_source, lit_stems = _well_lit_source(root, source, names, params, warns)
    plan, plan_warns = splits.plan_splits(names, params.protocol, well_lit=lit_source is not None)
    for w in plan_warns:
        _warn(w, warns)
    if not plan:
        raise ValueError(f"{root}: no ViViD sequences found (expected e.g. indoor_robust_global)")

    K = raw.read_calibration(root) if source == "raw" else None
    job = partial(
        SequenceJob,
        source,
        root,
        height=params.height,
        width=params.width,
        min_speed=params.min_speed,
        K=K,
    )
    wanted = [n for s in plan.values() for n in s.sequences() if n != vivid.WELL_LIT_SEQ]
    jobs = [job(name=n, out_name=n) for n in wanted]
    if lit_source is not None:
        jobs.append(job(name=lit_source, out_name=vivid.WELL_LIT_SEQ, only_stems=lit_stems))

    with atomic_dir(out, WRITER) as tmp:
        fn = functools.partial(process_sequence, out_root=tmp)
        stats, dropped = _run_jobs(fn, jobs, [j.out_name for j in jobs], params, warns)
        files = _write_splits(tmp, plan, dropped, root, params.min_speed)
        manifest = _manifest(str(raw_root), source, params, stats, dropped, files, warns)
        write_json(tmp / MANIFEST, manifest)
    return manifest


def _run_jobs(
    fn: Callable[[Any], dict[str, Any]],
    jobs: Sequence[Any],
    names: list[str],
    params: ExtractParams,
    warns: list[str],
) -> tuple[dict[str, dict[str, Any]], set[str]]:
    """Run one job per output sequence; ``(statistics by name, names dropped for too few
    kept frames)``, each drop warned."""
    results = run_jobs(fn, list(jobs), params.workers, "extract")
    stats = dict(zip(names, results, strict=True))
    dropped = {n for n, s in stats.items() if s["kept_frames"] < MIN_KEPT_FRAMES}
    for name in sorted(dropped):
        kept, total = stats[name]["kept_frames"], stats[name]["source_frames"]
        _warn(
            f"sequence '{name}': {kept} of {total} frames kept (min_speed "
            f"{params.min_speed}), fewer than {MIN_KEPT_FRAMES}; skipped",
            warns,
        )
    return stats, dropped


def _manifest(
    root: str,
    source: str,
    params: ExtractParams,
    stats: dict[str, dict[str, Any]],
    dropped: set[str],
    files: dict[str, list[str]],
    warns: list[str],
) -> dict[str, Any]:
    return {
        "format": MANIFEST_FORMAT,
        "source": {"root": root, "layout": source},
        # Without workers: the output does not depend on it.
        "params": {k: v for k, v in to_dict(params).items() if k != "workers"},
        "size": [params.height, params.width],
        "sequences": {n: s for n, s in sorted(stats.items()) if n not in dropped},
        "dropped": sorted(dropped),
        "splits": files,
        "warnings": warns,
    }


def _source_splits(
    seqs: list[SourceSequence], dropped: set[str], root: Path
) -> dict[str, list[str]]:
    """``{split file stem: names}`` of a non-ViViD source: ``train/val/test_<scene>`` of every
    scene type it has, and ``test_<group>`` for the Table I groups of those scene types (empty
    when the source has none of them, so that eval says so instead of failing) and the source's
    own groups."""
    kept = [s for s in seqs if s.name not in dropped]
    files: dict[str, list[str]] = {}
    for scene in sorted({s.scene for s in seqs}):
        mine = [s for s in kept if s.scene == scene]
        for split in ("train", "val", "test"):
            files[f"{split}_{scene}"] = [s.name for s in mine if s.split == split]
        if not files[f"train_{scene}"]:
            raise ValueError(f"{root}: scene type '{scene}' has no training sequence left")
        groups = {*vivid.depth_groups(scene), *(g for s in mine for g in s.groups)}
        for group in sorted(groups):
            files[f"test_{group}"] = [s.name for s in mine if group in s.groups]
    return files


def _extract_source(root: Path, out: Path, params: ExtractParams) -> dict[str, Any]:
    """The extract stage for ``extract.format`` other than ``vivid`` (:mod:`thermodepth.data
    .sources`): the same processed layout, without ``Depth_T``/``poses_T.txt`` where the source
    has no GT."""
    if not root.is_dir():
        raise ValueError(f"{root}: raw root not found or not a directory (extract.raw_root)")
    if params.well_lit_frames is not None:
        raise ValueError(
            f"extract.well_lit_frames applies to format vivid only (format: {params.format})"
        )
    if params.protocol != "default":
        raise ValueError(
            f"extract.protocol {params.protocol!r} is ViViD's; format {params.format} uses its "
            "own split (docs/datasets.md): set protocol: default"
        )
    warns: list[str] = []
    seqs = READERS[params.format](root, partial(_warn, collected=warns))
    without_gt = [s.name for s in seqs if s.depth is None or s.poses is None]
    if without_gt:
        _warn(
            f"{len(without_gt)} sequences without GT depth/poses ({', '.join(without_gt[:3])}"
            f"{', ...' if len(without_gt) > 3 else ''}): they train self-supervised; validation "
            "and evaluation skip them",
            warns,
        )
    jobs = [SourceJob(s, params.height, params.width, params.min_speed) for s in seqs]
    with atomic_dir(out, WRITER) as tmp:
        fn = functools.partial(process_source, out_root=tmp)
        stats, dropped = _run_jobs(fn, jobs, [s.name for s in seqs], params, warns)
        files = _source_splits(seqs, dropped, root)
        for stem, names in files.items():
            write_text(tmp / f"{stem}.txt", "".join(f"{n}\n" for n in names))
        manifest = _manifest(str(root), params.format, params, stats, dropped, files, warns)
        write_json(tmp / MANIFEST, manifest)
    return manifest
