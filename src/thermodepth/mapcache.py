"""The mapping cache (stage ``map``): every training/validation group, mapped once, on disk.

The photometric loss compares mapped frames of one group (paper Sec. IV: the TCTR histogram is
computed over the group used for the loss), so the mapping is a function of the *group*, not of
a frame. Groups never change between epochs, so the map stage computes them once and training
reads them memory-mapped. Layout (docs/architecture.md, "Mapping cache")::

    <seq>.npy        uint8 [G, L, H, W]  mapped group (time order, target in the middle)
    <seq>.index.npy  int64 [G, L]        positions of the group's frames in the sorted frame list
    manifest.json    {"method", "n_bins", "clip_limit", "tile_grid", "interval",
                      "sequence_length", "scene", "sequences": {"<seq>": {"groups", "split"}}}

One array per sequence, not one file per frame: DVC hashes and copies every file of an output.

Groups (:func:`group_positions`): target ``t`` with frames ``t + interval·j``, ``j ∈ [−m, m]``,
``m = (L − 1) / 2``, for every ``t`` whose group lies inside the sequence (upstream
``SequenceFolder.crawl_folders`` for L = 3).
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NoReturn

import numpy as np
from tqdm import tqdm

from thermodepth.data.layout import read_split
from thermodepth.data.processed import load_sequence
from thermodepth.fileio import atomic_dir, check_disjoint, write_json
from thermodepth.mapping import METHODS, apply_method
from thermodepth.parallel import run_jobs
from thermodepth.params import SCENE_TYPES, MappingParams

MANIFEST = "manifest.json"
WRITER = "map"  # the marker atomic_dir leaves in the cache (thermodepth.fileio)
SPLITS: tuple[str, ...] = ("train", "val")
_MANIFEST_KEYS = (
    "method", "n_bins", "clip_limit", "tile_grid", "interval", "sequence_length", "scene",
    "sequences",
)  # fmt: skip
# Sequence names become file names in the cache: keep them to one safe path component.
_SAFE_NAME = re.compile(r"^[A-Za-z0-9_.-]+$")


def group_positions(num_frames: int, sequence_length: int, interval: int) -> np.ndarray:
    """Frame positions of every complete group of a sequence: int64 ``[G, L]``.

    Row ``g`` is ``t + interval·j`` for ``j = −m .. m`` (time order, target in the middle), with
    ``t`` from ``m·interval`` to ``num_frames − 1 − m·interval``; ``G = 0`` for short sequences.

    Example:
        >>> group_positions(12, 3, 5).tolist()
        [[0, 5, 10], [1, 6, 11]]
    """
    if sequence_length < 1 or sequence_length % 2 == 0:
        raise ValueError(f"sequence_length must be odd and >= 1, got {sequence_length}")
    if interval < 1:
        raise ValueError(f"interval must be >= 1, got {interval}")
    if num_frames < 0:
        raise ValueError(f"num_frames must be >= 0, got {num_frames}")
    m = (sequence_length - 1) // 2
    offsets = interval * np.arange(-m, m + 1, dtype=np.int64)
    targets = np.arange(m * interval, num_frames - m * interval, dtype=np.int64)
    return targets[:, None] + offsets[None, :]


# --- writer -----------------------------------------------------------------------------------
@dataclass(frozen=True)
class _SequenceJob:
    """Everything one worker process needs to map one sequence (picklable)."""

    processed_root: Path
    name: str
    out_groups: Path
    out_index: Path
    method: str
    n_bins: int
    clip_limit: float
    tile_grid: int
    sequence_length: int
    interval: int


def _map_sequence(job: _SequenceJob) -> int:
    """Map every group of one sequence into ``job.out_groups``; return the number of groups.

    Frames are read once each and kept only while a later group still needs them (a group spans
    ``(L − 1)·interval + 1`` positions), so memory stays O(group span), not O(sequence).
    """
    seq = load_sequence(job.processed_root, job.name)
    positions = group_positions(len(seq), job.sequence_length, job.interval)
    out = np.lib.format.open_memmap(
        job.out_groups,
        mode="w+",
        dtype=np.uint8,
        shape=(len(positions), job.sequence_length, *seq.shape),
    )
    loaded: dict[int, np.ndarray] = {}
    for g, row in enumerate(positions):
        for pos in [p for p in loaded if p < row[0]]:
            del loaded[pos]
        for pos in row:
            if pos not in loaded:
                loaded[int(pos)] = seq.read_thermal(int(pos))
        group = np.stack([loaded[int(p)] for p in row])
        out[g] = apply_method(group, job.method, job.n_bins, job.clip_limit, job.tile_grid)
    out.flush()
    del out
    np.save(job.out_index, positions)
    return len(positions)


def _sequences(processed_root: Path, scene: str) -> list[tuple[str, str]]:
    """``(sequence, split)`` for every sequence of the train and val splits of ``scene``."""
    seen: dict[str, str] = {}
    for split in SPLITS:
        for name in read_split(processed_root, split, scene):
            if not _SAFE_NAME.match(name):
                raise ValueError(f"{split}_{scene}.txt: sequence name {name!r} is not a plain name")
            if name in seen:
                raise ValueError(
                    f"{processed_root}: sequence {name!r} is listed in both "
                    f"{seen[name]}_{scene}.txt and {split}_{scene}.txt"
                )
            seen[name] = split
    if not seen:
        raise ValueError(
            f"{processed_root}: train_{scene}.txt and val_{scene}.txt list no sequences"
        )
    return list(seen.items())


def write_cache(
    processed_root: str | Path, out_dir: str | Path, scene: str, params: MappingParams
) -> dict[str, Any]:
    """Build the mapping cache of one scene type (the map stage's body); return the manifest.

    Args:
        processed_root: processed-layout root (split files and ``<seq>/Thermal/*.png``).
        out_dir: the cache folder; replaced whole on success, untouched on any failure.
        scene: ``indoor`` or ``outdoor`` (selects the split files and ``mapping.clip_limit``).
        params: the ``mapping`` section of params.yaml.
    """
    if scene not in SCENE_TYPES:
        raise ValueError(f"unknown scene type {scene!r} (known: {', '.join(SCENE_TYPES)})")
    if params.method not in METHODS:
        raise ValueError(f"unknown mapping method {params.method!r}")
    processed_root, out_dir = Path(processed_root), Path(out_dir)
    check_disjoint([out_dir], [processed_root])
    sequences = _sequences(processed_root, scene)
    clip = params.clip_for(scene)
    with atomic_dir(out_dir, WRITER) as tmp:
        jobs = [
            _SequenceJob(
                processed_root=processed_root,
                name=name,
                out_groups=tmp / f"{name}.npy",
                out_index=tmp / f"{name}.index.npy",
                method=params.method,
                n_bins=params.n_bins,
                clip_limit=clip,
                tile_grid=params.tile_grid,
                sequence_length=params.sequence_length,
                interval=params.interval,
            )
            for name, _ in sequences
        ]
        counts = dict(
            zip(
                [n for n, _ in sequences],
                run_jobs(_map_sequence, jobs, params.workers, desc=f"map {scene}"),
                strict=True,
            )
        )
        manifest: dict[str, Any] = {
            "method": params.method,
            "n_bins": params.n_bins,
            "clip_limit": clip,
            "tile_grid": params.tile_grid,
            "interval": params.interval,
            "sequence_length": params.sequence_length,
            "scene": scene,
            "sequences": {
                name: {"groups": counts[name], "split": split} for name, split in sequences
            },
        }
        for name, n in counts.items():
            if n == 0:
                tqdm.write(f"warning: {name}: too few frames for one group; it contributes none")
        write_json(tmp / MANIFEST, manifest)
    return manifest


# --- reader -----------------------------------------------------------------------------------
class MappingCache:
    """Read access to a finished mapping cache (validated on open, arrays memory-mapped).

    Example:
        >>> cache = open_cache("data/mapped/indoor")  # doctest: +SKIP
        >>> cache.groups(cache.sequences[0]).shape  # doctest: +SKIP
        (G, 3, 256, 320)
    """

    def __init__(self, root: Path, manifest: dict[str, Any]) -> None:
        self.root = root
        self.manifest = manifest
        self._groups: dict[str, np.ndarray] = {}
        self._index: dict[str, np.ndarray] = {}

    def __getstate__(self) -> dict[str, Any]:
        # Pickle paths, not array data (e.g. into a DataLoader worker); each process re-maps.
        return {"root": self.root, "manifest": self.manifest}

    def __setstate__(self, state: dict[str, Any]) -> None:
        MappingCache.__init__(self, state["root"], state["manifest"])

    @property
    def sequences(self) -> list[str]:
        """Sequence names, sorted."""
        return sorted(self.manifest["sequences"])

    def sequences_in(self, split: str) -> list[str]:
        """Sequences of one split (``train`` or ``val``), sorted."""
        if split not in SPLITS:
            raise ValueError(f"unknown split {split!r} (known: {', '.join(SPLITS)})")
        return [s for s in self.sequences if self.manifest["sequences"][s]["split"] == split]

    def split(self, seq: str) -> str:
        return str(self._entry(seq)["split"])

    def groups(self, seq: str) -> np.ndarray:
        """Mapped groups of ``seq``: uint8 ``[G, L, H, W]``, memory-mapped read-only."""
        self._entry(seq)
        if seq not in self._groups:
            self._groups[seq] = np.load(self.root / f"{seq}.npy", mmap_mode="r", allow_pickle=False)
        return self._groups[seq]

    def index(self, seq: str) -> np.ndarray:
        """Frame positions of each group of ``seq``: int64 ``[G, L]``."""
        self._entry(seq)
        if seq not in self._index:
            self._index[seq] = np.load(self.root / f"{seq}.index.npy", allow_pickle=False)
        return self._index[seq]

    def check_params(self, params: MappingParams, scene: str) -> None:
        """Raise ``ValueError`` if the cache was built with other mapping params or scene."""
        expected = {
            "method": params.method,
            "n_bins": params.n_bins,
            "clip_limit": params.clip_for(scene),
            "tile_grid": params.tile_grid,
            "interval": params.interval,
            "sequence_length": params.sequence_length,
            "scene": scene,
        }
        diffs = [f"{k}={self.manifest[k]!r} (params: {v!r})" for k, v in expected.items()
                 if self.manifest[k] != v]  # fmt: skip
        if diffs:
            raise ValueError(
                f"{self.root / MANIFEST}: cache built with {', '.join(diffs)}; rerun the map stage"
            )

    def _entry(self, seq: str) -> dict[str, Any]:
        try:
            return self.manifest["sequences"][seq]
        except KeyError:
            raise KeyError(f"{self.root}: no sequence {seq!r} in the mapping cache") from None


def _fail(path: Path, problem: str) -> NoReturn:
    raise ValueError(f"{path}: {problem} (rebuild it with the map stage)")


def open_cache(cache_dir: str | Path) -> MappingCache:
    """Open and validate a mapping cache written by :func:`write_cache`.

    Checks the manifest's keys and types, and for every sequence that both array files exist with
    the dtypes and shapes the manifest implies (array headers only; data stays on disk), that all
    sequences share one frame size, and that the index rows are ``t + interval·j``.

    Raises:
        ValueError: a missing, incomplete or inconsistent cache, naming the file.
    """
    root = Path(cache_dir)
    path = root / MANIFEST
    if not path.is_file():
        _fail(path, "mapping cache manifest not found")
    try:
        manifest = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        _fail(path, f"unreadable manifest ({err})")
    if not isinstance(manifest, dict) or any(k not in manifest for k in _MANIFEST_KEYS):
        _fail(path, f"manifest needs the keys {list(_MANIFEST_KEYS)}")
    seqs = manifest["sequences"]
    length, interval = manifest["sequence_length"], manifest["interval"]
    if not isinstance(seqs, dict) or not isinstance(length, int) or not isinstance(interval, int):
        _fail(path, "malformed manifest (sequences, sequence_length or interval)")
    m = (length - 1) // 2
    offsets = interval * np.arange(-m, m + 1, dtype=np.int64)
    frame_shape: tuple[int, ...] | None = None
    cache = MappingCache(root, manifest)
    for seq, entry in seqs.items():
        if (
            not isinstance(entry, dict)
            or entry.get("split") not in SPLITS
            or not isinstance(entry.get("groups"), int)
        ):
            _fail(path, f"sequence {seq!r}: entry needs 'groups' and a split in {list(SPLITS)}")
        n = entry["groups"]
        for file in (root / f"{seq}.npy", root / f"{seq}.index.npy"):
            if not file.is_file():
                _fail(file, "missing array of the mapping cache")
        try:
            groups, index = cache.groups(seq), cache.index(seq)
        except (OSError, ValueError) as err:
            _fail(root / f"{seq}.npy", f"unreadable cache array ({err})")
        if groups.dtype != np.uint8 or groups.ndim != 4 or groups.shape[:2] != (n, length):
            _fail(root / f"{seq}.npy", f"expected uint8 [{n}, {length}, H, W], got "
                  f"{groups.dtype} {list(groups.shape)}")  # fmt: skip
        if index.dtype != np.int64 or index.shape != (n, length):
            _fail(root / f"{seq}.index.npy", f"expected int64 [{n}, {length}], got "
                  f"{index.dtype} {list(index.shape)}")  # fmt: skip
        if not np.array_equal(index - index[:, m : m + 1], np.broadcast_to(offsets, index.shape)):
            _fail(root / f"{seq}.index.npy", f"rows are not t + {interval}·j (j = -{m}..{m})")
        if n and frame_shape is not None and groups.shape[2:] != frame_shape:
            _fail(root / f"{seq}.npy", f"frame size {groups.shape[2:]} differs from {frame_shape}")
        if n:
            frame_shape = groups.shape[2:]
    return cache
