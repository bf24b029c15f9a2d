"""Readers of datasets other than raw ViViD for the extract stage (``extract.format``).

Each reader lists the sequences of its root as :class:`SourceSequence` objects — frames in time
order, intrinsics at the frame size, GT poses and depth files where the dataset has them, the
scene type and split each sequence goes to — validated here, in the main process, from the
small files (names, calibration, odometry, split lists). The frames and depth maps themselves
are read and validated by the extract workers (:func:`thermodepth.data.extract.process_source`).

Formats (layouts and the source of every fact: docs/datasets.md):

* ``ms2`` — MS² (Shin et al., CVPR 2023), as its devkit reads it::

      <root>/sync_data/<seq>/thr/img_left/<stem>.png       16-bit raw thermal (left camera)
      <root>/sync_data/<seq>/calib.npy                     pickled dict, K_thrL [3, 3]
      <root>/proj_depth/<seq>/thr/depth_filtered/<stem>.png uint16, metres x 256, 0 = none
      <root>/odom/<seq>/thr/<stem>.txt                     4 x 4 pose of the frame
      <root>/{train,val,test_day,test_night,test_rainy}_list.txt  one sequence per line

* ``vividpp`` — ViViD++ (Lee et al., RA-L 2022), its rosbags extracted with the dataset's own
  ``process_img.py`` into a tree that mirrors the bag tree (no GT depth, no GT poses)::

      <root>/<system>/<seq>/ther/<timestamp>.png           system: handheld_indoor, ...
      <root>/calibration/{handheld,driving}_results/*camchain*.yaml   Kalibr camera chain

* ``folder`` — any camera (no GT)::

      <root>/intrinsics.yaml                               K: 3x3, height: H, width: W
      <root>/<scene>_<anything>/<number>.png               16-bit, consecutive numbers

Sequences without GT train self-supervised; validation and evaluation skip them, saying so.
"""

from __future__ import annotations

import itertools
import re
from collections.abc import Callable
from dataclasses import dataclass
from decimal import Decimal, InvalidOperation
from pathlib import Path
from typing import Literal

import numpy as np

from thermodepth.config import ParamsError, load_yaml_text
from thermodepth.data import layout
from thermodepth.data.files import (
    check_intrinsics,
    check_poses,
    read_npy_dict,
)
from thermodepth.data.raw import check_consecutive
from thermodepth.vivid import SCENES

FORMATS: tuple[str, ...] = ("vivid", "vividpp", "ms2", "folder")
"""Values of ``extract.format``; ``vivid`` is :mod:`thermodepth.data.raw` (the default)."""

Split = Literal["train", "val", "test"]

# A processed sequence name is a folder name and a line of a split file.
_PLAIN_NAME = re.compile(r"^(?!\.)[A-Za-z0-9_.-]+$")  # MS2 names start with "_"
# A calibration, split list or intrinsics file is a few KB; anything past this is not one.
_MAX_SMALL_FILE_BYTES = 100_000


@dataclass(frozen=True)
class SourceSequence:
    """One sequence of a non-ViViD source, validated except for the frame and depth contents.

    Attributes:
        name: output (processed) sequence name.
        scene: scene type it trains/evaluates with (``indoor`` or ``outdoor``).
        split: ``train``, ``val`` or ``test``.
        groups: test groups it belongs to (split-file stems without ``test_``, e.g.
            ``outdoor_night``).
        frames: thermal PNGs in time order (``N``).
        stems: output frame stems (``N``): the source stem when it is a frame number, else the
            six-digit position in time order.
        K: float64 ``[3, 3]`` intrinsics at the frames' size; ``K_source`` names its file.
        size: ``(H, W)`` the intrinsics belong to, when the source states it (``None``: taken
            from the frames, as for ViViD).
        poses: float64 ``[N, 3, 4]`` camera-to-world, or ``None`` (no GT poses).
        depth: GT depth file per frame, or ``None`` (no GT depth).
        depth_scale: stored value per metre of the depth PNGs.
        motion: ``[N]`` per-frame motion for :func:`~thermodepth.data.extract.select_frames`
            (the translation since the previous frame, metres, from the GT poses), or ``None``:
            every frame is kept.
    """

    name: str
    scene: str
    split: Split
    groups: tuple[str, ...]
    frames: tuple[Path, ...]
    stems: tuple[str, ...]
    K: np.ndarray
    K_source: str
    size: tuple[int, int] | None
    poses: np.ndarray | None
    depth: tuple[Path, ...] | None
    depth_scale: float
    motion: np.ndarray | None


