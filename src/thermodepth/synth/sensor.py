"""Microbolometer sensor model: optics blur, fixed-pattern noise, slow offset drift, temporal
noise (NETD), quantization to the response's output word (14 bits by default; ``synth.sensor``).

Amplitudes are specified in kelvin at the sequence's ambient temperature and converted to
raw units with the response slope there (:func:`radiometry.response_slope`), as a camera's NETD
spec is; every response therefore draws the same random numbers, scaled by its own slope.
Fixed pattern and drift belong to one sequence (the camera's state after its last
non-uniformity correction); temporal noise is drawn per frame from a per-frame generator, so
any frame can be reproduced alone.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from thermodepth.synth.radiometry import (
    DEFAULT_RESPONSE,
    Response,
    response_slope,
    temperature_to_counts,
)

# Residual non-uniformity after the camera's flat-field correction, relative to NETD: per-pixel
# offsets, column offsets (readout stripes) and a small gain spread. Drift: a slow offset wander
# of a few tenths of a kelvin over a minute (sensor self-heating), the reason FLIR cores re-run FFC.
FPN_PIXEL_NETD = 0.6
FPN_COLUMN_NETD = 0.4
FPN_GAIN_STD = 1e-3
DRIFT_K = 0.3
DRIFT_PERIOD_S = (40.0, 90.0)


@dataclass(frozen=True)
class Sensor:
    """The fixed part of a sequence's sensor state.

    Attributes:
        offset: float32 ``[H, W]`` fixed-pattern offsets (counts).
        gain: float32 ``[H, W]`` fixed-pattern gains (≈ 1), acting on the signal relative to
            ``reference`` (the flat-field level at the last correction, ambient counts).
        reference: counts of the ambient temperature.
        noise_std: temporal noise standard deviation (counts) = NETD × dS/dT at ambient.
        drift: ``(amplitude counts, period s, phase rad, slope counts/s)``.
        blur_sigma: Gaussian PSF standard deviation (pixels); 0 = none.
        max_value: the largest raw value the output word holds (``2**bits - 1``).
    """

    offset: np.ndarray
    gain: np.ndarray
    reference: float
    noise_std: float
    drift: tuple[float, float, float, float]
    blur_sigma: float
    max_value: int


def make_sensor(
    rng: np.random.Generator,
    shape: tuple[int, int],
    ambient: float,
    netd: float,
    blur_sigma: float,
    response: Response = DEFAULT_RESPONSE,
) -> Sensor:
    """Draw a sequence's fixed pattern and drift; amplitudes scale with NETD (kelvin), converted
    to ``response``'s raw units at ``ambient``."""
    h, w = shape
    slope = float(response_slope(ambient, response))
    offset = rng.normal(0.0, FPN_PIXEL_NETD * netd * slope, (h, w))
    offset += rng.normal(0.0, FPN_COLUMN_NETD * netd * slope, (1, w))
    gain = 1.0 + rng.normal(0.0, FPN_GAIN_STD, (h, w))
    drift = (
        DRIFT_K * slope * rng.uniform(0.5, 1.0),
        rng.uniform(*DRIFT_PERIOD_S),
        rng.uniform(0.0, 2 * np.pi),
        rng.uniform(-1.0, 1.0) * 0.005 * slope,
    )
    reference = float(temperature_to_counts(ambient, response))
    return Sensor(
        offset.astype(np.float32),
        gain.astype(np.float32),
        reference,
        netd * slope,
        drift,
        blur_sigma,
        response.max_value,
    )


def drift_at(sensor: Sensor, t: float) -> float:
    """Offset drift (counts) at time ``t`` (s); zero at ``t = 0``."""
    amp, period, phase, slope = sensor.drift
    return amp * (np.sin(2 * np.pi * t / period + phase) - np.sin(phase)) + slope * t


def expose(counts: np.ndarray, sensor: Sensor, t: float, rng: np.random.Generator) -> np.ndarray:
    """Ideal counts ``[H, W]`` → the raw frame the camera writes (uint16 ``[H, W]``).

    Order as in the device: optics blur the irradiance (a linear operation, so applying it to
    counts that are affine in radiance is equivalent), the detector adds gain/offset pattern,
    drift and temporal noise, the ADC rounds and clips to the output word (``max_value``; 14
    bits by default). For the linear TLinear response the blur acts on temperature instead of
    radiance: a small difference at the edges of hot objects, irrelevant for what it is used for
    (a camera with other units than training).
    """
    if counts.shape != sensor.offset.shape:
        raise ValueError(f"expose: counts {counts.shape} vs sensor {sensor.offset.shape}")
    img: np.ndarray = counts.astype(np.float32)
    if sensor.blur_sigma > 0:
        img = cv2.GaussianBlur(img, (0, 0), sensor.blur_sigma, borderType=cv2.BORDER_REFLECT)
    # A flat-field correction at the ambient level zeroes the gain error there; away from it
    # (hot objects) the residual gain spread shows as a faint pattern.
    ref = np.float32(sensor.reference)
    img = (img - ref) * sensor.gain + ref + sensor.offset + np.float32(drift_at(sensor, t))
    img += rng.normal(0.0, sensor.noise_std, img.shape).astype(np.float32)
    return np.clip(np.rint(img), 0, sensor.max_value).astype(np.uint16)
