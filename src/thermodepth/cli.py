"""The ``thermodepth`` console script.

``thermodepth infer --checkpoint CKPT --input INPUT --output DIR`` runs a trained depth network on
raw 16-bit thermal frames and writes, per frame, ``<stem>.npy`` (float32 ``[H, W]`` depth at the
model's resolution) and ``<stem>.png`` (the mapped thermal input beside the magma-coloured depth).

Failures a user can cause (missing/foreign checkpoint, 8-bit frames, empty folder, unreadable
video, an output that overlaps the input, a full disk) end with one ``error: ...`` line on
stderr and exit code 1, with ``DIR`` as it was.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # cv2 is imported where a video is opened (`thermodepth --help` stays fast)
    import cv2

VIDEO_SUFFIXES = (".mkv", ".avi", ".mp4", ".mov", ".webm")
INFER_WRITER = "infer"  # the marker atomic_dir leaves in --output (thermodepth.fileio)

INFER_DESCRIPTION = """\
Predict depth from raw thermal frames with a trained thermodepth checkpoint.

INPUT is one of:
  * a folder of one-channel 16-bit PNGs (raw counts, e.g. ViViD's Thermal/ folder),
    processed in natural file-name order (2.png before 10.png);
  * a .npy stack of raw frames, uint16 [N, H, W] (or one [H, W] frame);
  * a video with 16-bit gray frames (e.g. FFV1 gray16le in .mkv/.avi).
The network needs the raw counts: 8-bit (normalized or colour-mapped) frames are refused.

Frames are resized to the model's training resolution (stored in the checkpoint). For each
frame DIR receives <stem>.npy, the float32 [H, W] depth at that resolution, and <stem>.png,
the mapped thermal input (the checkpoint's mapping) beside the depth in magma (near = bright).
Depth from a monocular network has an arbitrary global scale (the training scale); multiply
by a known scale factor for metres. Stems are the PNG names, or 000001, 000002, ... otherwise.

DIR is written atomically and replaced whole: it must be new, empty, or an earlier output of
this command, and it may not be or lie inside INPUT.
"""


@dataclass(frozen=True)
class FrameSource:
    """Raw frames to run on: ``count`` frames, read lazily by :meth:`frames`."""

    path: Path
    kind: str  # "folder" | "npy" | "video"
    count: int
    _items: tuple[Path, ...] = ()
    _stack: np.ndarray | None = None

    def frames(self) -> Iterator[tuple[str, np.ndarray]]:
        """Yield ``(stem, raw uint16 [H, W])`` in order."""
        from thermodepth.data.files import read_thermal_png
        from thermodepth.data.layout import frame_name

        if self.kind == "folder":
            for item in self._items:
                yield item.stem, read_thermal_png(item)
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
    if frame.dtype != np.uint16:
        raise ValueError(
            f"{where}: {frame.dtype} frames ({8 * frame.dtype.itemsize}-bit); the network needs "
            "raw 16-bit thermal counts, not normalized or colour-mapped images"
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
    from thermodepth.data.files import png_size, read_thermal_png
    from thermodepth.data.layout import sorted_frames

    path = Path(path)
    if path.is_dir():
        items = tuple(sorted_frames(path, ".png"))
        if not items:
            raise ValueError(f"{path}: no .png frames in this folder")
        for item in items:  # headers only: a decompression bomb anywhere fails before any work
            png_size(item)
        read_thermal_png(items[0])  # fail now on an 8-bit or corrupt first frame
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
        cap.release()
        return FrameSource(path, "video", max(count, 1))
    raise ValueError(
        f"{path}: unsupported input (expected a folder of 16-bit PNGs, a .npy stack or a video "
        f"{'/'.join(VIDEO_SUFFIXES)})"
    )


def run_infer(
    checkpoint: Path,
    source: FrameSource,
    output: Path,
    device_name: str,
    batch_size: int,
    scene: str,
) -> int:
    """Predict and write every frame of ``source``; returns the number of frames written.

    ``output`` is written atomically (:func:`thermodepth.fileio.atomic_dir`): a bad frame in the
    middle, a full disk or a kill leaves it as it was. It must not overlap an input, and an
    existing ``output`` is replaced only if it is empty or an earlier ``infer`` output.
    """
    from tqdm import tqdm

    from thermodepth.checkpoint import load_model
    from thermodepth.data.preprocess import resize_thermal
    from thermodepth.fileio import atomic_dir, check_disjoint, check_replaceable
    from thermodepth.mapping import apply_method
    from thermodepth.predict import predict_depth, resolve_device
    from thermodepth.viz import save_side_by_side

    check_disjoint([output], [checkpoint, source.path])
    check_replaceable(output, INFER_WRITER)
    model, params = load_model(checkpoint, resolve_device(device_name))
    height, width, m = params.train.height, params.train.width, params.mapping

    def flush(batch: list[tuple[str, np.ndarray]], out: Path) -> None:
        raws = np.stack([resize_thermal(raw, height, width) for _, raw in batch])
        depths = predict_depth(model, raws, params, batch_size=len(batch))
        for (stem, _), raw, depth in zip(batch, raws, depths, strict=True):
            if not np.isfinite(depth).all():
                raise ValueError(
                    f"{checkpoint}: the network gave non-finite depth for frame {stem} "
                    f"({int((~np.isfinite(depth)).sum())} pixels); nothing written"
                )
            with (out / f"{stem}.npy").open("wb") as fh:
                np.save(fh, depth.astype(np.float32))  # via a handle: np.save adds no suffix
            mapped = apply_method(raw[None], m.method, m.n_bins, m.clip_limit[scene], m.tile_grid)
            save_side_by_side(mapped[0], depth, out / f"{stem}.png")

    written = 0
    batch: list[tuple[str, np.ndarray]] = []
    with (
        atomic_dir(output, INFER_WRITER) as tmp,
        tqdm(total=source.count, desc="infer", unit="frame") as bar,
    ):
        for stem, raw in source.frames():
            batch.append((stem, raw))
            if len(batch) == batch_size:
                flush(batch, tmp)
                written += len(batch)
                bar.update(len(batch))
                batch = []
        if batch:
            flush(batch, tmp)
            written += len(batch)
            bar.update(len(batch))
    return written


def _build_parser() -> argparse.ArgumentParser:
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
        "--checkpoint", type=Path, required=True, help="a thermodepth .pt checkpoint"
    )
    infer.add_argument(
        "--input", type=Path, required=True, help="folder of 16-bit PNGs, .npy stack or video"
    )
    infer.add_argument("--output", type=Path, required=True, help="folder for .npy and .png files")
    infer.add_argument(
        "--device", choices=("auto", "cpu", "cuda"), default="auto", help="default: auto"
    )
    infer.add_argument("--batch-size", type=int, default=8, help="frames per forward pass")
    infer.add_argument(
        "--scene",
        choices=("indoor", "outdoor"),
        default="indoor",
        help="CLAHE clip limit of the displayed mapped input (display only; default indoor)",
    )
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``thermodepth`` console script; returns the exit code."""
    from thermodepth.stage import USER_ERRORS, format_error

    args = _build_parser().parse_args(argv)
    if args.batch_size < 1:
        print(f"error: --batch-size must be >= 1, got {args.batch_size}", file=sys.stderr)
        return 2
    try:
        if not args.checkpoint.is_file():
            raise ValueError(f"{args.checkpoint}: checkpoint not found")
        source = open_source(args.input)
        written = run_infer(
            args.checkpoint, source, args.output, args.device, args.batch_size, args.scene
        )
    except USER_ERRORS as err:  # CheckpointError is a ValueError; OSError: disk full, ...
        print(f"error: {format_error(err)}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    print(f"{args.output}: depth for {written} frames")
    return 0


if __name__ == "__main__":
    sys.exit(main())
