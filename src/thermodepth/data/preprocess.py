"""The one implementation of image preprocessing shared by extract, training, eval and inference."""

from __future__ import annotations

import cv2
import numpy as np

from thermodepth.data.units import full_scale
from thermodepth.params import InputNormalization, InputUnits

# Floor of the per-frame spread in ``robust`` mode (counts): only guards a constant frame.
ROBUST_MIN_SPREAD = 1.0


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


def raw_to_input(
    raw: np.ndarray,
    mean: float,
    std: float,
    normalization: InputNormalization,
    units: InputUnits,
) -> np.ndarray:
    """Network input from raw values ``[..., H, W]`` as float32, frame by frame.

    * ``fixed`` (the paper and the official code): ``(raw / full_scale - mean) / std`` with the
      full scale of ``units`` (``model.input_units``, :data:`thermodepth.data.units.FULL_SCALE`:
      2**14 for the default ``counts14``, upstream's ``raw / 2**14``; 2**16 for ``counts16`` and
      ``centikelvin``) — one mean/std for the one channel (upstream's ``Normalize`` carries three
      channels' mean/std for the one thermal channel; only the first of each is used). On raw
      thermal this leaves the scene's texture (tenths of a kelvin, a few counts) at ~1e-3 of the
      input range, next to hot objects thousands of counts away.
    * ``robust`` (our deviation, measured in docs/training.md): per frame,
      ``asinh((raw - median) / IQR)`` with ``IQR = p75 - p25`` of that frame's counts
      (floored at :data:`ROBUST_MIN_SPREAD`). A monotonic, per-frame invertible map: the
      ambient surfaces span about ±1, a lamp thousands of counts above ambient about +5
      (asinh compresses it logarithmically instead of clipping). Independent of the camera's
      gain, offset and bit depth; ``mean``/``std``/``units`` are not used. The loss images are
      untouched (they come from the mapping, TCTR + LDE).
    """
    x = raw.astype(np.float32)
    if normalization == "fixed":
        return ((x / full_scale(units)) - mean) / std
    if normalization != "robust":
        raise ValueError(f"unknown input normalization {normalization!r} (fixed | robust)")
    if x.ndim < 2:
        raise ValueError(f"raw_to_input: expected [..., H, W], got shape {raw.shape}")
    flat = x.reshape(*x.shape[:-2], -1)
    p25, p50, p75 = np.percentile(flat, (25.0, 50.0, 75.0), axis=-1, keepdims=True)
    spread = np.maximum(p75 - p25, ROBUST_MIN_SPREAD)
    return np.arcsinh((flat - p50) / spread).astype(np.float32).reshape(x.shape)
