"""Sensor value conventions: what a camera's raw values are, and what ``infer`` accepts.

The training data's convention is ``model.input_units`` (stored in every checkpoint):

============== =================================================== ========== ==================
units          values                                              full scale e.g.
============== =================================================== ========== ==================
``counts14``   uint16 raw ADC counts of a 14-bit core, < 2^14      2^14       ViViD's FLIR,
                                                                              Lepton 3 raw,
                                                                              the default synth
``counts16``   uint16 raw counts of a 16-bit core                  2^16
``centikelvin`` uint16 radiometric "TLinear", 0.01 K per level     2^16       Lepton 3.5, Boson
                                                                              (radiometric mode)
============== =================================================== ========== ==================

The *full scale* is the divisor of the ``fixed`` input normalization
(:func:`thermodepth.data.preprocess.raw_to_input`): ``(raw / full_scale - mean) / std``, so
``counts14`` is the paper's and official code's ``raw / 2^14``. The ``robust`` normalization does
not use it (per-frame median/IQR: independent of the camera's gain, offset and bit depth).

``thermodepth infer --input-units`` also takes float temperature frames (``.npy`` or TIFF):
``kelvin`` and ``celsius``, converted to ``centikelvin`` (rounded to 0.01 K, below any
microbolometer's NETD). Which input a checkpoint accepts (:func:`accepted_input`): its own units;
with ``robust`` any units (they are rescaled per frame anyway); with ``fixed`` and a
``centikelvin`` checkpoint also the other temperature units (an exact conversion). Counts and
temperatures never convert into one another: that needs the camera's radiometric calibration.

The training input range (:class:`InputRange`): robust statistics of the training split's raw
values, computed at train time on a few frames (:func:`training_input_range`) and stored in the
checkpoint, against which ``infer`` checks the level of every frame (:class:`InputCheck`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from typing import Any, Literal

import numpy as np

from thermodepth.params import InputNormalization, InputUnits

FrameUnits = Literal["counts14", "counts16", "centikelvin", "kelvin", "celsius"]
FRAME_UNITS: tuple[FrameUnits, ...] = ("counts14", "counts16", "centikelvin", "kelvin", "celsius")
INTEGER_UNITS: tuple[InputUnits, ...] = ("counts14", "counts16", "centikelvin")
TEMPERATURE_UNITS: tuple[FrameUnits, ...] = ("centikelvin", "kelvin", "celsius")
FULL_SCALE: dict[str, int] = {"counts14": 2**14, "counts16": 2**16, "centikelvin": 2**16}
DESCRIPTION: dict[str, str] = {
    "counts14": "14-bit raw counts",
    "counts16": "16-bit raw counts",
    "centikelvin": "radiometric TLinear, 0.01 K per level",
    "kelvin": "float temperature in K",
    "celsius": "float temperature in °C",
}
CELSIUS_ZERO_K = 273.15
# Frames sampled over the training split for the stored input range (spread evenly): enough for
# stable 0.1/99.9 percentiles (5M pixels at 256x320), a fraction of a second to read.
RANGE_FRAMES = 64
RANGE_PERCENTILES = (0.1, 99.9)
# infer warns when a frame's median lies farther outside the training range than this, in units
# of the fixed normalization's input (raw levels = this * input_std * full scale: 184 counts14).
# Set from the measurement in docs/inference.md: the default sensor's indoor dark test frames lie
# 45-137 counts below the indoor (lit) training range (no loss of accuracy: no warning), the
# lepton14 night frames 226-250 below the outdoor one (AbsRel 0.30 -> 0.58) and its indoor frames
# ~1000 below (both warned). A heuristic on the level only: another gain at the same level passes.
RANGE_TOLERANCE = 0.05


def full_scale(units: str) -> int:
    """The divisor of the ``fixed`` normalization for ``units`` (:data:`FULL_SCALE`)."""
    if units not in FULL_SCALE:
        raise ValueError(f"unknown input units {units!r} (known: {', '.join(FULL_SCALE)})")
    return FULL_SCALE[units]


def to_centikelvin(frame: np.ndarray, units: FrameUnits, where: str) -> np.ndarray:
    """Float ``kelvin`` / ``celsius`` frames → uint16 centi-kelvin, rounded (0.01 K)."""
    if units not in ("kelvin", "celsius"):
        raise ValueError(f"to_centikelvin: {units!r} is not a float temperature unit")
    t = np.asarray(frame, dtype=np.float64)
    if not np.isfinite(t).all():
        raise ValueError(f"{where}: {int((~np.isfinite(t)).sum())} non-finite temperatures")
    kelvin = t + CELSIUS_ZERO_K if units == "celsius" else t
    lo, hi = float(kelvin.min()), float(kelvin.max())
    if lo <= 0 or hi * 100 > 2**16 - 1:
        other = "celsius" if units == "kelvin" else "kelvin"
        raise ValueError(
            f"{where}: temperatures {t.min():.2f}..{t.max():.2f} are not {units} "
            f"({lo:.2f}..{hi:.2f} K; expected 0 < T < 655 K): --input-units {other}?"
        )
    return np.rint(kelvin * 100.0).astype(np.uint16)


def accepted_input(
    checkpoint_units: InputUnits, normalization: InputNormalization, input_units: FrameUnits
) -> str | None:
    """None if a checkpoint of ``checkpoint_units`` and ``normalization`` can take input in
    ``input_units``; else the one-line reason and what to do."""
    if input_units == checkpoint_units or normalization == "robust":
        return None
    if checkpoint_units == "centikelvin" and input_units in TEMPERATURE_UNITS:
        return None  # an exact conversion
    scale = int(np.log2(full_scale(checkpoint_units)))
    return (
        f"the checkpoint's fixed input normalization (raw / 2^{scale}) holds for its training "
        f"camera's {checkpoint_units} ({DESCRIPTION[checkpoint_units]}) only; {input_units} input "
        f"cannot be converted to it: use a checkpoint trained with model.input_normalization: "
        f"robust, or train on this camera with model.input_units: "
        f"{'centikelvin' if input_units in TEMPERATURE_UNITS else input_units}"
    )


@dataclass(frozen=True)
class InputRange:
    """Robust statistics of the training split's raw values (``model.input_units``).

    Attributes:
        units: the convention the values are in.
        frames: how many frames they were computed on.
        low, high: the 0.1 and 99.9 percentiles over all their pixels (the training range).
        median_low, median_high: the smallest and largest frame median.
        maximum: the largest value seen.
    """

    units: str
    frames: int
    low: float
    high: float
    median_low: float
    median_high: float
    maximum: float

    def to_dict(self) -> dict[str, Any]:
        """Plain types (stored in the checkpoint, ``weights_only``-safe)."""
        return asdict(self)

    @classmethod
    def from_dict(cls, data: Any, where: str) -> InputRange:
        """Inverse of :meth:`to_dict`; ValueError naming ``where`` on a malformed entry."""
        try:
            return cls(
                units=str(data["units"]),
                frames=int(data["frames"]),
                **{k: float(data[k]) for k in ("low", "high", "median_low", "median_high")},
                maximum=float(data["maximum"]),
            )
        except (KeyError, TypeError, ValueError) as err:
            raise ValueError(f"{where}: malformed input_range entry ({err})") from None


def frame_range(frames: Sequence[np.ndarray], units: str) -> InputRange:
    """:class:`InputRange` of raw frames ``[H, W]`` (uint16)."""
    if not frames:
        raise ValueError("frame_range: no frames")
    pixels = np.concatenate([np.asarray(f).ravel() for f in frames]).astype(np.float64)
    low, high = np.percentile(pixels, RANGE_PERCENTILES)
    medians = [float(np.median(f)) for f in frames]
    return InputRange(
        units=units,
        frames=len(frames),
        low=float(low),
        high=float(high),
        median_low=min(medians),
        median_high=max(medians),
        maximum=float(pixels.max()),
    )


def training_input_range(
    lengths: Sequence[int],
    read: Callable[[int, int], np.ndarray],
    units: InputUnits,
    max_frames: int = RANGE_FRAMES,
) -> InputRange:
    """The training range of ``max_frames`` frames spread evenly over all training frames.

    Args:
        lengths: frames per training sequence.
        read: ``read(sequence, frame)`` → raw uint16 ``[H, W]``.
        units: ``model.input_units``.

    Raises:
        ValueError: values beyond what ``units`` can hold (e.g. 16-bit data trained as
            ``counts14``), naming the setting to change.
    """
    index = [(s, i) for s, n in enumerate(lengths) for i in range(n)]
    if not index:
        raise ValueError("training_input_range: no training frames")
    picks = np.linspace(0, len(index) - 1, min(max_frames, len(index))).round().astype(int)
    found = frame_range([read(*index[k]) for k in sorted(set(picks.tolist()))], units)
    if found.maximum >= full_scale(units) and units == "counts14":
        raise ValueError(
            f"training frames hold values up to {found.maximum:.0f}, beyond the 14-bit range of "
            f"model.input_units: counts14: set model.input_units: centikelvin (radiometric "
            "TLinear, 0.01 K) or counts16"
        )
    return found


class InputCheck:
    """What ``infer`` checks on each frame against the checkpoint's convention and range.

    Args:
        checkpoint_units, normalization, mean, std: the checkpoint's ``model`` params.
        input_units: what the frames are (``infer --input-units``; None = the checkpoint's).
        input_range: the stored training range (None for checkpoints written before it).
        source: the checkpoint file (named in messages).

    Raises:
        ValueError: the checkpoint cannot take ``input_units`` at all (:func:`accepted_input`).
    """

    def __init__(
        self,
        checkpoint_units: InputUnits,
        normalization: InputNormalization,
        std: float,
        input_units: FrameUnits | None,
        input_range: InputRange | None,
        source: str,
    ) -> None:
        self.checkpoint_units = checkpoint_units
        self.normalization = normalization
        self.input_units: FrameUnits = input_units or checkpoint_units
        self.explicit_units = input_units is not None
        self.range = input_range
        self.source = source
        if self.input_units not in FRAME_UNITS:
            raise ValueError(f"unknown input units {self.input_units!r}")
        reason = accepted_input(checkpoint_units, normalization, self.input_units)
        if reason is not None:
            raise ValueError(f"{source}: {reason}")
        # in raw levels of the checkpoint's units
        self.tolerance = RANGE_TOLERANCE * std * full_scale(checkpoint_units)
        self.warning: str | None = None
        self.out_of_range = 0

    def frame(self, frame: np.ndarray, where: str) -> np.ndarray:
        """Check one frame ``[H, W]`` and return it as uint16 raw values for the engine.

        Raises ValueError (one line: what is wrong, what to set) for impossible input; keeps the
        first out-of-range warning in :attr:`warning` and counts such frames.
        """
        frame = self.convert(frame, where)
        if self.range is not None and self.normalization == "fixed":
            self._check_level(frame, where)
        return frame

    def convert(self, frame: np.ndarray, where: str) -> np.ndarray:
        """The unit checks of :meth:`frame` alone (no level check, nothing counted): the frame as
        uint16 raw values, or ValueError."""
        units = self.input_units
        if units in ("kelvin", "celsius"):
            if not np.issubdtype(frame.dtype, np.floating):
                raise ValueError(
                    f"{where}: {frame.dtype} frames, but --input-units {units} means float "
                    "temperatures (integer frames: counts14, counts16 or centikelvin)"
                )
            return to_centikelvin(frame, units, where)
        if np.issubdtype(frame.dtype, np.floating):
            raise ValueError(
                f"{where}: float frames ({frame.dtype}) are temperatures, not {units} "
                f"({DESCRIPTION[units]}): pass --input-units kelvin or celsius"
            )
        if frame.dtype != np.uint16:
            raise ValueError(f"{where}: {frame.dtype} frames; expected uint16 {units}")
        top = int(frame.max())
        if units == "counts14" and top >= FULL_SCALE["counts14"]:
            # Messages stay well under stage.MAX_MESSAGE_CHARS (500) with a long path in front.
            if self.normalization == "robust":
                todo = (
                    "its robust normalization takes any: pass --input-units centikelvin or counts16"
                )
            else:
                todo = (
                    "its fixed normalization (raw / 2^14) cannot take them: use a checkpoint "
                    "trained with model.input_normalization: robust, or train on this camera "
                    "with model.input_units: centikelvin or counts16"
                )
            given = "--input-units" if self.explicit_units else "the checkpoint's model.input_units"
            raise ValueError(
                f"{where}: values up to {top} exceed the 14-bit range of counts14 ({given}); "
                f"16-bit data? (TLinear, 0.01 K, reads ~29000 at 20 °C): {todo}"
            )
        return frame

    def _check_level(self, frame: np.ndarray, where: str) -> None:
        assert self.range is not None
        r = self.range
        median = float(np.median(frame))
        below, above = r.low - median, median - r.high
        if max(below, above) <= self.tolerance:
            return
        self.out_of_range += 1
        if self.warning is not None:
            return
        side = f"{below:.0f} below" if below > 0 else f"{above:.0f} above"
        scale = int(np.log2(full_scale(self.checkpoint_units)))
        self.warning = (
            f"{where}: frame median {median:.0f} lies {side} the training input range "
            f"{r.low:.0f}-{r.high:.0f} {r.units} (0.1-99.9 % of the checkpoint's training "
            f"frames): another camera? The fixed normalization (raw / 2^{scale}) is not camera "
            "independent: use a checkpoint trained with model.input_normalization: robust, or "
            "train on this camera's data (model.input_units: its units)"
        )