def _without_gt(
    name: str,
    scene: str,
    split: Split,
    frames: tuple[Path, ...],
    stems: tuple[str, ...],
    K: np.ndarray,
    K_source: str,
    size: tuple[int, int],
) -> SourceSequence:
    """A sequence with frames and intrinsics only: no GT depth or poses, every frame kept."""
    return SourceSequence(
        name=name,
        scene=scene,
        split=split,
        groups=(),
        frames=frames,
        stems=stems,
        K=K,
        K_source=K_source,
        size=size,
        poses=None,
        depth=None,
        depth_scale=1.0,
        motion=None,
    )


def _check_name(name: str, where: Path) -> str:
    if not _PLAIN_NAME.match(name):
        raise ValueError(f"{where}: sequence name {name!r} is not a plain folder name")
    return name


def _read_small_text(path: Path, what: str) -> str:
    try:
        if path.is_file() and path.stat().st_size > _MAX_SMALL_FILE_BYTES:
            raise ValueError(f"{path}: {path.stat().st_size} bytes, too large for a {what}")
        return path.read_text()
    except FileNotFoundError:
        raise ValueError(f"{path}: {what} not found") from None
    except (OSError, UnicodeDecodeError) as err:
        cause = err.strerror if isinstance(err, OSError) else "not UTF-8 text"
        raise ValueError(f"{path}: cannot read {what} ({cause})") from None


def _load_yaml(path: Path, what: str) -> object:
    text = _read_small_text(path, what)
    try:
        return load_yaml_text(text, str(path))
    except ParamsError as err:
        raise ValueError(str(err)) from None


def _png_frames(directory: Path) -> tuple[Path, ...]:
    frames = tuple(layout.sorted_frames(directory, ".png"))
    if not frames:
        raise ValueError(f"{directory}: no thermal .png frames")
    return frames


def motion_from_poses(poses: np.ndarray) -> np.ndarray:
    """Per-frame motion ``[N]`` (metres): the camera translation since the previous frame; the
    first frame gets the second's step, so a recording is not cut at its start.

    >>> p = np.zeros((3, 3, 4)); p[:, :, :3] = np.eye(3); p[:, 0, 3] = [0.0, 0.5, 1.5]
    >>> motion_from_poses(p).tolist()
    [0.5, 0.5, 1.0]
    """
    steps = np.linalg.norm(np.diff(poses[:, :, 3], axis=0), axis=1)
    return np.concatenate([steps[:1], steps]) if len(steps) else np.zeros(len(poses))


# --- MS2 ---------------------------------------------------------------------------------------
MS2_LISTS: dict[str, tuple[Split, str | None]] = {
    # list file -> (split, test group); the night test set is Table I's outdoor night group
    "train_list.txt": ("train", None),
    "val_list.txt": ("val", None),
    "test_day_list.txt": ("test", "outdoor_day"),
    "test_night_list.txt": ("test", "outdoor_night"),
    "test_rainy_list.txt": ("test", "outdoor_rain"),
}
MS2_REQUIRED_LISTS = ("train_list.txt", "val_list.txt")
MS2_SCENE = "outdoor"  # MS2 is an outdoor driving dataset (its README's title)
MS2_K_KEY = "K_thrL"
MS2_DEPTH_SCALE = 256.0  # the devkit divides depth_filtered PNGs by 256.0


