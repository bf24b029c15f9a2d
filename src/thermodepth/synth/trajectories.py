"""Camera trajectories as smooth functions of time: handheld (robust / unstable / aggresive,
global walk or local figure-eight) and vehicle; camera-to-world poses and per-frame speeds.

A trajectory is continuous in time, so frame ``i`` (time ``i / fps``) is the same whatever the
number of frames rendered: a shorter render is a prefix of a longer one.

Orientation: ``R = Ry(yaw) @ Rx(pitch) @ Rz(roll)`` in the world frame (y down, so yaw turns
about the vertical); columns of ``R`` are the camera's x, y, z axes in world coordinates.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from thermodepth.synth.scenes import HANDHELD_HEIGHT_M, VEHICLE_HEIGHT_M
from thermodepth.synth.sequences import SequenceSpec

# Per motion flavour: mean walking speed (m/s), yaw / pitch / roll amplitudes (deg) and yaw
# period (s), hand-shake rotation (deg) and translation (m). robust = slow and steady,
# unstable = shaky hand, aggresive = faster with larger rotations (ViViD's three handheld kinds).
# Sized so that at the default synth.fps 20 the motion between t and t ± 5 (a training group)
# stays inside the photometric loss's basin at the training resolution: robust/unstable about
# 1-2 deg and 0.1-0.15 m, aggresive about 5 deg and 0.3 m (docs/training.md, issue #6: with
# 4x these rotations at 10 fps neither the pose network nor direct pose optimisation found the
# motion, and training did not beat a constant depth).
_HANDHELD: dict[str, dict[str, float]] = {
    "robust": {
        "v": 0.6,
        "yaw": 10.0,
        "pitch": 2.0,
        "roll": 1.0,
        "yaw_period": 10.0,
        "shake_rot": 0.0,
        "shake_trans": 0.0,
    },
    "unstable": {
        "v": 0.6,
        "yaw": 12.0,
        "pitch": 3.0,
        "roll": 2.0,
        "yaw_period": 8.0,
        "shake_rot": 0.4,
        "shake_trans": 0.003,
    },
    "aggresive": {
        "v": 0.9,
        "yaw": 25.0,
        "pitch": 6.0,
        "roll": 4.0,
        "yaw_period": 6.0,
        "shake_rot": 0.3,
        "shake_trans": 0.002,
    },
}


@dataclass(frozen=True)
class Trajectory:
    """Parameters of one camera path (all drawn from the sequence's generator).

    Attributes:
        kind: ``"walk"`` (along +z), ``"local"`` (figure-eight in a small area) or ``"vehicle"``.
        start: float64 ``[3]`` position at ``t = 0``.
        v_mean, v_amp, v_period, v_phase: speed profile along the path
            ``v(t) = v_mean (1 + v_amp sin(2π t / v_period + v_phase))``.
        lateral_amp, lateral_period, lateral_phase: sideways weave (m, s or m, rad).
        radius: ``(rx, rz)`` of the figure-eight (``local``), omega its angular rate (rad/s).
        angles: float64 ``[3, 3]`` rows yaw/pitch/roll, columns amplitude (rad), period (s),
            phase (rad).
        shake: float64 ``[6, 3, 3]`` per axis (3 rotations, 3 translations) three sinusoids of
            (amplitude, frequency Hz, phase): hand tremor.
        bob: vertical walking bob amplitude (m) at 1.8 Hz.
    """

    kind: str
    start: np.ndarray
    v_mean: float
    v_amp: float
    v_period: float
    v_phase: float
    lateral_amp: float
    lateral_period: float
    lateral_phase: float
    radius: tuple[float, float]
    omega: float
    angles: np.ndarray
    shake: np.ndarray
    bob: float

    def extent(self, duration: float) -> tuple[float, float, float]:
        """``(half-width, z_min, z_max)`` the camera occupies over ``[0, duration]`` (m)."""
        t = np.linspace(0.0, duration, 400)
        c = self.positions(t)
        return float(np.max(np.abs(c[:, 0]))), float(c[:, 2].min()), float(c[:, 2].max())

    def distance(self, t: np.ndarray) -> np.ndarray:
        """Arc length along the path ``s(t)``, the integral of ``v(t)``."""
        w = 2 * np.pi / self.v_period
        return self.v_mean * (
            t - self.v_amp / w * (np.cos(w * t + self.v_phase) - np.cos(self.v_phase))
        )

    def positions(self, t: np.ndarray) -> np.ndarray:
        """Camera centres ``[N, 3]`` in world coordinates at times ``t [N]`` (s)."""
        t = np.asarray(t, dtype=np.float64)
        c = np.tile(self.start, (t.size, 1))
        if self.kind == "local":
            rx, rz = self.radius
            c[:, 0] += rx * np.sin(self.omega * t)
            c[:, 2] += 0.5 * rz * np.sin(2 * self.omega * t)
        else:
            s = self.distance(t)
            c[:, 2] += s
            # Vehicle: weave as a function of distance (lane keeping); walker: of time.
            arg = s if self.kind == "vehicle" else t
            c[:, 0] += self.lateral_amp * np.sin(
                2 * np.pi * arg / self.lateral_period + self.lateral_phase
            )
        c[:, 1] += self.bob * np.sin(2 * np.pi * 1.8 * t)
        for axis in range(3):
            c[:, axis] += _sines(self.shake[3 + axis], t)
        return c

    def rotations(self, t: np.ndarray) -> np.ndarray:
        """Camera-to-world rotations ``[N, 3, 3]`` at times ``t [N]``."""
        t = np.asarray(t, dtype=np.float64)
        ang = [
            self.angles[i, 0] * np.sin(2 * np.pi * t / self.angles[i, 1] + self.angles[i, 2])
            + _sines(self.shake[i], t)
            for i in range(3)
        ]
        yaw, pitch, roll = ang
        if self.kind == "vehicle":
            # Heading follows the path tangent: yaw = atan(dx/ds).
            s = self.distance(t)
            w = 2 * np.pi / self.lateral_period
            yaw = yaw + np.arctan(self.lateral_amp * w * np.cos(w * s + self.lateral_phase))
        return _ry(yaw) @ _rx(pitch) @ _rz(roll)

    def poses(self, t: np.ndarray) -> np.ndarray:
        """Camera-to-world ``[R | c]`` poses ``[N, 3, 4]`` at times ``t [N]``."""
        return np.concatenate([self.rotations(t), self.positions(t)[:, :, None]], axis=2)

    def speeds(self, t: np.ndarray, fps: float) -> np.ndarray:
        """Speed of each frame (m/s): distance to the previous frame's position times ``fps``.

        Frame 0 uses a virtual frame at ``-1/fps`` so that every prefix gets the same values.
        ViViD's ``avg_velocity_thermal.txt`` is this per-frame speed; extraction sums it.
        """
        t = np.asarray(t, dtype=np.float64)
        step = np.linalg.norm(self.positions(t) - self.positions(t - 1.0 / fps), axis=1)
        return step * fps


def make_trajectory(spec: SequenceSpec, rng: np.random.Generator) -> Trajectory:
    """Draw the path of a sequence from its generator (fixed draw order: determinism)."""
    u = rng.uniform
    deg = np.pi / 180.0
    if spec.scene == "outdoor":
        angles = np.array(
            [
                [0.6 * deg, u(6.0, 12.0), u(0, 2 * np.pi)],  # small steering wobble
                [0.4 * deg, u(0.7, 1.5), u(0, 2 * np.pi)],  # road bumps
                [0.3 * deg, u(1.0, 2.0), u(0, 2 * np.pi)],
            ]
        )
        return Trajectory(
            kind="vehicle",
            start=np.array([u(1.4, 1.9), -VEHICLE_HEIGHT_M, 0.0]),
            v_mean=u(3.0, 5.0),  # campus driving, 11-18 km/h: ~1 m between t and t+5 at 20 fps
            v_amp=u(0.05, 0.2),
            v_period=u(6.0, 12.0),
            v_phase=u(0, 2 * np.pi),
            lateral_amp=u(0.15, 0.5),
            lateral_period=u(40.0, 80.0),
            lateral_phase=u(0, 2 * np.pi),
            radius=(0.0, 0.0),
            omega=0.0,
            angles=angles,
            shake=_shake(rng, 0.05 * deg, 0.002, (8.0, 15.0)),
            bob=0.0,
        )
    f = _HANDHELD[spec.motion]
    angles = np.array(
        [
            [f["yaw"] * deg * u(0.8, 1.2), f["yaw_period"] * u(0.8, 1.2), u(0, 2 * np.pi)],
            [f["pitch"] * deg * u(0.8, 1.2), f["yaw_period"] * u(0.5, 0.9), u(0, 2 * np.pi)],
            [f["roll"] * deg * u(0.8, 1.2), f["yaw_period"] * u(0.6, 1.1), u(0, 2 * np.pi)],
        ]
    )
    shake = _shake(rng, f["shake_rot"] * deg, f["shake_trans"], (1.5, 4.5))
    local = spec.local
    # local: a figure-eight of about a metre; its mean speed matches the flavour's walk.
    rx = u(0.5, 0.7) * (1.3 if spec.motion == "aggresive" else 1.0)
    return Trajectory(
        kind="local" if local else "walk",
        start=np.array([u(-0.3, 0.3), -HANDHELD_HEIGHT_M, u(0.0, 1.0)]),
        v_mean=f["v"] * u(0.85, 1.15),
        v_amp=u(0.3, 0.5),
        v_period=u(4.0, 8.0),
        v_phase=u(0, 2 * np.pi),
        lateral_amp=u(0.1, 0.4),
        lateral_period=u(6.0, 12.0),
        lateral_phase=u(0, 2 * np.pi),
        radius=(rx, 0.7 * rx),
        omega=f["v"] / (1.2 * rx),
        angles=angles,
        shake=shake,
        bob=0.006 if spec.motion != "robust" else 0.003,
    )


def _shake(
    rng: np.random.Generator, rot: float, trans: float, freq: tuple[float, float]
) -> np.ndarray:
    """``[6, 3, 3]`` (axis, sinusoid, (amplitude, frequency, phase)) hand tremor."""
    out = np.zeros((6, 3, 3))
    amp = np.array([rot] * 3 + [trans] * 3)
    out[:, :, 0] = amp[:, None] * rng.uniform(0.5, 1.0, (6, 3)) / np.sqrt(3)
    out[:, :, 1] = rng.uniform(*freq, (6, 3))
    out[:, :, 2] = rng.uniform(0, 2 * np.pi, (6, 3))
    return out


def _sines(params: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Sum of sinusoids ``Σ a sin(2π f t + φ)`` for ``params [K, 3]`` rows (a, f, φ)."""
    a, f, p = params[:, 0:1], params[:, 1:2], params[:, 2:3]
    return np.sum(a * np.sin(2 * np.pi * f * t[None, :] + p), axis=0)


def _rx(a: np.ndarray) -> np.ndarray:
    c, s, o, z = np.cos(a), np.sin(a), np.ones_like(a), np.zeros_like(a)
    return np.stack([o, z, z, z, c, -s, z, s, c], axis=-1).reshape(-1, 3, 3)


def _ry(a: np.ndarray) -> np.ndarray:
    c, s, o, z = np.cos(a), np.sin(a), np.ones_like(a), np.zeros_like(a)
    return np.stack([c, z, s, z, o, z, -s, z, c], axis=-1).reshape(-1, 3, 3)


def _rz(a: np.ndarray) -> np.ndarray:
    c, s, o, z = np.cos(a), np.sin(a), np.ones_like(a), np.zeros_like(a)
    return np.stack([c, -s, z, s, c, z, z, z, o], axis=-1).reshape(-1, 3, 3)
