"""Validated readers of the dataset's files (shared by the raw and the processed readers).

Every reader raises ``ValueError`` with one line naming the file and the cause, so that a stage
wrapped in :func:`thermodepth.stage.run_stage` exits with that line and nothing else.
"""

from __future__ import annotations

import pickle
import struct
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from thermodepth.config import ParamsError, load_yaml_text

# Every PNG ends with an empty IEND chunk (length 0, type "IEND", CRC); a file cut short anywhere
# loses it, even where the decoder would still return a partial image.
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_PNG_IEND = b"\x00\x00\x00\x00IEND\xaeB`\x82"
# The largest thermal frame decoded: 4096 x 4096 (32 MiB as uint16; ViViD's camera is 640x512).
# A PNG header can claim 40000 x 40000 in a 780 KB file (a decompression bomb): the size is read
# from the IHDR chunk and refused before anything is decoded.
MAX_FRAME_SIDE = 4096
MAX_FRAME_PIXELS = MAX_FRAME_SIDE * MAX_FRAME_SIDE


def png_size(path: str | Path, head: bytes | None = None) -> tuple[int, int]:
    """``(H, W)`` from a PNG's IHDR chunk (the first 24 bytes), without decoding anything.

    Raises:
        ValueError: not a PNG, or a size beyond :data:`MAX_FRAME_SIDE` / :data:`MAX_FRAME_PIXELS`.
    """
    path = Path(path)
    if head is None:
        try:
            with path.open("rb") as fh:
                head = fh.read(24)
        except OSError as err:
            raise ValueError(f"{path}: cannot read thermal frame ({err.strerror})") from None
    if not head.startswith(_PNG_SIGNATURE):
        raise ValueError(f"{path}: not a PNG file (corrupt thermal frame)")
    if len(head) < 24 or head[12:16] != b"IHDR":
        raise ValueError(f"{path}: corrupt PNG (no IHDR header)")
    width, height = struct.unpack(">II", head[16:24])
    if width == 0 or height == 0:
        raise ValueError(f"{path}: PNG header claims a {height}x{width} image")
    if max(width, height) > MAX_FRAME_SIDE or width * height > MAX_FRAME_PIXELS:
        raise ValueError(
            f"{path}: PNG header claims {height}x{width} pixels, more than the "
            f"{MAX_FRAME_SIDE}x{MAX_FRAME_SIDE} a thermal frame may have; not decoded"
        )
    return height, width


def _decode_png(path: Path, what: str) -> np.ndarray:
    """Bytes of a PNG checked (signature, size header, IEND) and decoded unchanged, any dtype."""
    try:
        data = path.read_bytes()
    except OSError as err:
        raise ValueError(f"{path}: cannot read {what} ({err.strerror})") from None
    if not data.startswith(_PNG_SIGNATURE):
        raise ValueError(f"{path}: not a PNG file (corrupt {what})")
    png_size(path, data[:24])  # refuse a decompression bomb before decoding
    if not data.endswith(_PNG_IEND):
        raise ValueError(f"{path}: truncated PNG (no IEND chunk at the end)")
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise ValueError(f"{path}: corrupt PNG (decoder failed)")
    return image


def _one_channel(image: np.ndarray, path: Path, need: str) -> np.ndarray:
    """A decoded ``[H, W]`` or ``[H, W, 1]`` frame as ``[H, W]``; more channels: ValueError
    naming ``path``, the channel count and dtype, then ``need`` (what the reader wants)."""
    if image.ndim == 3 and image.shape[2] > 1:
        raise ValueError(f"{path}: {image.shape[2]}-channel {image.dtype} image; {need}")
    return image[:, :, 0] if image.ndim == 3 else image