def _ms2_sequence(root: Path, name: str, split: Split, groups: tuple[str, ...]) -> SourceSequence:
    thermal = root / "sync_data" / name / "thr" / "img_left"
    frames = _png_frames(thermal)
    check_consecutive(frames)
    calib = root / "sync_data" / name / "calib.npy"
    entries = read_npy_dict(calib)
    if MS2_K_KEY not in entries:
        raise ValueError(f"{calib}: no '{MS2_K_KEY}' entry (the left thermal intrinsics)")
    raw_K = entries[MS2_K_KEY]
    if raw_K.size != 9:
        raise ValueError(f"{calib}: '{MS2_K_KEY}' has {raw_K.size} values, expected 9 (3x3)")
    K = check_intrinsics(raw_K.reshape(3, 3), f"{calib}: {MS2_K_KEY}")
    depth_dir = root / "proj_depth" / name / "thr" / "depth_filtered"
    depth = tuple(depth_dir / f.name for f in frames)
    missing = next((d for d in depth if not d.is_file()), None)
    if missing is not None:
        raise ValueError(f"{missing}: depth file not found (one per thermal frame of {thermal})")
    odom_dir = root / "odom" / name / "thr"
    poses = np.empty((len(frames), 3, 4))
    for i, frame in enumerate(frames):
        path = odom_dir / f"{frame.stem}.txt"
        pose = _read_pose_4x4(path)
        if not np.allclose(pose[3], [0.0, 0.0, 0.0, 1.0], atol=1e-6):
            raise ValueError(f"{path}: last row {pose[3].tolist()} is not [0, 0, 0, 1]")
        poses[i] = check_poses(pose[None, :3], str(path))[0]
    return SourceSequence(
        name=name,
        scene=MS2_SCENE,
        split=split,
        groups=groups,
        frames=frames,
        stems=tuple(f.stem for f in frames),
        K=K,
        K_source=str(calib),
        size=None,
        poses=poses,
        depth=depth,
        depth_scale=MS2_DEPTH_SCALE,
        motion=motion_from_poses(poses),
    )


def _read_pose_4x4(path: Path) -> np.ndarray:
    """The 16 numbers of an MS² odometry file (the devkit: ``genfromtxt(...).reshape(4, 4)``,
    so any line layout) → float64 ``[4, 4]``."""
    tokens = _read_small_text(path, "odometry file").replace(",", " ").split()
    try:
        values = np.asarray([float(t) for t in tokens])
    except ValueError:
        raise ValueError(f"{path}: non-numeric odometry entry") from None
    if values.size != 16:
        raise ValueError(f"{path}: {values.size} odometry values, expected 16 (a 4x4 pose)")
    if not np.isfinite(values).all():
        raise ValueError(f"{path}: odometry has NaN or inf values")
    return values.reshape(4, 4)


def read_ms2(root: Path, warn: Callable[[str], None]) -> list[SourceSequence]:
    """The MS² sequences named by the root's split lists (train and val lists required)."""
    present = sorted(p.name for p in (root / "sync_data").glob("*") if p.is_dir())
    if not present:
        raise ValueError(f"{root / 'sync_data'}: no MS2 sequences (sync_data/<seq>/ folders)")
    assigned: dict[str, tuple[Split, list[str]]] = {}
    for list_name, (split, group) in MS2_LISTS.items():
        path = root / list_name
        if not path.is_file():
            if list_name in MS2_REQUIRED_LISTS:
                raise ValueError(f"{path}: MS2 split list not found")
            warn(f"{path}: not found, no {group} test group")
            continue
        for name in _read_small_text(path, "MS2 split list").split():
            _check_name(name, path)
            if name not in present:
                raise ValueError(f"{path}: sequence {name!r} is not in {root / 'sync_data'}")
            if name in assigned and assigned[name][0] != split:
                other = assigned[name][0]
                raise ValueError(f"{path}: sequence {name!r} is also in the {other} list")
            entry = assigned.setdefault(name, (split, []))
            if group is not None:
                entry[1].append(group)
    for name in present:
        if name not in assigned:
            warn(f"{root / 'sync_data' / name}: in no MS2 split list, ignored")
    return [
        _ms2_sequence(root, name, split, tuple(groups))
        for name, (split, groups) in sorted(assigned.items())
    ]


# --- ViViD++ -----------------------------------------------------------------------------------
# The bag folders of the dataset's "Dataset structure" and the scene type they train with.
VIVIDPP_SYSTEMS: dict[str, tuple[str, str]] = {
    # system folder -> (scene type, calibration results folder)
    "handheld_indoor": ("indoor", "handheld_results"),
    "handheld_outdoor": ("outdoor", "handheld_results"),
    "driving_full": ("outdoor", "driving_results"),
    "driving_vision": ("outdoor", "driving_results"),
}
VIVIDPP_THERMAL_DIR = "ther"  # process_img.py saves thermal images into a folder "ther"
_GAP_FACTOR = 1.5  # a frame interval this many times the median one means dropped frames


