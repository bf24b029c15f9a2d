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

from pathlib import Path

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


def sorted_frames(directory: str | Path, suffix: str) -> list[Path]:
    """Sorted files with ``suffix`` (e.g. ``".png"``) in ``directory``."""
    return sorted(Path(directory).glob(f"*{suffix}"))