def read_thermal_png(path: str | Path, shape: tuple[int, int] | None = None) -> np.ndarray:
    """Read a raw thermal frame: a one-channel 16-bit PNG → uint16 ``[H, W]``.

    Args:
        path: the PNG file.
        shape: expected ``(H, W)``; ``None`` accepts any size.

    Raises:
        ValueError: unreadable, truncated or corrupt file; 8-bit or multi-channel image (a
            normalized/colour-mapped frame: the method needs the raw 16-bit counts); wrong shape.
    """
    path = Path(path)
    image = _one_channel(
        _decode_png(path, "thermal frame"),
        path,
        "this looks like a normalized or colour-mapped frame, but the method needs raw "
        "one-channel 16-bit thermal counts",
    )
    if image.dtype != np.uint16:
        raise ValueError(
            f"{path}: {image.dtype} image ({8 * image.dtype.itemsize}-bit); this looks like a "
            "normalized frame, but the method needs raw 16-bit thermal counts"
        )
    if shape is not None and image.shape != tuple(shape):
        raise ValueError(f"{path}: thermal frame has shape {image.shape}, expected {tuple(shape)}")
    return image


def read_thermal_tiff(path: str | Path) -> np.ndarray:
    """Read a thermal frame from a one-channel TIFF: uint16 raw values or float temperatures.

    Returns ``[H, W]`` uint16, float32 or float64, as stored (``infer --input-units`` says what
    the values are). OpenCV's own decoder limit on the pixel count applies (no header check
    here, unlike :func:`png_size`).

    Raises:
        ValueError: unreadable or corrupt file; 8-bit, multi-channel or other sample types.
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as err:
        raise ValueError(f"{path}: cannot read thermal frame ({err.strerror})") from None
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise ValueError(f"{path}: not a readable TIFF (corrupt thermal frame)")
    image = _one_channel(image, path, "the method needs one-channel raw values or temperatures")
    if image.dtype not in (np.uint16, np.float32, np.float64):
        raise ValueError(
            f"{path}: {image.dtype} TIFF; expected raw 16-bit values or float temperatures "
            "(an 8-bit image is a normalized frame)"
        )
    if image.size > MAX_FRAME_PIXELS:
        raise ValueError(f"{path}: {image.shape} pixels, more than a thermal frame may have")
    return image


def read_depth_png(
    path: str | Path, scale: float, shape: tuple[int, int] | None = None
) -> np.ndarray:
    """Read a GT depth map stored as a one-channel 16-bit PNG of ``metres * scale`` (0 = no
    measurement; the KITTI convention, which MS2's ``depth_filtered`` follows with scale 256)
    → float32 ``[H, W]`` metres.

    Raises:
        ValueError: missing, truncated or corrupt file; not one-channel 16-bit; wrong shape.
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: depth file not found")
    image = _decode_png(path, "depth map")
    if image.ndim != 2 or image.dtype != np.uint16:
        channels = 1 if image.ndim == 2 else image.shape[2]
        raise ValueError(
            f"{path}: {channels}-channel {image.dtype} depth image; expected one-channel 16-bit "
            f"(metres x {scale:g})"
        )
    if shape is not None and image.shape != tuple(shape):
        raise ValueError(f"{path}: depth has shape {image.shape}, expected {tuple(shape)}")
    return (image.astype(np.float64) / scale).astype(np.float32)


def read_depth_npy(path: str | Path, shape: tuple[int, int] | None = None) -> np.ndarray:
    """Read a GT depth map: ``.npy`` of z-depth in metres → float32 ``[H, W]`` (0 = invalid).

    Raises:
        ValueError: missing/unreadable file, not a 2-D float array, wrong shape, NaN/inf or
            negative values.
    """
    path = Path(path)
    try:
        depth = np.load(path, allow_pickle=False)
    except FileNotFoundError:
        raise ValueError(f"{path}: depth file not found") from None
    except (OSError, ValueError, EOFError) as err:
        raise ValueError(f"{path}: cannot read depth .npy ({err})") from None
    if not isinstance(depth, np.ndarray) or not np.issubdtype(depth.dtype, np.floating):
        raise ValueError(f"{path}: depth must be a float array, got dtype {depth.dtype}")
    if depth.ndim == 3 and depth.shape[-1] == 1:
        depth = depth[..., 0]
    if depth.ndim != 2:
        raise ValueError(f"{path}: depth must be [H, W], got shape {depth.shape}")
    if shape is not None and depth.shape != tuple(shape):
        raise ValueError(f"{path}: depth has shape {depth.shape}, expected {tuple(shape)}")
    finite = np.isfinite(depth)
    if not finite.all():
        n_nan = int(np.isnan(depth).sum())
        n_inf = int((~finite).sum()) - n_nan
        raise ValueError(f"{path}: depth has {n_nan} NaN and {n_inf} inf values")
    if (depth < 0).any():
        raise ValueError(
            f"{path}: depth has {int((depth < 0).sum())} negative values (0 marks no measurement)"
        )
    return depth.astype(np.float32, copy=False)


def read_table(path: str | Path, columns: int, what: str) -> np.ndarray:
    """Read a whitespace-separated numeric text table → float64 ``[N, columns]``.

    A one-column table may be a single line of N values or N lines of one value.

    Raises:
        ValueError: missing file, non-numeric entry, ragged rows, wrong column count, NaN/inf.
    """
    path = Path(path)
    try:
        lines = path.read_text().splitlines()
    except FileNotFoundError:
        raise ValueError(f"{path}: {what} file not found") from None
    except (OSError, UnicodeDecodeError) as err:
        raise ValueError(f"{path}: cannot read {what} file ({err})") from None
    rows: list[list[float]] = []
    for lineno, line in enumerate(lines, start=1):
        fields = line.replace(",", " ").split()
        if not fields:
            continue
        try:
            rows.append([float(x) for x in fields])
        except ValueError:
            raise ValueError(f"{path}: line {lineno}: non-numeric {what} entry") from None
    if columns == 1 and len(rows) == 1:
        rows = [[v] for v in rows[0]]
    for lineno, row in enumerate(rows, start=1):
        if len(row) != columns:
            raise ValueError(
                f"{path}: {what} row {lineno} has {len(row)} columns, expected {columns}"
            )
    table = np.asarray(rows, dtype=np.float64).reshape(len(rows), columns)
    if not np.isfinite(table).all():
        raise ValueError(f"{path}: {what} file has NaN or inf values")
    return table


def read_poses(path: str | Path, rows: int) -> np.ndarray:
    """Read camera-to-world poses (rows of 12 = a flattened 3×4 ``[R|t]``) → float64 ``[N, 3, 4]``.

    Args:
        path: the poses text file.
        rows: the number of frames; the file must have exactly one row per frame (row ``i`` =
            ``i``-th frame): an extra or a missing row means poses and frames are misaligned.

    Raises:
        ValueError: wrong column count, a row count other than ``rows``, or a rotation block that
            is not a proper rotation (columns in the wrong order, a 4×4 file flattened, a
            reflection with det = -1, ...).
    """
    table = read_table(path, 12, "poses")
    if len(table) != rows:
        raise ValueError(
            f"{path}: {len(table)} pose rows for {rows} frames (one row per frame, in order)"
        )
    return check_poses(table.reshape(-1, 3, 4), str(path))


def check_poses(poses: np.ndarray, source: str) -> np.ndarray:
    """Validate camera-to-world poses ``[N, 3, 4]``: each 3×3 block a proper rotation.

    ``source`` names the file in the error (``row k`` counts poses from 1).
    """
    path = source
    rot = poses[:, :, :3]
    # 1e-3: poses are stored with ~7 significant digits; a wrong layout is off by O(1).
    err = np.abs(np.swapaxes(rot, 1, 2) @ rot - np.eye(3)).max(axis=(1, 2))
    bad = np.flatnonzero(err > 1e-3)
    if bad.size:
        raise ValueError(
            f"{path}: row {bad[0] + 1}: the 3x3 block is not a rotation (|R^T R - I| = "
            f"{err[bad[0]]:.3g}); expected rows of a flattened camera-to-world [R|t]"
        )
    det = np.linalg.det(rot)
    flipped = np.flatnonzero(det < 0)
    if flipped.size:  # R^T R = I holds for reflections too
        raise ValueError(
            f"{path}: row {flipped[0] + 1}: the 3x3 block is a reflection (det = "
            f"{det[flipped[0]]:.3g}), not a rotation; expected a right-handed camera-to-world [R|t]"
        )
    return poses


# Plausible pinhole cameras for a frame of W x H pixels: the principal point inside the image
# (a margin of half the frame for crops), focal lengths between 1/100 and 100 frame sizes
# (fields of view from ~179 deg to ~0.6 deg). Outside that, K is a unit or a layout error.
_PP_MARGIN = 0.5
_FOCAL_RANGE = (1e-2, 1e2)


def check_intrinsics_for_size(K: np.ndarray, shape: tuple[int, int], source: str) -> np.ndarray:
    """Validate ``K [3, 3]`` against the frame size ``(H, W)`` it belongs to → float64 ``K``.

    Raises:
        ValueError: the principal point far outside the image, or a focal length outside
            1/100 .. 100 times the frame size (e.g. 1e-300, or a K of another resolution).
    """
    K = check_intrinsics(K, source)
    h, w = shape
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    if not (-_PP_MARGIN * w <= cx <= (1 + _PP_MARGIN) * w) or not (
        -_PP_MARGIN * h <= cy <= (1 + _PP_MARGIN) * h
    ):
        raise ValueError(
            f"{source}: principal point ({cx:.6g}, {cy:.6g}) lies far outside the {w}x{h} frame"
        )
    size = max(h, w)
    lo, hi = _FOCAL_RANGE
    if not (lo * size <= fx <= hi * size and lo * size <= fy <= hi * size):
        raise ValueError(
            f"{source}: focal lengths ({fx:.6g}, {fy:.6g}) px are implausible for a {w}x{h} frame "
            f"(expected {lo * size:.3g} .. {hi * size:.3g})"
        )
    return K


def check_intrinsics(K: np.ndarray, source: str) -> np.ndarray:
    """Validate a pinhole matrix ``K [3, 3]`` (fx, fy > 0, last row ``[0, 0, 1]``) → float64."""
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"{source}: intrinsics must be 3x3, got shape {K.shape}")
    if not np.isfinite(K).all():
        raise ValueError(f"{source}: intrinsics have NaN or inf values")
    if not np.allclose(K[2], [0.0, 0.0, 1.0]) or K[1, 0] != 0 or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ValueError(
            f"{source}: not a pinhole intrinsics matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]] "
            f"with fx, fy > 0: {K.tolist()}"
        )
    return K


