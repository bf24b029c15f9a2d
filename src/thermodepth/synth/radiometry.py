"""Temperature → raw values: the camera responses of the synthetic sensor (``synth.sensor``).

Radiometric FLIR cores (Tau 2, Boson, A-series) report the signal ``S`` of a black body at
temperature ``T`` (kelvin) as ``S = R / (exp(B / T) - F) + O`` (the "Planck constants" R, B, F, O
in the camera's metadata). B ≈ 1400–1500 K is ``c2 / λ`` for the 8–14 µm band.

Responses (:data:`RESPONSES`, selected by ``synth.sensor``; the default is the one all results
so far were measured with):

* ``flir14`` (default): R chosen so that the 14-bit range covers about 230 K (clear night sky)
  to 400 K (hot lamps): room-temperature surfaces sit near 4,100 counts with ≈ 70 counts/K, so
  ordinary scenery (ambient ± a few K) occupies a few hundred of the 16,384 levels and hot
  objects stretch the rest (paper Fig. 3). Values in ``counts14`` (``model.input_units``).
* ``lepton14``: another 14-bit core with another gain and offset, like a FLIR Lepton 3's raw
  output (a real recording sits near 2900–3300 counts for a room): 0.4× the gain (≈ 28
  counts/K at 293 K) and an offset of 1,450 counts, ≈ 3,100 counts at 20 °C. ``counts14``.
* ``tlinear16``: radiometric "TLinear" output of a Lepton 3.5 / Boson in radiometric mode:
  16-bit values linear in temperature, 0.01 K per level (``S = 100 T``, 29,315 at 20 °C, 100
  levels per kelvin everywhere). ``centikelvin``.

Amplitudes of the sensor model (NETD, fixed pattern, drift) are in kelvin and converted with
:func:`response_slope`, so the three responses see the same noise realization, scaled.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from thermodepth.data.layout import RAW_BITS
from thermodepth.params import SensorResponseName

# Planck constants of the default synthetic camera (see module docstring). O is the global
# offset; per-pixel offsets (fixed-pattern noise) and the slow drift are added by the sensor model.
PLANCK_R = 535_000.0
PLANCK_B = 1428.0
PLANCK_F = 1.0
PLANCK_O = 0.0


@dataclass(frozen=True)
class Response:
    """A camera's response ``T (K) → S`` and its output format.

    ``kind`` ``planck``: ``S = r / (exp(b / T) - f) + o``; ``linear``: ``S = r * T + o``
    (``b``, ``f`` unused). ``bits``: the ADC / output word (values are clipped to
    ``[0, 2**bits - 1]``); ``units``: the ``model.input_units`` convention of its values.
    """

    name: str
    kind: Literal["planck", "linear"]
    r: float
    b: float
    f: float
    o: float
    bits: int
    units: Literal["counts14", "counts16", "centikelvin"]

    @property
    def max_value(self) -> int:
        """The largest value the output word holds (``2**bits - 1``)."""
        return int(2**self.bits - 1)


RESPONSES: dict[str, Response] = {
    "flir14": Response(
        "flir14", "planck", PLANCK_R, PLANCK_B, PLANCK_F, PLANCK_O, RAW_BITS, "counts14"
    ),
    # 0.4x the gain, +1450 counts: ~3100 counts at 20 °C, ~28 counts/K (a Lepton 3 room recording
    # sits near 2900-3300 counts).
    "lepton14": Response(
        "lepton14", "planck", 0.4 * PLANCK_R, PLANCK_B, PLANCK_F, 1450.0, RAW_BITS, "counts14"
    ),
    # TLinear: 0.01 K per level, 16-bit.
    "tlinear16": Response("tlinear16", "linear", 100.0, 0.0, 0.0, 0.0, 16, "centikelvin"),
}
DEFAULT_RESPONSE = RESPONSES["flir14"]


def get_response(name: SensorResponseName | str) -> Response:
    """The response called ``name`` (``synth.sensor``); ValueError naming the choices."""
    if name not in RESPONSES:
        raise ValueError(f"unknown synth.sensor {name!r} (known: {', '.join(RESPONSES)})")
    return RESPONSES[name]


def temperature_to_counts(
    temperature: np.ndarray | float, response: Response = DEFAULT_RESPONSE
) -> np.ndarray:
    """Ideal (noise-free, unquantized) raw value of temperature ``T`` (K).

    Example:
        >>> float(np.round(temperature_to_counts(293.15)))
        4132.0
        >>> float(np.round(temperature_to_counts(293.15, RESPONSES["tlinear16"])))
        29315.0
    """
    t = np.asarray(temperature, dtype=np.float64)
    if np.any(t <= 0):
        raise ValueError("temperature_to_counts: temperatures must be > 0 K")
    if response.kind == "linear":
        return response.r * t + response.o
    return response.r / (np.exp(response.b / t) - response.f) + response.o


def counts_to_temperature(
    counts: np.ndarray | float, response: Response = DEFAULT_RESPONSE
) -> np.ndarray:
    """Inverse response (Planck: ``T = B / ln(R / (S - O) + F)``); values at or below O map to
    NaN."""
    s = np.asarray(counts, dtype=np.float64) - response.o
    if response.kind == "linear":
        return np.where(s > 0, s / response.r, np.nan)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = response.b / np.log(response.r / s + response.f)
    return np.where(s > 0, t, np.nan)


def response_slope(
    temperature: np.ndarray | float, response: Response = DEFAULT_RESPONSE
) -> np.ndarray:
    """``dS/dT`` in raw units per kelvin (how many levels one kelvin is worth at ``T``).

    Planck: ``d/dT [R / (e^{B/T} - F)] = R B e^{B/T} / (T^2 (e^{B/T} - F)^2)``; linear: ``R``.
    Used to convert NETD and fixed-pattern amplitudes given in kelvin into raw units at the
    sequence's ambient temperature.
    """
    t = np.asarray(temperature, dtype=np.float64)
    if response.kind == "linear":
        return np.full_like(t, response.r)
    e = np.exp(response.b / t)
    return response.r * response.b * e / (t**2 * (e - response.f) ** 2)


def representable_range(response: Response = DEFAULT_RESPONSE) -> tuple[float, float]:
    """Temperatures (K) at the lowest and highest value of the output word: the scene must
    stay inside them."""
    lo = float(counts_to_temperature(max(response.o, 0.0) + 1.0, response))
    hi = float(counts_to_temperature(response.max_value, response))
    return lo, hi