def _timestamp(frame: Path) -> Decimal:
    try:
        value = Decimal(frame.stem)
    except InvalidOperation:
        value = Decimal("NaN")
    if not value.is_finite():
        raise ValueError(f"{frame}: ViViD++ frame names must be timestamps (e.g. 1628152436.5.png)")
    return value


def _by_timestamp(directory: Path, warn: Callable[[str], None]) -> tuple[Path, ...]:
    """Frames sorted by the timestamp in their names (a natural sort misorders decimals of
    unequal length, e.g. ``7.5`` after ``7.25``); duplicates are an error, gaps a warning."""
    frames = _png_frames(directory)
    stamped = sorted(((_timestamp(f), f) for f in frames), key=lambda tf: tf[0])
    times = [t for t, _ in stamped]
    for (t0, _), (t1, f1) in itertools.pairwise(stamped):
        if t1 == t0:
            raise ValueError(f"{f1}: duplicate timestamp {t1} in {directory}")
    if len(times) > 2:
        dt = np.diff(np.asarray([float(t - times[0]) for t in times]))
        median = float(np.median(dt))
        gaps = int((dt > _GAP_FACTOR * median).sum())
        if gaps:
            warn(
                f"{directory}: {gaps} frame intervals over {_GAP_FACTOR}x the median one "
                "(dropped frames?)"
            )
    return tuple(f for _, f in stamped)


def read_kalibr_thermal(path: Path) -> tuple[np.ndarray, tuple[int, int]]:
    """``(K [3, 3], (H, W))`` of the thermal camera of a Kalibr camera-chain YAML.

    Kalibr writes one ``camN`` entry per camera with ``camera_model``, ``intrinsics: [fu, fv,
    pu, pv]``, ``resolution: [width, height]`` and ``rostopic``; the thermal camera is the one
    entry whose topic names it (``ther``/``thermal``). It must be a pinhole camera: the images
    of ``process_img.py`` are undistorted with that pinhole.
    """
    data = _load_yaml(path, "Kalibr camera chain")
    if not isinstance(data, dict):
        raise ValueError(f"{path}: not a Kalibr camera chain (no camN entries)")
    cams = {k: v for k, v in data.items() if isinstance(v, dict) and "rostopic" in v}
    thermal = [k for k, v in cams.items() if "ther" in str(v["rostopic"]).lower()]
    if len(thermal) != 1:
        topics = ", ".join(f"{k}: {v['rostopic']}" for k, v in cams.items()) or "none"
        raise ValueError(
            f"{path}: expected exactly one camera whose rostopic names the thermal camera, "
            f"found {len(thermal)} (topics: {topics})"
        )
    cam = cams[thermal[0]]
    where = f"{path}: {thermal[0]}"
    if cam.get("camera_model") != "pinhole":
        raise ValueError(f"{where}: camera_model {cam.get('camera_model')!r}, expected 'pinhole'")
    try:
        fu, fv, pu, pv = (float(x) for x in cam["intrinsics"])
        width, height = (int(x) for x in cam["resolution"])
    except (KeyError, TypeError, ValueError):
        raise ValueError(
            f"{where}: needs intrinsics [fu, fv, pu, pv] and resolution [width, height]"
        ) from None
    K = np.array([[fu, 0.0, pu], [0.0, fv, pv], [0.0, 0.0, 1.0]])
    return check_intrinsics(K, where), (height, width)


def _vividpp_calibration(root: Path, results: str) -> Path:
    folder = root / "calibration" / results
    found = sorted(folder.glob("*camchain*.yaml"))
    if len(found) != 1:
        raise ValueError(
            f"{folder}: expected one Kalibr *camchain*.yaml (the dataset's calibration "
            f"results), found {len(found)}"
        )
    return found[0]