def read_intrinsics_txt(path: str | Path) -> np.ndarray:
    """Read a 3×3 intrinsics text file (processed ``cam_T.txt``) → float64 ``[3, 3]``."""
    table = read_table(path, 3, "intrinsics")
    if table.shape != (3, 3):
        raise ValueError(f"{path}: intrinsics must have 3 rows of 3 values, got {len(table)} rows")
    return check_intrinsics(table, str(path))


def read_calibration_K(path: str | Path, key: str) -> np.ndarray:
    """Read the 3×3 intrinsics ``key`` from a ViViD calibration file → float64 ``[3, 3]``.

    Accepted forms of the entry: a YAML list of 9 numbers or of 3 rows of 3, a string of 9
    whitespace-separated numbers, or an OpenCV matrix (``rows``, ``cols``, ``data``). Files that
    are not plain YAML (ViViD's ``key: v1 v2 ...`` lines, OpenCV's ``%YAML:1.0`` header) are
    read line by line, the way the upstream loader (pykitti's ``read_calib_file``) reads them.
    """
    path = Path(path)
    try:
        if path.is_file() and path.stat().st_size > _MAX_CALIBRATION_BYTES:
            raise ValueError(f"{path}: {path.stat().st_size} bytes, too large for a calibration")
        text = path.read_text()
    except FileNotFoundError:
        raise ValueError(f"{path}: calibration file not found") from None
    except (OSError, UnicodeDecodeError) as err:
        cause = err.strerror if isinstance(err, OSError) else "not UTF-8 text"
        raise ValueError(f"{path}: cannot read calibration file ({cause})") from None
    data = _parse_calibration(text, str(path))
    if key not in data:
        raise ValueError(f"{path}: malformed calibration: no '{key}' entry")
    value = data[key]
    if isinstance(value, dict) and "data" in value:  # OpenCV FileStorage matrix
        value = value["data"]
    if isinstance(value, str):
        value = value.replace(",", " ").replace("[", " ").replace("]", " ").split()
    try:
        flat = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise ValueError(f"{path}: malformed calibration: '{key}' is not numeric") from None
    if flat.size != 9:
        raise ValueError(
            f"{path}: malformed calibration: '{key}' has {flat.size} values, expected 9 (3x3)"
        )
    try:
        return check_intrinsics(flat.reshape(3, 3), f"{path}: malformed calibration: '{key}'")
    except ValueError as err:
        raise ValueError(str(err)) from None


