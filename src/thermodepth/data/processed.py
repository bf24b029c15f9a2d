"""Readers of the processed layout (written by extract; read by map, train and eval).

The one way to open a processed sequence::

    seq = load_sequence("data/processed", "indoor_robust_global")
    len(seq)                 # N frames (sorted Thermal/*.png)
    seq.read_thermal(0)      # uint16 [H, W] raw counts
    seq.read_depth(0)        # float32 [H, W] metres, 0 = no GT
    seq.poses                # float64 [N, 3, 4] camera-to-world, row i = frame i
    seq.K                    # float64 [3, 3] at the processed size
    seq.thermal_stack()      # uint16 [N, H, W], read once and kept

Everything read is validated; a problem is one ``ValueError`` line naming the file.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from thermodepth.data import layout
from thermodepth.data.files import (
    check_intrinsics_for_size,
    read_depth_npy,
    read_intrinsics_txt,
    read_poses,
    read_thermal_png,
)


class ProcessedSequence:
    """One processed sequence: sorted frames, poses and intrinsics (validated on open).

    Attributes:
        root: the processed root.
        name: sequence name.
        path: ``<root>/<name>``.
        frames: thermal PNG paths in numeric order (``N``).
        poses: float64 ``[N, 3, 4]`` camera-to-world ``[R|t]`` of each frame (absent for a
            source without GT: :attr:`has_poses`, :attr:`has_gt`).
        K: float64 ``[3, 3]`` intrinsics at the processed size.
        height, width: size of every frame (that of the first; others are checked on read).
    """

    def __init__(self, root: str | Path, name: str) -> None:
        self.root = Path(root)
        self.name = name
        self.path = self.root / name
        if not self.path.is_dir():
            raise ValueError(f"{self.path}: processed sequence not found")
        self.frames: tuple[Path, ...] = tuple(
            layout.sorted_frames(self.path / layout.PROC_THERMAL_DIR, ".png")
        )
        if not self.frames:
            raise ValueError(f"{self.path / layout.PROC_THERMAL_DIR}: no thermal .png frames")
        poses_path = self.path / layout.PROC_POSES
        # A source without GT poses (extract.format folder/vividpp) has no poses_T.txt.
        self._poses: np.ndarray | None = (
            read_poses(poses_path, rows=len(self.frames)) if poses_path.is_file() else None
        )
        cam = self.path / layout.PROC_CAM
        first = read_thermal_png(self.frames[0])
        self.height, self.width = first.shape
        K = read_intrinsics_txt(cam)
        self.K: np.ndarray = check_intrinsics_for_size(K, first.shape, str(cam))
        self._stack: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.frames)

    def __repr__(self) -> str:
        return f"ProcessedSequence({self.name!r}, frames={len(self)}, size={self.shape})"

    @property
    def shape(self) -> tuple[int, int]:
        """``(H, W)`` of the frames."""
        return (self.height, self.width)

    @property
    def stems(self) -> list[str]:
        """Frame stems (the original six-digit ViViD frame numbers)."""
        return [p.stem for p in self.frames]

    @property
    def poses(self) -> np.ndarray:
        """float64 ``[N, 3, 4]`` camera-to-world GT poses (a clear error where there are none:
        check :attr:`has_poses` first)."""
        if self._poses is None:
            raise ValueError(
                f"{self.path / layout.PROC_POSES}: this sequence has no GT poses (a source "
                "without ground truth, extract.format folder or vividpp)"
            )
        return self._poses

    @property
    def has_poses(self) -> bool:
        """Whether the sequence has GT poses (``poses_T.txt``)."""
        return self._poses is not None

    @property
    def has_gt(self) -> bool:
        """Whether the sequence has both GT depth for every frame and GT poses."""
        return self.has_poses and self.has_depth()

    def depth_path(self, i: int) -> Path:
        """GT depth file of frame ``i`` (``Depth_T/<stem>.npy``)."""
        return self.path / layout.PROC_DEPTH_DIR / f"{self.frames[i].stem}.npy"

    def has_depth(self) -> bool:
        """Whether every frame has a GT depth file."""
        return all(self.depth_path(i).is_file() for i in range(len(self)))

    def read_thermal(self, i: int) -> np.ndarray:
        """Raw thermal frame ``i``: uint16 ``[H, W]``."""
        if self._stack is not None:
            return self._stack[i].copy()
        return read_thermal_png(self.frames[i], self.shape)

    def read_depth(self, i: int) -> np.ndarray:
        """GT depth of frame ``i``: float32 ``[H, W]`` metres, 0 = no measurement."""
        return read_depth_npy(self.depth_path(i), self.shape)

    def thermal_stack(self) -> np.ndarray:
        """All thermal frames, uint16 ``[N, H, W]``; read on first call, then kept in memory."""
        if self._stack is None:
            stack = np.empty((len(self), self.height, self.width), dtype=np.uint16)
            for i, frame in enumerate(self.frames):
                stack[i] = read_thermal_png(frame, self.shape)
            stack.flags.writeable = False
            self._stack = stack
        return self._stack


def load_sequence(root: str | Path, name: str) -> ProcessedSequence:
    """Open processed sequence ``name`` under ``root`` (validates frames, poses, K)."""
    return ProcessedSequence(root, name)


def load_split(root: str | Path, split: str, scene: str) -> list[ProcessedSequence]:
    """Open every sequence of ``<root>/<split>_<scene>.txt`` (e.g. ``"test", "indoor_lit"``)."""
    return [load_sequence(root, name) for name in layout.read_split(root, split, scene)]


def is_processed_root(root: str | Path) -> bool:
    """Whether ``root`` looks like a processed root (a ``*/cam_T.txt`` beside ``*/Thermal``)."""
    root = Path(root)
    return any(
        (p.parent / layout.PROC_THERMAL_DIR).is_dir() for p in root.glob(f"*/{layout.PROC_CAM}")
    )


def list_sequences(root: str | Path) -> list[str]:
    """Names of the processed sequences in ``root`` (directories with a ``cam_T.txt``)."""
    return sorted(p.parent.name for p in Path(root).glob(f"*/{layout.PROC_CAM}"))
