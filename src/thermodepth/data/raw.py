"""Readers of the raw ViViD layout (see :mod:`thermodepth.data.layout`), with validation.

Frames of a sequence are the ``Thermal/data/*.png`` files in numeric order; row ``i`` of
``poses_thermal.txt`` and value ``i`` of ``avg_velocity_thermal.txt`` belong to the ``i``-th of
them (upstream reads rows ``0..N-1`` for frames ``000001..``). So that this pairing cannot slip,
frame stems must be consecutive integers and both files must have exactly one row per frame
(upstream ignores extra rows; a missing frame would then shift every later pose by one).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from thermodepth.data import layout
from thermodepth.data.files import read_calibration_K, read_poses, read_table


@dataclass(frozen=True)
class RawSequence:
    """One raw ViViD sequence, its per-frame metadata checked against its frame list.

    Attributes:
        name: sequence name, e.g. ``indoor_robust_global``.
        path: ``<raw_root>/<name>``.
        frames: sorted thermal PNG paths, ``N`` of them.
        poses: float64 ``[N, 3, 4]`` camera-to-world ``[R|t]`` of each frame.
        speeds: float64 ``[N]`` average speed of each frame (``avg_velocity_thermal.txt``).
    """

    name: str
    path: Path
    frames: tuple[Path, ...]
    poses: np.ndarray
    speeds: np.ndarray

    def depth_path(self, i: int) -> Path:
        """GT depth file of frame ``i`` (``Warped_Depth/data_THERMAL/<stem>.npy``)."""
        return self.path / layout.RAW_DEPTH_DIR / f"{self.frames[i].stem}.npy"


def is_raw_root(root: str | Path) -> bool:
    """Whether ``root`` looks like a raw ViViD root (calibration file or ``*/Thermal/data``)."""
    root = Path(root)
    return (root / layout.RAW_CALIB).is_file() or any(root.glob(f"*/{layout.RAW_THERMAL_DIR}"))


def list_sequences(root: str | Path) -> list[str]:
    """Names of the raw sequences in ``root`` (directories with a ``Thermal/data`` folder)."""
    root = Path(root)
    return sorted(
        p.parent.parent.name for p in root.glob(f"*/{layout.RAW_THERMAL_DIR}") if p.is_dir()
    )


def read_calibration(root: str | Path) -> np.ndarray:
    """Thermal intrinsics ``K [3, 3]`` (float64, raw resolution) from the root's calibration."""
    return read_calibration_K(Path(root) / layout.RAW_CALIB, layout.RAW_CALIB_KEY)


def check_consecutive(frames: tuple[Path, ...]) -> None:
    """Raw frame stems must be consecutive integers (``000001, 000002, ...``): the poses and
    speeds are matched to frames by position, so a gap would misalign every later frame."""
    try:
        numbers = [int(p.stem) for p in frames]
    except ValueError:
        bad = next(p for p in frames if not p.stem.isdigit())
        raise ValueError(f"{bad}: raw frame names must be numbers (e.g. 000001.png)") from None
    for i in range(1, len(numbers)):
        prev, num = numbers[i - 1], numbers[i]
        if num != prev + 1:
            cause = "a duplicate frame number" if num == prev else f"frame {prev + 1} is missing"
            raise ValueError(
                f"{frames[i]}: frame numbers are not consecutive after {prev} ({cause}); poses "
                "and speeds belong to frames by position"
            )


def load_raw_sequence(root: str | Path, name: str) -> RawSequence:
    """Read and validate the frame list, poses and speeds of raw sequence ``name``.

    Raises:
        ValueError: no frames; frame numbers that are not consecutive; poses with the wrong
            column count or not one row per frame; a velocity file with another length than
            the frame list or with negative/non-finite speeds.
    """
    path = Path(root) / name
    frames = tuple(layout.sorted_frames(path / layout.RAW_THERMAL_DIR, ".png"))
    if not frames:
        raise ValueError(f"{path / layout.RAW_THERMAL_DIR}: no thermal .png frames")
    n = len(frames)
    check_consecutive(frames)
    poses = read_poses(path / layout.RAW_POSES, rows=n)
    vel_path = path / layout.RAW_VELOCITY
    speeds = read_table(vel_path, 1, "velocity")[:, 0]
    if len(speeds) != n:
        raise ValueError(
            f"{vel_path}: {len(speeds)} velocity values for {n} frames (one per frame, in order)"
        )
    if (speeds < 0).any():
        first = int(np.flatnonzero(speeds < 0)[0])
        raise ValueError(f"{vel_path}: value {first + 1}: negative speed {speeds[first]}")
    return RawSequence(name=name, path=path, frames=frames, poses=poses, speeds=speeds)