# ViViD's calibration is ~1 KB; anything past this is not a calibration file.
_MAX_CALIBRATION_BYTES = 100_000


def _parse_calibration(text: str, source: str) -> dict[str, object]:
    """Calibration text → mapping: plain YAML, then OpenCV YAML, then ``key: value`` lines.

    YAML is read with the project's bounded loader (no alias bombs, no duplicate keys)."""
    # OpenCV FileStorage: a "%YAML:1.0" directive and "!!opencv-matrix" tags PyYAML rejects.
    opencv = "\n".join(ln for ln in text.splitlines() if not ln.startswith("%"))
    opencv = opencv.replace("!!opencv-matrix", "")
    for candidate in (text, opencv):
        try:
            data = load_yaml_text(candidate, source)
        except ParamsError as err:
            if "alias" in str(err) or "duplicate key" in str(err):
                raise ValueError(str(err)) from None
            continue
        if isinstance(data, dict):
            return data
    out: dict[str, object] = {}
    for line in text.splitlines():
        if ":" in line:
            key, value = line.split(":", 1)
            out[key.strip()] = value.strip()
    return out


# MS2's calib.npy is a pickled dict of a few 3x3/3x1 arrays (~2 KB); np.load(allow_pickle=True)
# would run whatever a pickle names, so it is read with an unpickler that can build only numpy
# arrays, dtypes and plain containers.
_MAX_PICKLED_NPY_BYTES = 1_000_000
_PICKLE_ALLOWED = {
    ("numpy.core.multiarray", "_reconstruct"),
    ("numpy._core.multiarray", "_reconstruct"),
    ("numpy.core.multiarray", "scalar"),
    ("numpy._core.multiarray", "scalar"),
    ("numpy.core.numeric", "_frombuffer"),
    ("numpy._core.numeric", "_frombuffer"),
    ("numpy", "ndarray"),
    ("numpy", "dtype"),
}


