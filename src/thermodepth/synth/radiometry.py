"""Temperature → raw counts: a FLIR-style Planck-shaped camera response in the 14-bit range.

Radiometric FLIR cores (Tau 2, Boson, A-series) report the signal ``S`` of a black body at
temperature ``T`` (kelvin) as ``S = R / (exp(B / T) - F) + O`` (the "Planck constants" R, B, F, O
in the camera's metadata). B ≈ 1400–1500 K is ``c2 / λ`` for the 8–14 µm band. We choose R so
that the 14-bit range covers about 230 K (clear night sky) to 400 K (hot lamps): room-temperature
surfaces then sit near 4,100 counts with ≈ 72 counts/K, so ordinary scenery (ambient ± a few K)
occupies a few hundred of the 16,384 levels and hot objects stretch the rest (paper Fig. 3).
"""

from __future__ import annotations

import numpy as np

from thermodepth.data.layout import RAW_MAX

# Planck constants of the synthetic camera (see module docstring). O is the global offset;
# per-pixel offsets (fixed-pattern noise) and the slow drift are added by the sensor model.
PLANCK_R = 535_000.0
PLANCK_B = 1428.0
PLANCK_F = 1.0
PLANCK_O = 0.0


def temperature_to_counts(temperature: np.ndarray | float) -> np.ndarray:
    """Ideal (noise-free, unquantized) counts ``R / (exp(B / T) - F) + O`` of temperature ``T`` (K).

    Example:
        >>> float(np.round(temperature_to_counts(293.15)))
        4132.0
    """
    t = np.asarray(temperature, dtype=np.float64)
    if np.any(t <= 0):
        raise ValueError("temperature_to_counts: temperatures must be > 0 K")
    return PLANCK_R / (np.exp(PLANCK_B / t) - PLANCK_F) + PLANCK_O


def counts_to_temperature(counts: np.ndarray | float) -> np.ndarray:
    """Inverse response ``T = B / ln(R / (S - O) + F)``; counts at or below O map to NaN."""
    s = np.asarray(counts, dtype=np.float64) - PLANCK_O
    with np.errstate(divide="ignore", invalid="ignore"):
        t = PLANCK_B / np.log(PLANCK_R / s + PLANCK_F)
    return np.where(s > 0, t, np.nan)


def response_slope(temperature: np.ndarray | float) -> np.ndarray:
    """``dS/dT`` in counts per kelvin (how many counts one kelvin is worth at ``T``).

    ``d/dT [R / (e^{B/T} - F)] = R B e^{B/T} / (T^2 (e^{B/T} - F)^2)``; used to convert NETD and
    fixed-pattern amplitudes given in kelvin into counts at the sequence's ambient temperature.
    """
    t = np.asarray(temperature, dtype=np.float64)
    e = np.exp(PLANCK_B / t)
    return PLANCK_R * PLANCK_B * e / (t**2 * (e - PLANCK_F) ** 2)


def representable_range() -> tuple[float, float]:
    """Temperatures (K) at counts 0 and ``2**14 - 1``: the scene must stay inside them."""
    lo = float(counts_to_temperature(max(PLANCK_O, 0.0) + 1.0))
    hi = float(counts_to_temperature(RAW_MAX - 1))
    return lo, hi
