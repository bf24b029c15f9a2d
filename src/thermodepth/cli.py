"""The ``thermodepth`` console script.

``thermodepth infer --checkpoint CKPT --input INPUT --output DIR`` runs a trained depth network on
raw 16-bit thermal frames (or float temperatures, ``--input-units``), checked against the
checkpoint's sensor value convention and training input range (:mod:`thermodepth.data.units`),
and writes, per frame, ``<stem>.npy`` (float32 ``[H, W]`` depth at the
input's resolution, or the model's with ``--resolution model``) and ``<stem>.png`` (the mapped
thermal input beside the magma-coloured depth); ``--engine onnx`` runs it with ONNX Runtime.

With ``--trajectory`` it also writes the camera's ego-motion: ``relative_poses.npy`` (float64
``[N−1, 4, 4]``, ``(i+1)_T_i``), ``trajectory.txt`` (KITTI odometry format: one line of the 12
numbers of ``first_T_i``'s top 3×4 rows per frame) and ``trajectory.png`` (top-down); a pose
prior other than ``none`` needs the camera's ``--intrinsics``.

``thermodepth export --checkpoint CKPT --format onnx --output FILE`` writes the depth network as
one ONNX file (raw uint16 frames in, depth out; :mod:`thermodepth.export`).

Failures a user can cause (missing/foreign checkpoint, 8-bit frames, values the checkpoint's
convention cannot hold, empty folder, unreadable video, an output that overlaps the input, a full
disk) end with one ``error: ...`` line on
stderr and exit code 1, with ``DIR`` / ``FILE`` as it was.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # cv2 is imported where a video is opened (`thermodepth --help` stays fast)
    import cv2

    from thermodepth.models import DepthPoseNet
    from thermodepth.odometry import StreamingOdometry
    from thermodepth.params import Params

VIDEO_SUFFIXES = (".mkv", ".avi", ".mp4", ".mov", ".webm")
TIFF_SUFFIXES = (".tif", ".tiff")
# Frame dtypes a source may deliver: raw 16-bit values, or float temperatures (--input-units).
FRAME_DTYPES = (np.uint16, np.float32, np.float64)
INFER_WRITER = "infer"  # the marker atomic_dir leaves in --output (thermodepth.fileio)
VIDEO_NAME = "side_by_side.mp4"  # --video: written into DIR
# --trajectory: written into DIR
RELATIVE_POSES_NAME, TRAJECTORY_NAME, TRAJECTORY_FIGURE = (
    "relative_poses.npy",
    "trajectory.txt",
    "trajectory.png",
)
DEFAULT_FPS = 10.0  # frame rate of the MP4 when the input is not a video with a known rate

INFER_DESCRIPTION = """\
Predict depth from raw thermal frames with a trained thermodepth checkpoint.

