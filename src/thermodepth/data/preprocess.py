"""The one implementation of image preprocessing shared by extract, training, eval and inference."""

from __future__ import annotations

import cv2
import numpy as np

from thermodepth.data.layout import RAW_MAX


def resize_thermal(image: np.ndarray, height: int, width: int) -> np.ndarray:
    """Resize a single-channel thermal image ``[H, W]`` to ``[height, width]``, keeping its dtype.

    Area averaging when shrinking (no aliasing of the fixed-pattern noise), bilinear when
    enlarging. Raw counts stay raw counts (uint16 in, uint16 out, rounded).
    """
    if image.ndim != 2:
        raise ValueError(f"resize_thermal: expected [H, W], got shape {image.shape}")
    h, w = image.shape
    if (h, w) == (height, width):
        return image.copy()
    interp = cv2.INTER_AREA if height <= h and width <= w else cv2.INTER_LINEAR
    out = cv2.resize(image.astype(np.float32), (width, height), interpolation=interp)
    if np.issubdtype(image.dtype, np.integer):
        info = np.iinfo(image.dtype)
        out = np.clip(np.rint(out), info.min, info.max)
    return out.astype(image.dtype)


def raw_to_input(raw: np.ndarray, mean: float, std: float) -> np.ndarray:
    """Network input from raw counts: ``(raw / 2**14 - mean) / std`` as float32, any shape.

    The paper feeds the *raw* thermal image to the networks (Fig. 4); one mean/std for the one
    channel (upstream applied a 3-channel Normalize to one channel, see style.md).
    """
    return ((raw.astype(np.float32) / RAW_MAX) - mean) / std