def read_vividpp(root: Path, warn: Callable[[str], None]) -> list[SourceSequence]:
    """ViViD++ sequences extracted by ``process_img.py`` (``<system>/<seq>/ther/*.png``).

    Every sequence trains (the dataset publishes no train/test split for thermal depth, and
    has no GT depth maps or per-frame thermal poses to validate or test with).
    """
    out: list[SourceSequence] = []
    calibrations: dict[str, tuple[Path, np.ndarray, tuple[int, int]]] = {}
    for system, (scene, results) in VIVIDPP_SYSTEMS.items():
        for seq_dir in sorted(p.parent for p in (root / system).glob(f"*/{VIVIDPP_THERMAL_DIR}")):
            if results not in calibrations:
                path = _vividpp_calibration(root, results)
                calibrations[results] = (path, *read_kalibr_thermal(path))
            calib, K, size = calibrations[results]
            frames = _by_timestamp(seq_dir / VIVIDPP_THERMAL_DIR, warn)
            name = _check_name(f"{system}_{seq_dir.name}", seq_dir)
            stems = tuple(layout.frame_name(i + 1) for i in range(len(frames)))
            out.append(_without_gt(name, scene, "train", frames, stems, K, str(calib), size))
    if not out:
        raise ValueError(
            f"{root}: no ViViD++ sequences (expected <system>/<seq>/{VIVIDPP_THERMAL_DIR}/*.png "
            f"with system one of {', '.join(VIVIDPP_SYSTEMS)})"
        )
    return out


# --- folder ------------------------------------------------------------------------------------
FOLDER_INTRINSICS = "intrinsics.yaml"


def read_folder_intrinsics(path: Path) -> tuple[np.ndarray, tuple[int, int]]:
    """``(K [3, 3], (H, W))`` from a folder source's ``intrinsics.yaml``::

    K: [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]   # pixels, at the size below
    height: 512
    width: 640
    """
    data = _load_yaml(path, "intrinsics file")
    if not isinstance(data, dict) or not {"K", "height", "width"} <= set(data):
        raise ValueError(f"{path}: needs keys K (3x3), height and width (the size K belongs to)")
    extra = sorted(set(data) - {"K", "height", "width"})
    if extra:
        raise ValueError(f"{path}: unknown key {extra[0]!r} (keys: K, height, width)")
    try:
        K = np.asarray(data["K"], dtype=np.float64)
        height, width = int(data["height"]), int(data["width"])
    except (TypeError, ValueError):
        raise ValueError(f"{path}: K must be 3 rows of 3 numbers, height/width integers") from None
    if height <= 0 or width <= 0 or (height, width) != (data["height"], data["width"]):
        raise ValueError(f"{path}: height and width must be positive integers")
    return check_intrinsics(K, f"{path}: K"), (height, width)


def read_folder(root: Path, warn: Callable[[str], None]) -> list[SourceSequence]:
    """Every ``<root>/<scene>_*/`` folder of numbered 16-bit PNGs, without GT.

    The scene type is the name's prefix (``indoor_...``, ``outdoor_...``, as ViViD names its
    sequences); ``<scene>_val<k>`` folders validate (the synthetic source's convention), the
    others train.
    """
    K, size = read_folder_intrinsics(root / FOLDER_INTRINSICS)
    out: list[SourceSequence] = []
    for seq_dir in sorted(p for p in root.iterdir() if p.is_dir()):
        name = _check_name(seq_dir.name, seq_dir)
        scene = next((s for s in SCENES if name.startswith(f"{s}_")), None)
        if scene is None:
            raise ValueError(
                f"{seq_dir}: a folder sequence name starts with its scene type "
                f"({' or '.join(f'{s}_' for s in SCENES)}), e.g. outdoor_{name}"
            )
        frames = _png_frames(seq_dir)
        check_consecutive(frames)
        split: Split = "val" if re.fullmatch(rf"{scene}_val\d+", name) else "train"
        stems = tuple(f.stem for f in frames)
        source = str(root / FOLDER_INTRINSICS)
        out.append(_without_gt(name, scene, split, frames, stems, K, source, size))
    if not out:
        raise ValueError(f"{root}: no sequence folders (expected <root>/<scene>_<name>/*.png)")
    return out


READERS: dict[str, Callable[[Path, Callable[[str], None]], list[SourceSequence]]] = {
    "ms2": read_ms2,
    "vividpp": read_vividpp,
    "folder": read_folder,
}