INPUT is one of:
  * a folder of one-channel 16-bit PNGs (raw counts, e.g. ViViD's Thermal/ folder),
    processed in natural file-name order (2.png before 10.png), or of TIFFs (16-bit or float);
  * a .npy stack of raw frames, uint16 [N, H, W] (or one [H, W] frame), or float temperatures;
  * a video with 16-bit gray frames (e.g. FFV1 gray16le in .mkv/.avi).
The network needs the raw values: 8-bit (normalized or colour-mapped) frames are refused.

Sensor values: the checkpoint stores what its training data were (model.input_units:
counts14 = 14-bit raw counts, the default; counts16; centikelvin = radiometric TLinear, 0.01 K).
--input-units says what INPUT is (default: the same): counts14 | counts16 | centikelvin |
kelvin | celsius (float frames, converted to centikelvin). A checkpoint with the fixed input
normalization takes its own units only (centikelvin ones also kelvin/celsius); one with the
robust normalization takes any. Values the units cannot hold (above 2^14 for counts14) are
refused; a frame whose median lies outside the checkpoint's training input range gets one
warning line (fixed normalization only). What to set for which camera: docs/inference.md.

Frames are resized to the model's training resolution (stored in the checkpoint) for the
network; its depth is resized back to the input's resolution (bilinear in inverse depth;
--resolution model keeps the network's). For each frame DIR receives <stem>.npy, the float32
[H, W] depth, and <stem>.png, the mapped thermal input (the checkpoint's mapping) beside the
depth in magma (near = bright); --video adds side_by_side.mp4 with the same images.
Depth from a monocular network has an arbitrary global scale (the training scale); multiply
by a known scale factor for metres. Stems are the PNG names, or 000001, 000002, ... otherwise.
Frames are streamed: memory does not grow with the length of the input.

--engine onnx runs the network with ONNX Runtime on the CPU; CKPT may then be a .pt
checkpoint (exported in memory) or a file written by `thermodepth export`.

--trajectory adds the ego-motion between consecutive frames (the pose network, with the
checkpoint's model.pose_prior; --engine torch, frames of one size): relative_poses.npy
(float64 [N-1, 4, 4], frame i+1 from frame i), trajectory.txt (KITTI odometry format, the 12
numbers of each frame's 3x4 pose in the first camera's frame) and trajectory.png (top-down).
Its translation has the depth's arbitrary scale. A checkpoint whose rotation comes from image
alignment (model.pose_prior other than none, the default) needs the camera's intrinsics at the
input's resolution: --intrinsics FX FY CX CY (pixels), or a text file with the 3x3 K.

DIR is written atomically and replaced whole: it must be new, empty, or an earlier output of
this command, and it may not be or lie inside INPUT.
"""


@dataclass(frozen=True)
class FrameSource:
    """Raw frames to run on: ``count`` frames, read lazily by :meth:`frames`."""

    path: Path
    kind: str  # "folder" | "npy" | "video"
    count: int
    fps: float = DEFAULT_FPS
    _items: tuple[Path, ...] = ()
    _stack: np.ndarray | None = None

    def frames(self) -> Iterator[tuple[str, np.ndarray]]:
        """Yield ``(stem, raw [H, W])`` in order (uint16, or float temperatures)."""
        from thermodepth.data.files import read_thermal_png, read_thermal_tiff
        from thermodepth.data.layout import frame_name

        if self.kind == "folder":
            for item in self._items:
                tiff = item.suffix.lower() in TIFF_SUFFIXES
                yield item.stem, read_thermal_tiff(item) if tiff else read_thermal_png(item)
        elif self.kind == "npy":
            assert self._stack is not None
            for i, frame in enumerate(self._stack):
                yield frame_name(i + 1), np.ascontiguousarray(frame)
        else:
            for i, frame in enumerate(_video_frames(self.path)):
                yield frame_name(i + 1), frame


def _open_video(path: Path) -> cv2.VideoCapture:
    import cv2

    # FFmpeg and OpenCV print warnings of their own; the user gets our one line instead.
    os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_ERROR)
    # CONVERT_RGB off: the decoder's own pixel format (gray16le stays uint16, not 8-bit BGR).
    cap = cv2.VideoCapture(str(path), cv2.CAP_FFMPEG, [cv2.CAP_PROP_CONVERT_RGB, 0])
    if not cap.isOpened():
        raise ValueError(f"{path}: cannot open video (unknown format or corrupt file)")
    return cap


def _check_raw(frame: np.ndarray, where: str) -> np.ndarray:
    if frame.ndim == 3 and frame.shape[2] == 1:
        frame = frame[:, :, 0]
    if frame.ndim != 2:
        raise ValueError(
            f"{where}: {frame.ndim}-D frames of shape {frame.shape}; expected one channel"
        )
    if frame.dtype not in FRAME_DTYPES:
        raise ValueError(
            f"{where}: {frame.dtype} frames ({8 * frame.dtype.itemsize}-bit); the network needs "
            "raw 16-bit thermal values (or float temperatures), not normalized or colour-mapped "
            "images"
        )
    return frame


def _video_frames(path: Path) -> Iterator[np.ndarray]:
    cap = _open_video(path)
    try:
        while True:
            ok, frame = cap.read()
            if not ok:
                return
            yield _check_raw(frame, str(path))
    finally:
        cap.release()


def open_source(path: str | Path) -> FrameSource:
    """Validate ``path`` and describe its frames (the first frame is checked right away).

    Raises:
        ValueError: missing path, empty folder, unsupported file, 8-bit or multi-channel frames.
    """
    from thermodepth.data.files import png_size, read_thermal_png, read_thermal_tiff
    from thermodepth.data.layout import frame_sort_key, sorted_frames

    path = Path(path)
    if path.is_dir():
        items = tuple(sorted_frames(path, ".png"))
        if items:
            for item in items:  # headers only: a decompression bomb anywhere fails before work
                png_size(item)
            read_thermal_png(items[0])  # fail now on an 8-bit or corrupt first frame
            return FrameSource(path, "folder", len(items), _items=items)
        tiffs = [f for s in TIFF_SUFFIXES for f in sorted_frames(path, s)]
        if not tiffs:
            raise ValueError(f"{path}: no .png frames in this folder (nor .tif/.tiff)")
        items = tuple(sorted(tiffs, key=frame_sort_key))
        read_thermal_tiff(items[0])  # fail now on an 8-bit or corrupt first frame
        return FrameSource(path, "folder", len(items), _items=items)
    if not path.exists():
        raise ValueError(f"{path}: input not found")
    suffix = path.suffix.lower()
    if suffix == ".npy":
        try:
            stack = np.load(path, allow_pickle=False, mmap_mode="r")
        except (OSError, ValueError) as err:
            raise ValueError(f"{path}: cannot read .npy ({err})") from None
        if stack.ndim == 2:
            stack = stack[None]
        if stack.ndim != 3:
            raise ValueError(f"{path}: expected raw frames [N, H, W], got shape {stack.shape}")
        if len(stack) == 0:
            raise ValueError(f"{path}: the stack has no frames")
        _check_raw(np.asarray(stack[0]), str(path))
        return FrameSource(path, "npy", len(stack), _stack=stack)
    if suffix in VIDEO_SUFFIXES:
        first = next(_video_frames(path), None)
        if first is None:
            raise ValueError(f"{path}: video has no readable frames")
        import cv2

        cap = _open_video(path)
        count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        fps = float(cap.get(cv2.CAP_PROP_FPS))
        cap.release()
        return FrameSource(path, "video", max(count, 1), fps if fps > 0 else DEFAULT_FPS)
    raise ValueError(
        f"{path}: unsupported input (expected a folder of 16-bit PNGs or TIFFs, a .npy stack or "
        f"a video {'/'.join(VIDEO_SUFFIXES)})"
    )


@dataclass(frozen=True)
class InferOptions:
    """How ``thermodepth infer`` runs (its command-line options)."""

    engine: str = "torch"  # thermodepth.engines.ENGINES
    device: str = "auto"
    batch_size: int = 8
    scene: str = "indoor"  # CLAHE clip limit of the displayed mapped input
    threads: int = 0  # intra-op threads; 0 = the engine's default
    resolution: str = "input"  # "input": depth at the frames' size; "model": training size
    png: bool = True  # per-frame side-by-side PNGs
    video: bool = False  # one side-by-side MP4 of all frames (VIDEO_NAME)
    # what the input's values are (thermodepth.data.units.FRAME_UNITS); None: the checkpoint's
    input_units: str | None = None
    trajectory: bool = False  # also the ego-motion (RELATIVE_POSES_NAME, TRAJECTORY_NAME, ...)
    # float [3, 3] intrinsics at the input frames' resolution (--intrinsics); None: not given
    intrinsics: np.ndarray | None = None


@dataclass
class InferSummary:
    """What ``run_infer`` did: frames written, their size, wall time in total and in the engine."""

    frames: int = 0
    size: tuple[int, int] = (0, 0)
    seconds: float = 0.0
    engine_seconds: float = 0.0
    out_of_range: int = 0  # frames whose level lies outside the training input range
    steps: int = 0  # relative poses written (--trajectory)

    def line(self, output: Path, engine: str) -> str:
        """The summary line ``infer`` prints."""
        fps = self.frames / self.seconds if self.seconds > 0 else 0.0
        net = self.frames / self.engine_seconds if self.engine_seconds > 0 else 0.0
        h, w = self.size
        line = (
            f"{output}: depth for {self.frames} frames at {h}x{w} ({engine} engine): "
            f"{fps:.1f} frames/s end to end, {net:.1f} frames/s "
            f"{'depth and pose networks' if self.steps else 'depth'} alone"
        )
        if self.steps:
            line += f"; trajectory of {self.steps} steps ({TRAJECTORY_NAME})"
        if self.out_of_range:
            line += f"; {self.out_of_range} frames outside the training input range (see warning)"
        return line


class _VideoOut:
    """The side-by-side MP4 (mp4v), opened at the first frame (its size is known then)."""

    def __init__(self, path: Path, fps: float) -> None:
        self.path, self.fps = path, fps
        self._writer: cv2.VideoWriter | None = None

    def write(self, rgb: np.ndarray) -> None:
        import cv2

        if self._writer is None:
            h, w = rgb.shape[:2]
            self._writer = cv2.VideoWriter(
                str(self.path), cv2.VideoWriter.fourcc(*"mp4v"), self.fps, (w, h)
            )
            if not self._writer.isOpened():
                raise OSError(f"{self.path}: this OpenCV build cannot write an mp4v video")
        self._writer.write(np.ascontiguousarray(rgb[:, :, ::-1]))  # OpenCV wants BGR

    def close(self) -> None:
        if self._writer is not None:
            self._writer.release()


class _Trajectory:
    """``--trajectory``: depth and relative poses of consecutive frames, one batch at a time
    (:class:`thermodepth.odometry.StreamingOdometry`: every frame encoded once for both, the
    last frame of a batch paired with the first of the next, so streaming gives every pair
    once)."""

    def __init__(self, model: DepthPoseNet, params: Params, K: np.ndarray | None, where: str):
        self.model, self.params, self.K, self.where = model, params, K, where
        self.odometry: StreamingOdometry | None = None  # opened at the first frame's size
        self.relative: list[np.ndarray] = []  # float64 [n, 4, 4] per batch

    def add(self, batch: list[tuple[str, np.ndarray]]) -> np.ndarray:
        """Depth (float32 ``[n, train.height, train.width]``) of ``batch`` (``(stem, raw uint16
        [H, W])`` in order) and the poses of the pairs that end in it."""
        from thermodepth.odometry import StreamingOdometry

        if self.odometry is None:
            size = batch[0][1].shape
            self.odometry = StreamingOdometry(self.model, self.params, self.K, (size[0], size[1]))
        size = self.odometry.frame_size
        for stem, raw in batch:
            if raw.shape != size:
                raise ValueError(
                    f"{self.where} (frame {stem}): {raw.shape[0]}x{raw.shape[1]} where the frames "
                    f"before are {size[0]}x{size[1]}; --trajectory needs frames of one size"
                )
        depth, rel = self.odometry.add(np.stack([raw for _, raw in batch]))
        if not np.isfinite(rel).all():
            raise ValueError(f"{self.where}: the pose network gave non-finite poses")
        if len(rel):
            self.relative.append(rel)
        return depth

    def write(self, out: Path) -> int:
        """Write the three trajectory files into ``out``; returns the number of steps."""
        from thermodepth.predict import chain_relative_poses
        from thermodepth.viz import TrajectoryPanel, save_trajectory_figure

        if not self.relative:
            raise ValueError(f"{self.where}: one frame; --trajectory needs at least 2")
        relative = np.concatenate(self.relative)
        with (out / RELATIVE_POSES_NAME).open("wb") as fh:
            np.save(fh, relative)
        poses = chain_relative_poses(relative)  # first_T_i, [N, 4, 4]
        np.savetxt(out / TRAJECTORY_NAME, poses[:, :3, :].reshape(len(poses), 12), fmt="%.9e")
        name = f"{'/'.join(Path(self.where).parts[-2:])}: {len(poses)} frames"
        panel = TrajectoryPanel(name, None, {"pose network": poses[:, :3, 3]})
        save_trajectory_figure([panel], out / TRAJECTORY_FIGURE, "camera path, top-down")
        return len(relative)


def read_intrinsics(values: Sequence[str]) -> np.ndarray:
    """``--intrinsics``: ``FX FY CX CY`` (pixels) or the path of a text file with the 3×3 K.

    Returns:
        float64 ``[3, 3]``, a pinhole matrix (``thermodepth.data.files.check_intrinsics``; its
        size is checked against the frames by :func:`run_infer`).

    Raises:
        ValueError: not 4 numbers or one readable 3×3 file, or not a pinhole K (fx, fy > 0).
    """
    from thermodepth.data.files import check_intrinsics, read_intrinsics_txt

    if len(values) == 1:
        return read_intrinsics_txt(values[0])
    if len(values) != 4:
        raise ValueError("--intrinsics takes FX FY CX CY (pixels) or one file with the 3x3 K")
    try:
        fx, fy, cx, cy = (float(v) for v in values)
    except ValueError:
        raise ValueError(f"--intrinsics: not numbers: {' '.join(values)}") from None
    return check_intrinsics(
        np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]]), "--intrinsics"
    )


def run_infer(
    checkpoint: Path, source: FrameSource, output: Path, options: InferOptions
) -> InferSummary:
    """Predict and write every frame of ``source``, streaming: at most ``batch_size`` frames
    are held at a time, whatever the length of the input.

    ``output`` is written atomically (:func:`thermodepth.fileio.atomic_dir`): a bad frame in the
    middle, a full disk or a kill leaves it as it was. It must not overlap an input, and an
    existing ``output`` is replaced only if it is empty or an earlier ``infer`` output.

    Depth at the input resolution (``options.resolution == "input"``) is the network's depth
    resized in inverse depth, bilinearly (:func:`thermodepth.metrics.resize_depth`, the way the
    evaluation and upstream resize predictions to the GT size).
    """
    from tqdm import tqdm

    from thermodepth.data.preprocess import resize_thermal
    from thermodepth.data.units import FRAME_UNITS, InputCheck
    from thermodepth.engines import TorchEngine, open_engine
    from thermodepth.fileio import atomic_dir, check_disjoint, check_replaceable
    from thermodepth.mapping import apply_method
    from thermodepth.metrics import resize_depth
    from thermodepth.viz import save_side_by_side, side_by_side

    check_disjoint([output], [checkpoint, source.path])
    check_replaceable(output, INFER_WRITER)
    if options.input_units is not None and options.input_units not in FRAME_UNITS:
        raise ValueError(f"--input-units must be one of {', '.join(FRAME_UNITS)}")
    if options.trajectory and options.engine != "torch":
        raise ValueError(
            "--trajectory needs --engine torch: the ONNX export holds the depth network only"
        )
    engine = open_engine(options.engine, checkpoint, options.device, options.threads)
    model_params = engine.params.model
    trajectory = None
    if options.trajectory:
        if model_params.pose_prior != "none" and options.intrinsics is None:
            raise ValueError(
                f"{checkpoint}: its rotation comes from image alignment (model.pose_prior: "
                f"{model_params.pose_prior}), so --trajectory needs the camera's --intrinsics "
                "FX FY CX CY at the input's resolution (or a file with the 3x3 K)"
            )
        if source.count < 2 and source.kind != "video":  # a video's count is the header's
            raise ValueError(f"{source.path}: one frame; --trajectory needs at least 2")
        assert isinstance(engine, TorchEngine)  # the engine check above
        trajectory = _Trajectory(engine.model, engine.params, options.intrinsics, str(source.path))
    check = InputCheck(
        model_params.input_units,
        model_params.input_normalization,
        model_params.input_std,
        options.input_units,  # checked above
        engine.input_range,
        str(checkpoint),
    )
    # The first frame's units now, before the progress bar and the output: a recording in other
    # units fails in one line, as an 8-bit one does in open_source.
    first = next(source.frames(), None)
    if first is not None:
        check.convert(first[1], f"{source.path} (frame {first[0]})")
        if trajectory is not None and options.intrinsics is not None:
            # a K of another resolution (the camera's full size for resized frames) is the
            # likely mistake: its rotations would be wrong without any other sign
            from thermodepth.data.files import check_intrinsics_for_size

            check_intrinsics_for_size(
                options.intrinsics, first[1].shape[:2], f"--intrinsics (frames {first[1].shape[1]}x"
                f"{first[1].shape[0]} in {source.path})",
            )  # fmt: skip
    m = engine.params.mapping
    model_size = (engine.params.train.height, engine.params.train.width)
    summary = InferSummary()

    def flush(batch: list[tuple[str, np.ndarray]], out: Path, video: _VideoOut | None) -> None:
        # Resized here, not in the engine: a folder's frames may differ in size.
        if trajectory is None:
            frames = np.stack([resize_thermal(raw, *model_size) for _, raw in batch])
            tick = time.perf_counter()
            depths = engine.predict(frames)
        else:  # one encoder pass per frame for depth and pose, at the input's resolution (K's)
            tick = time.perf_counter()
            depths = trajectory.add(batch)
        summary.engine_seconds += time.perf_counter() - tick
        for (stem, raw), depth in zip(batch, depths, strict=True):
            if not np.isfinite(depth).all():
                raise ValueError(
                    f"{checkpoint}: the network gave non-finite depth for frame {stem} "
                    f"({int((~np.isfinite(depth)).sum())} pixels); nothing written"
                )
            if options.resolution == "input":
                depth = resize_depth(depth, *raw.shape).astype(np.float32)
            summary.size = (depth.shape[0], depth.shape[1])
            with (out / f"{stem}.npy").open("wb") as fh:
                np.save(fh, depth.astype(np.float32))  # via a handle: np.save adds no suffix
            if not (options.png or video):
                continue
            shown = raw if options.resolution == "input" else resize_thermal(raw, *depth.shape)
            mapped = apply_method(
                shown[None], m.method, m.n_bins, m.clip_limit[options.scene], m.tile_grid
            )
            if options.png:
                save_side_by_side(mapped[0], depth, out / f"{stem}.png")
            if video is not None:
                video.write(side_by_side(mapped[0], depth))

    batch: list[tuple[str, np.ndarray]] = []
    warned = False
    start = time.perf_counter()
    with (
        atomic_dir(output, INFER_WRITER) as tmp,
        tqdm(total=source.count, desc=f"infer ({options.engine})", unit="frame") as bar,
    ):
        video = _VideoOut(tmp / VIDEO_NAME, source.fps) if options.video else None
        try:
            for stem, frame in source.frames():
                # the convention and range checks; float temperatures become centi-kelvin
                batch.append((stem, check.frame(frame, f"{source.path} (frame {stem})")))
                if check.warning is not None and not warned:
                    tqdm.write(f"warning: {check.warning}", file=sys.stderr)
                    warned = True
                if len(batch) == options.batch_size:
                    flush(batch, tmp, video)
                    summary.frames += len(batch)
                    bar.update(len(batch))
                    batch = []
            if batch:
                flush(batch, tmp, video)
                summary.frames += len(batch)
                bar.update(len(batch))
            if trajectory is not None:
                summary.steps = trajectory.write(tmp)
        finally:
            if video is not None:
                video.close()
    summary.seconds = time.perf_counter() - start
    summary.out_of_range = check.out_of_range
    return summary


EXPORT_DESCRIPTION = """\
Write a checkpoint's depth network as one ONNX file (opset 17, dynamic batch and image size).

The graph takes raw uint16 frames [N, H, W] (H and W multiples of 8; the checkpoint's training
resolution train.height x train.width is what it was trained for) and returns float32 depth
[N, H, W]; the checkpoint's input normalization (fixed or robust) is inside the graph. The
checkpoint's params are stored in the file's metadata (key thermodepth.params, JSON). FILE is
written atomically. See docs/inference.md.
"""


def _build_parser() -> argparse.ArgumentParser:
    from thermodepth.data.units import FRAME_UNITS
    from thermodepth.engines import ENGINES

    parser = argparse.ArgumentParser(
        prog="thermodepth",
        description="Self-supervised depth and ego-motion from raw thermal video.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    infer = sub.add_parser(
        "infer",
        help="predict depth for a folder of raw 16-bit PNGs, a .npy stack or a video",
        description=INFER_DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    infer.add_argument(
        "--checkpoint",
        type=Path,
        required=True,
        help="a thermodepth .pt checkpoint (or, with --engine onnx, an exported .onnx file)",
    )
    infer.add_argument(
        "--input", type=Path, required=True, help="folder of 16-bit PNGs, .npy stack or video"
    )
    infer.add_argument("--output", type=Path, required=True, help="folder for .npy and .png files")
    infer.add_argument(
        "--engine", choices=ENGINES, default="torch", help="eager PyTorch or ONNX Runtime (CPU)"
    )
    infer.add_argument(
        "--device", choices=("auto", "cpu", "cuda"), default="auto", help="default: auto"
    )
    infer.add_argument(
        "--threads", type=int, default=0, help="intra-op CPU threads (default 0: engine default)"
    )
    infer.add_argument("--batch-size", type=int, default=8, help="frames per forward pass")
    infer.add_argument(
        "--input-units",
        choices=FRAME_UNITS,
        default=None,
        help="what INPUT's values are (default: the checkpoint's model.input_units); kelvin and "
        "celsius are float frames",
    )
    infer.add_argument(
        "--resolution",
        choices=("input", "model"),
        default="input",
        help="size of the written depth: the input frames' (default) or the network's",
    )
    infer.add_argument(
        "--video", action="store_true", help=f"also write {VIDEO_NAME} (mapped input | depth)"
    )
    infer.add_argument("--no-png", action="store_true", help="skip the per-frame PNGs")
    infer.add_argument(
        "--trajectory",
        action="store_true",
        help=f"also the ego-motion: {RELATIVE_POSES_NAME}, {TRAJECTORY_NAME}, {TRAJECTORY_FIGURE}",
    )
    infer.add_argument(
        "--intrinsics",
        nargs="+",
        metavar="K",
        default=None,
        help="camera intrinsics at the input's resolution for --trajectory: FX FY CX CY "
        "(pixels) or a text file with the 3x3 K",
    )
    infer.add_argument(
        "--scene",
        choices=("indoor", "outdoor"),
        default="indoor",
        help="CLAHE clip limit of the displayed mapped input (display only; default indoor)",
    )
    export = sub.add_parser(
        "export",
        help="write a checkpoint's depth network as an ONNX file",
        description=EXPORT_DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    export.add_argument("--checkpoint", type=Path, required=True, help="a thermodepth .pt file")
    export.add_argument("--format", choices=("onnx",), default="onnx", help="default: onnx")
    export.add_argument("--output", type=Path, required=True, help="the .onnx file to write")
    export.add_argument(
        "--int8-calibration",
        type=Path,
        default=None,
        metavar="PROCESSED_ROOT",
        help="quantize the convolutions to int8, calibrated on frames of this processed "
        "dataset's training split (train_<scene>.txt)",
    )
    export.add_argument(
        "--scene", choices=("indoor", "outdoor"), default="indoor", help="calibration split"
    )
    export.add_argument(
        "--calibration-frames", type=int, default=64, help="int8 calibration frames (64)"
    )
    return parser


def _infer(args: argparse.Namespace) -> str:
    if args.batch_size < 1:
        raise ValueError(f"--batch-size must be >= 1, got {args.batch_size}")
    if args.threads < 0:
        raise ValueError(f"--threads must be >= 0, got {args.threads}")
    if not args.checkpoint.is_file():
        raise ValueError(f"{args.checkpoint}: checkpoint not found")
    if args.intrinsics is not None and not args.trajectory:
        raise ValueError("--intrinsics is used by --trajectory only (depth needs no K)")
    intrinsics = None if args.intrinsics is None else read_intrinsics(args.intrinsics)
    source = open_source(args.input)
    options = InferOptions(
        engine=args.engine,
        device=args.device,
        batch_size=args.batch_size,
        scene=args.scene,
        threads=args.threads,
        resolution=args.resolution,
        png=not args.no_png,
        video=args.video,
        input_units=args.input_units,
        trajectory=args.trajectory,
        intrinsics=intrinsics,
    )
    summary = run_infer(args.checkpoint, source, args.output, options)
    return summary.line(args.output, args.engine)


def _export(args: argparse.Namespace) -> str:
    from thermodepth.export import ONNX_OPSET, export_onnx

    if args.calibration_frames < 1:
        raise ValueError(f"--calibration-frames must be >= 1, got {args.calibration_frames}")
    path = export_onnx(
        args.checkpoint, args.output, args.int8_calibration, args.scene, args.calibration_frames
    )
    size = path.stat().st_size / 2**20
    kind = "int8" if args.int8_calibration else "float32"
    return f"{path}: ONNX opset {ONNX_OPSET}, {kind}, {size:.1f} MiB (input raw uint16 [N, H, W])"


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``thermodepth`` console script; returns the exit code."""
    from thermodepth.stage import USER_ERRORS, format_error

    args = _build_parser().parse_args(argv)
    try:
        line = _infer(args) if args.command == "infer" else _export(args)
    except USER_ERRORS as err:  # CheckpointError is a ValueError; OSError: disk full, ...
        print(f"error: {format_error(err)}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    print(line)
    return 0


if __name__ == "__main__":
    sys.exit(main())