class _ArrayUnpickler(pickle.Unpickler):
    def find_class(self, module: str, name: str) -> Any:
        if (module, name) not in _PICKLE_ALLOWED:
            raise pickle.UnpicklingError(f"refusing to build {module}.{name}")
        return super().find_class(module, name)


def read_npy_dict(path: str | Path) -> dict[str, np.ndarray]:
    """Read a dict saved with ``np.save(path, {...})`` (a pickled 0-d object array, e.g. MS2's
    ``calib.npy``) without running arbitrary pickle code → ``{key: float64 array}``.

    Raises:
        ValueError: missing/oversized file, not a ``.npy`` of one pickled dict, an entry that is
            not a numeric array, or a pickle that asks for anything but numpy arrays.
    """
    path = Path(path)
    try:
        size = path.stat().st_size
        if size > _MAX_PICKLED_NPY_BYTES:
            raise ValueError(f"{path}: {size} bytes, too large for a calibration")
        with path.open("rb") as fh:
            version = np.lib.format.read_magic(fh)
            read_header = (
                np.lib.format.read_array_header_1_0
                if version == (1, 0)
                else np.lib.format.read_array_header_2_0
            )
            shape, _, dtype = read_header(fh)
            if dtype != np.dtype(object) or shape != ():
                raise ValueError(
                    f"{path}: expected one pickled dict (np.save of a dict), got a {dtype} "
                    f"array of shape {shape}"
                )
            obj = _ArrayUnpickler(fh).load()
    except FileNotFoundError:
        raise ValueError(f"{path}: calibration file not found") from None
    except (OSError, EOFError, pickle.UnpicklingError, ValueError, TypeError) as err:
        if isinstance(err, ValueError) and str(err).startswith(str(path)):
            raise
        raise ValueError(f"{path}: cannot read calibration .npy ({err})") from None
    value = obj.item() if isinstance(obj, np.ndarray) and obj.shape == () else obj
    if not isinstance(value, dict):
        raise ValueError(f"{path}: expected a pickled dict, got {type(value).__name__}")
    out: dict[str, np.ndarray] = {}
    for key, entry in value.items():
        try:
            out[str(key)] = np.asarray(entry, dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(f"{path}: calibration entry {key!r} is not numeric") from None
    return out
