"""On-disk layouts: the raw ViViD layout (synthesize writes it, extract reads it) and the
processed layout (the official post-processed ViViD; extract writes it, map/train/eval read it).

Raw ViViD layout (``<raw_root>``)::

    calibration/calib_ther_to_rgb.yaml          K_Thermal: 3x3 intrinsics at the raw resolution
    <seq>/Thermal/data/000001.png                uint16 raw counts (14-bit range), one channel
    <seq>/Warped_Depth/data_THERMAL/000001.npy   float32 [H, W] z-depth (m), 0 = no measurement
    <seq>/poses_thermal.txt                      N x 12, row i = camera-to-world [R|t] of frame i
    <seq>/avg_velocity_thermal.txt               N values, speed of frame i in m/s

Processed layout (``<processed_root>``)::

    <seq>/Thermal/000001.png     uint16 raw counts resized to (extract.height, extract.width)
    <seq>/Depth_T/000001.npy     float32 GT depth at the same size (0 = invalid)
    <seq>/poses_T.txt            K x 12 camera-to-world poses, row i = i-th frame in sorted order
    <seq>/cam_T.txt              3 x 3 intrinsics at the processed size
    train_<scene>.txt val_<scene>.txt test_<scene>.txt   one sequence name per line

Frames of a sequence are always the *sorted* list of its ``Thermal`` files; row ``i`` of a poses
file belongs to the ``i``-th frame of that list.
"""

from __future__ import annotations

import logging
import re
from pathlib import Path

log = logging.getLogger("thermodepth.data")

# --- raw ViViD layout -------------------------------------------------------------------------
RAW_CALIB = Path("calibration") / "calib_ther_to_rgb.yaml"
RAW_CALIB_KEY = "K_Thermal"
RAW_THERMAL_DIR = Path("Thermal") / "data"
RAW_DEPTH_DIR = Path("Warped_Depth") / "data_THERMAL"
RAW_POSES = "poses_thermal.txt"
RAW_VELOCITY = "avg_velocity_thermal.txt"

# --- processed layout -------------------------------------------------------------------------
PROC_THERMAL_DIR = "Thermal"
PROC_DEPTH_DIR = "Depth_T"
PROC_POSES = "poses_T.txt"
PROC_CAM = "cam_T.txt"

# Raw counts are 14-bit; the network input is raw / 2**14 (paper: the input is the raw image).
RAW_BITS = 14
RAW_MAX = 2**RAW_BITS


def frame_name(index: int) -> str:
    """ViViD frame stem: 1-based, six digits (``frame_name(1) == "000001"``)."""
    return f"{index:06d}"


def split_file(root: str | Path, split: str, scene: str) -> Path:
    """``<root>/<split>_<scene>.txt``, e.g. ``train_indoor.txt``."""
    return Path(root) / f"{split}_{scene}.txt"


def read_split(root: str | Path, split: str, scene: str) -> list[str]:
    """Sequence names listed in a split file (blank lines and ``#`` comments ignored)."""
    path = split_file(root, split, scene)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: split file not found (run the extract stage first)")
    names = [ln.strip() for ln in path.read_text().splitlines()]
    return [n for n in names if n and not n.startswith("#")]


_DIGITS = re.compile(r"(\d+)")


def frame_sort_key(path: Path) -> tuple[tuple[int, int | str], ...]:
    """Natural order of frame names: numbers compare as numbers (``2.png`` before ``10.png``),
    so unpadded names keep their time order (a lexical sort puts 10, 11, 12 before 2)."""
    parts = _DIGITS.split(path.name)
    return tuple((1, int(p)) if p.isdigit() else (0, p) for p in parts if p)


def sorted_frames(directory: str | Path, suffix: str) -> list[Path]:
    """Frame files with ``suffix`` (e.g. ``".png"``) in ``directory``, in natural order.

    Only regular files (or links to them) count: a folder, or a link to one, named ``x.png`` is
    not a frame. Entries that are not frames but look meant as one — another case of the
    suffix (``000003.PNG``), a folder named like a frame — are logged as ignored (one warning
    per folder), since a dropped frame shifts every later pose by one.
    """
    directory = Path(directory)
    if not directory.is_dir():
        return []
    frames: list[Path] = []
    ignored: list[str] = []
    for entry in directory.iterdir():
        if entry.name.endswith(suffix) and entry.is_file():
            frames.append(entry)
        elif entry.name.lower().endswith(suffix.lower()):
            ignored.append(entry.name)
    if ignored:
        shown = ", ".join(sorted(ignored)[:3]) + (", ..." if len(ignored) > 3 else "")
        log.warning(
            "%s: %d entries ignored, not %s frame files (%s)",
            directory,
            len(ignored),
            suffix,
            shown,
        )
    return sorted(frames, key=frame_sort_key)
