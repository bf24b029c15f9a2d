"""Camera trajectories as smooth functions of time: handheld (robust / unstable / aggresive,
global walk or local figure-eight) and vehicle; camera-to-world poses and per-frame speeds.

A trajectory is continuous in time, so frame ``i`` (time ``i / fps``) is the same whatever the
number of frames rendered: a shorter render is a prefix of a longer one.

Orientation: ``R = Ry(yaw) @ Rx(pitch) @ Rz(roll)`` in the world frame (y down, so yaw turns
about the vertical); columns of ``R`` are the camera's x, y, z axes in world coordinates.

Two families, one per ``synth.layout``:

- :class:`Trajectory` (``unseen_rooms``): closed-form paths (a walk along ``+z``, a figure-eight,
  a straight drive) that the per-sequence room or street is built around.
- :class:`SampledTrajectory` (``shared_space``): paths planned through the dataset's shared space
  (:mod:`thermodepth.synth.spaces`): walks between places of the space's roadmap, with turns,
  slow parts and new headings, never closer than ``navigation.CLEARANCE_M`` to any obstacle;
  local motion around one spot whose heading turns now and then; drives along the street's
  lanes in either direction with slow parts. The per-flavour walking speeds, head-turn (yaw /
  pitch / roll) amplitudes, hand shake and lateral weave are the same draws as the closed-form
  family; turning along the path adds at most ``turn_rate`` (deg/s) of yaw.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from thermodepth.synth import navigation as nav
from thermodepth.synth.scenes import HANDHELD_HEIGHT_M, VEHICLE_HEIGHT_M
from thermodepth.synth.sequences import SequenceSpec
from thermodepth.synth.spaces import VEHICLE_V_MAX, IndoorSpace, StreetRoute

# Per motion flavour: mean walking speed (m/s), yaw / pitch / roll amplitudes (deg) and yaw
# period (s), hand-shake rotation (deg) and translation (m). robust = slow and steady,
# unstable = shaky hand, aggresive = faster with larger rotations (ViViD's three handheld kinds).
# Sized so that at the default synth.fps 20 the motion between t and t ± 5 (a training group)
# stays inside the photometric loss's basin at the training resolution: robust/unstable about
# 1-2 deg and 0.1-0.15 m, aggresive about 5 deg and 0.3 m (docs/training.md: with
# 4x these rotations at 10 fps neither the pose network nor direct pose optimisation found the
# motion, and training did not beat a constant depth).
# ``turn_rate`` (deg/s, shared_space only): how fast a walk's path may turn (the sway above comes
# on top); the walker slows down in tight turns rather than turning faster. Turning ~90 deg takes
# 6 s (robust), 5 s (unstable) or 3 s (aggresive).
_HANDHELD: dict[str, dict[str, float]] = {
    "robust": {
        "v": 0.6,
        "yaw": 10.0,
        "pitch": 2.0,
        "roll": 1.0,
        "yaw_period": 10.0,
        "shake_rot": 0.0,
        "shake_trans": 0.0,
        "turn_rate": 20.0,
        "turn_radius": 1.0,
    },
    "unstable": {
        "v": 0.6,
        "yaw": 12.0,
        "pitch": 3.0,
        "roll": 2.0,
        "yaw_period": 8.0,
        "shake_rot": 0.4,
        "shake_trans": 0.003,
        "turn_rate": 22.0,
        "turn_radius": 1.0,
    },
    "aggresive": {
        "v": 0.9,
        "yaw": 25.0,
        "pitch": 6.0,
        "roll": 4.0,
        "yaw_period": 6.0,
        "shake_rot": 0.3,
        "shake_trans": 0.002,
        "turn_rate": 30.0,
        "turn_radius": 1.5,
    },
}


class _Motion:
    """Poses and per-frame speeds of a camera path given its ``positions`` and ``rotations``."""

    def positions(self, t: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def rotations(self, t: np.ndarray) -> np.ndarray:
        raise NotImplementedError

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


@dataclass(frozen=True)
class Trajectory(_Motion):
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
        _add_jitter(c, t, self.bob, self.shake)
        return c

    def rotations(self, t: np.ndarray) -> np.ndarray:
        """Camera-to-world rotations ``[N, 3, 3]`` at times ``t [N]``."""
        t = np.asarray(t, dtype=np.float64)
        yaw, pitch, roll = _sway(self.angles, self.shake, t)
        if self.kind == "vehicle":
            # Heading follows the path tangent: yaw = atan(dx/ds).
            s = self.distance(t)
            w = 2 * np.pi / self.lateral_period
            yaw = yaw + np.arctan(self.lateral_amp * w * np.cos(w * s + self.lateral_phase))
        return _ry(yaw) @ _rx(pitch) @ _rz(roll)


def make_trajectory(spec: SequenceSpec, rng: np.random.Generator) -> Trajectory:
    """Draw the path of a sequence from its generator (fixed draw order: determinism)."""
    u = rng.uniform
    deg = np.pi / 180.0
    if spec.scene == "outdoor":
        angles = _vehicle_angles(rng)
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
    angles, shake = _handheld_sway(f, rng)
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


@dataclass(frozen=True)
class SampledTrajectory(_Motion):
    """A camera path planned through a shared space, sampled every ``navigation.TIME_STEP_S``.

    Attributes:
        kind: ``"walk"``, ``"local"`` or ``"vehicle"``.
        t0: time (s) of the first sample (before 0: frame 0's speed looks back one frame).
        x, z: float64 ``[T]`` plan-view position (m), weave included.
        heading: float64 ``[T]`` unwrapped yaw (rad) of the path (sway not included).
        height: camera height above the floor (m).
        angles, shake, bob: the head-turn sinusoids, shake and bob, as in :class:`Trajectory`.
    """

    kind: str
    t0: float
    x: np.ndarray
    z: np.ndarray
    heading: np.ndarray
    height: float
    angles: np.ndarray
    shake: np.ndarray
    bob: float

    @property
    def times(self) -> np.ndarray:
        """float64 ``[T]`` sample times (s)."""
        return self.t0 + np.arange(self.x.size) * nav.TIME_STEP_S

    def positions(self, t: np.ndarray) -> np.ndarray:
        """Camera centres ``[N, 3]`` in world coordinates at times ``t [N]`` (s)."""
        t = np.asarray(t, dtype=np.float64)
        grid = self.times
        if t.size and (t.min() < grid[0] or t.max() > grid[-1]):
            raise ValueError("SampledTrajectory: time outside the planned interval")
        y = np.full(t.size, -self.height)
        c = np.stack([np.interp(t, grid, self.x), y, np.interp(t, grid, self.z)], axis=1)
        _add_jitter(c, t, self.bob, self.shake)
        return c

    def rotations(self, t: np.ndarray) -> np.ndarray:
        """Camera-to-world rotations ``[N, 3, 3]`` at times ``t [N]``."""
        t = np.asarray(t, dtype=np.float64)
        yaw, pitch, roll = _sway(self.angles, self.shake, t)
        yaw = yaw + np.interp(t, self.times, self.heading)
        return _ry(yaw) @ _rx(pitch) @ _rz(roll)


# Planned interval: from 1 s before frame 0 to 1 s after the last frame.
_PLAN_MARGIN_S = 1.0
# Walking: braking/speeding up in turns (m/s^2); goals at least this far along the roadmap (m);
# the largest turn from one goal's path into the next one's (deg; more: a U-turn on the spot).
_WALK_ACCEL = 0.5
# A car braking before and speeding up after a turn at the crossing (m/s^2).
_CAR_ACCEL = 1.0
_MIN_GOAL_M = 5.0
_MAX_GOAL_TURN_DEG = 100.0


def route_travel(duration: float) -> float:
    """The farthest (m) a car drives in a plan of ``duration`` seconds (the street's need)."""
    return VEHICLE_V_MAX * (duration + 2 * _PLAN_MARGIN_S)


def make_shared_trajectory(
    spec: SequenceSpec,
    rng: np.random.Generator,
    space: IndoorSpace | StreetRoute,
    duration: float,
) -> SampledTrajectory:
    """Plan the path of a sequence through the dataset's shared space (fixed draw order).

    Args:
        spec: the sequence (motion flavour, ``local``).
        rng: the sequence's trajectory generator.
        space: the scene type's :class:`IndoorSpace` or :class:`StreetRoute`.
        duration: seconds to plan from frame 0 (the sequence's last frame time or more).
    """
    t = np.arange(-_PLAN_MARGIN_S, duration + _PLAN_MARGIN_S, nav.TIME_STEP_S)
    # Draws whose number grows with the duration (slow parts, turns, goals) come from their own
    # streams, so that a longer plan keeps every other draw: its beginning is the shorter plan.
    pace, route = (np.random.default_rng(x) for x in rng.integers(2**63, size=2))
    if spec.scene == "outdoor":
        if not isinstance(space, StreetRoute):
            raise TypeError("an outdoor sequence needs a StreetRoute")
        if space.crossing_z is not None:
            return _drive_through_crossing(rng, pace, space, t)
        return _drive(rng, pace, space, t)
    if not isinstance(space, IndoorSpace):
        raise TypeError("an indoor sequence needs an IndoorSpace")
    u = rng.uniform
    f = _HANDHELD[spec.motion]
    angles, shake = _handheld_sway(f, rng)
    bob = 0.006 if spec.motion != "robust" else 0.003
    turn_rate = np.deg2rad(f["turn_rate"])
    env = _slow_parts(pace, t, depth=(0.3, 0.75), width=(1.5, 4.0), gap=(8.0, 20.0))
    if spec.local:
        # A figure-eight of about a metre around one spot (as the closed-form local motion),
        # at a pace that slows now and then; the heading turns to new directions in between.
        rx = u(0.5, 0.7) * (1.3 if spec.motion == "aggresive" else 1.0)
        rz = 0.7 * rx
        omega = f["v"] / (1.2 * rx)
        theta0 = u(0, 2 * np.pi)
        reach = max(rx, 0.5 * rz) + 0.05
        cells = np.argwhere(space.free.clearance >= nav.CLEARANCE_M + reach)
        iz, ix = cells[int(rng.integers(len(cells)))]
        cx = space.free.origin[0] + ix * space.free.cell
        cz = space.free.origin[1] + iz * space.free.cell
        heading = _heading_schedule(route, t, turn_rate)
        theta = theta0 + omega * np.cumsum(env) * nav.TIME_STEP_S
        ox, oz = rx * np.sin(theta), 0.5 * rz * np.sin(2 * theta)
        x = cx + ox * np.cos(heading) + oz * np.sin(heading)
        z = cz - ox * np.sin(heading) + oz * np.cos(heading)
        return SampledTrajectory(
            "local", t[0], x, z, heading, HANDHELD_HEIGHT_M, angles, shake, bob
        )
    v_mean = f["v"] * u(0.85, 1.15)
    v_amp, v_period, v_phase = u(0.3, 0.5), u(4.0, 8.0), u(0, 2 * np.pi)
    lateral = (u(0.1, nav.MAX_WEAVE_M), u(6.0, 12.0), u(0, 2 * np.pi))
    v_target = v_mean * (1 + v_amp * np.sin(2 * np.pi * t / v_period + v_phase)) * env
    reach = float(np.sum(v_target) * nav.TIME_STEP_S) + 10.0  # the farthest it can get, + spare
    waypoints = _wander(space, route, reach)
    path = nav.fillet_path(space.free, waypoints, f["turn_radius"], space.roads.margin)
    s = nav.time_along_path(path, v_target, turn_rate, _WALK_ACCEL)
    heading = np.interp(s, path.s, path.heading)
    weave = lateral[0] * np.sin(2 * np.pi * t / lateral[1] + lateral[2])
    x = np.interp(s, path.s, path.x) + weave * np.cos(heading)
    z = np.interp(s, path.s, path.z) - weave * np.sin(heading)
    return SampledTrajectory("walk", t[0], x, z, heading, HANDHELD_HEIGHT_M, angles, shake, bob)


def _drive(
    rng: np.random.Generator, pace: np.random.Generator, route: StreetRoute, t: np.ndarray
) -> SampledTrajectory:
    """A car on the street's right-hand lane towards ``+z`` or ``−z``, weaving a little within
    its lane, at campus speed with slow parts (crossings, speed bumps)."""
    u = rng.uniform
    deg = np.pi / 180.0
    angles = _vehicle_angles(rng)
    direction = 1 if u() < 0.5 else -1
    lane = direction * u(1.5, 1.9)  # keep right: +x going +z, −x going −z
    start = u(*route.start_window(direction))
    v_mean, v_amp = u(3.0, 5.0), u(0.05, 0.2)  # 11-18 km/h: ~1 m between t and t+5 at 20 fps
    v_period, v_phase = u(6.0, 12.0), u(0, 2 * np.pi)
    lateral = (u(0.15, 0.5), u(40.0, 80.0), u(0, 2 * np.pi))
    shake = _shake(rng, 0.05 * deg, 0.002, (8.0, 15.0))
    env = _slow_parts(pace, t, depth=(0.3, 0.6), width=(3.0, 8.0), gap=(8.0, 20.0))
    v_target = v_mean * (1 + v_amp * np.sin(2 * np.pi * t / v_period + v_phase)) * env
    heading = 0.0 if direction > 0 else np.pi
    if route_travel(t[-1] - t[0] - 2 * _PLAN_MARGIN_S) > route.travel:
        raise ValueError("street route too short for the planned drive")
    path = nav.straight_path(np.array([lane, start]), heading, route.travel + 20.0, lateral)
    s = nav.time_along_path(path, v_target, np.inf, 1.0)
    return SampledTrajectory(
        "vehicle",
        t[0],
        np.interp(s, path.s, path.x),
        np.interp(s, path.s, path.z),
        np.interp(s, path.s, path.heading),
        VEHICLE_HEIGHT_M,
        angles,
        shake,
        0.0,
    )


def _drive_through_crossing(
    rng: np.random.Generator, pace: np.random.Generator, route: StreetRoute, t: np.ndarray
) -> SampledTrajectory:
    """A car on the main street's right-hand lane towards ``+z`` or ``−z`` that turns left or
    right at the crossing into the cross street's right-hand lane (``synth.street: crossing``).

    The turn is a circular arc (right 6–9 m, left 9–13 m radius: the inner and the outer corner
    of the crossing); the car slows down so that its heading turns at most 15–20°/s (what a
    car turning at an intersection does; v = rate · radius: 1.6–3.2 m/s on a right turn,
    2.4–4.5 m/s on a left one), braking and speeding up at 1 m/s². It reaches the crossing
    after 30–55 % of its plan, weaves a little within its lane, and has the straight drive's
    speed profile, slow parts, steering wobble, road bumps and shake otherwise.
    """
    u = rng.uniform
    deg = np.pi / 180.0
    if route.crossing_z is None:
        raise ValueError("_drive_through_crossing needs a street with a crossing")
    angles = _vehicle_angles(rng)
    direction = 1 if u() < 0.5 else -1
    right = u() < 0.5
    lane, lane_out = u(1.5, 1.9), u(1.5, 1.9)
    v_mean, v_amp = u(3.0, 5.0), u(0.05, 0.2)
    v_period, v_phase = u(6.0, 12.0), u(0, 2 * np.pi)
    lateral = (u(0.15, 0.5), u(40.0, 80.0), u(0, 2 * np.pi))
    radius = u(6.0, 9.0) if right else u(9.0, 13.0)
    turn_rate = u(15.0, 20.0) * deg
    share = u(0.3, 0.55)
    shake = _shake(rng, 0.05 * deg, 0.002, (8.0, 15.0))
    env = _slow_parts(pace, t, depth=(0.3, 0.6), width=(3.0, 8.0), gap=(8.0, 20.0))
    v_target = v_mean * (1 + v_amp * np.sin(2 * np.pi * t / v_period + v_phase)) * env
    if route_travel(t[-1] - t[0] - 2 * _PLAN_MARGIN_S) > route.travel:
        raise ValueError("street route too short for the planned drive")
    # Planned towards +z (keep right: x = +lane), then turned by 180° about the crossing's
    # centre for a drive towards −z. Right turn: into the lane towards +x, at z = zc − lane_out.
    zc = route.crossing_z
    exit_z = zc - lane_out if right else zc + lane_out
    approach = share * float(np.sum(v_target)) * nav.TIME_STEP_S
    far = route.travel + 20.0
    waypoints = np.array(
        [[lane, exit_z - approach], [lane, exit_z], [far if right else -far, exit_z]]
    )
    path = nav.fillet_path(None, waypoints, radius, 0.0)
    s = nav.time_along_path(path, v_target, turn_rate, _CAR_ACCEL)
    x, z, heading = nav.lane_weave(
        s,
        np.interp(s, path.s, path.x),
        np.interp(s, path.s, path.z),
        np.interp(s, path.s, path.heading),
        lateral,
    )
    if direction < 0:
        x, z, heading = -x, 2 * zc - z, heading + np.pi
    return SampledTrajectory("vehicle", t[0], x, z, heading, VEHICLE_HEIGHT_M, angles, shake, 0.0)


def _slow_parts(
    rng: np.random.Generator,
    t: np.ndarray,
    depth: tuple[float, float],
    width: tuple[float, float],
    gap: tuple[float, float],
) -> np.ndarray:
    """Speed factor ``[T]`` at times ``t``: 1 with smooth dips (raised cosine, ``depth`` of the
    speed, ``width`` seconds) every ``gap`` seconds — slowing down, almost stopping, going on."""
    env = np.ones_like(t)
    start = t[0] + 0.5 * rng.uniform(*gap)
    while start < t[-1]:
        d, w = rng.uniform(*depth), rng.uniform(*width)
        m = (t >= start) & (t < start + w)
        env[m] -= d * 0.5 * (1 - np.cos(2 * np.pi * (t[m] - start) / w))
        start += w + rng.uniform(*gap)
    return env


def _heading_schedule(rng: np.random.Generator, t: np.ndarray, turn_rate: float) -> np.ndarray:
    """Heading ``[T]`` (rad) that holds for 4-12 s, then turns by 30-100 deg either way with a
    raised-cosine rate profile peaking at ``turn_rate`` (rad/s), and so on."""
    heading = np.full_like(t, rng.uniform(0, 2 * np.pi))
    start = t[0] + rng.uniform(2.0, 8.0)
    while start < t[-1]:
        turn = rng.choice([-1.0, 1.0]) * np.deg2rad(rng.uniform(30.0, 100.0))
        span = abs(turn) * np.pi / (2 * turn_rate)
        ramp = np.clip((t - start) / span, 0.0, 1.0)
        heading += turn * 0.5 * (1 - np.cos(np.pi * ramp))
        start += span + rng.uniform(4.0, 12.0)
    return heading


def _wander(space: IndoorSpace, rng: np.random.Generator, length: float) -> np.ndarray:
    """Waypoints ``[K, 2]`` of a walk of at least ``length`` metres: from a random place of the
    roadmap to goal after goal (each at least ``_MIN_GOAL_M`` away, reached by the shortest
    roadmap route with the corners cut where the line stays clear), preferring goals whose
    route does not turn back by more than ``_MAX_GOAL_TURN_DEG``."""
    roads, free = space.roads, space.free
    n = len(roads.nodes)
    cur = int(rng.integers(n))
    points = [roads.nodes[cur]]
    total, heading = 0.0, None
    while total < length:
        best: tuple[float, int, np.ndarray] | None = None
        for j in rng.permutation(n):
            if not np.isfinite(roads.dist[cur, j]) or roads.dist[cur, j] < _MIN_GOAL_M:
                continue
            leg = nav.pull_string(free, roads.nodes[roads.route(cur, int(j))], roads.margin)
            d = leg[1] - leg[0]
            turn = 0.0 if heading is None else abs(nav.wrap_angle(np.arctan2(d[0], d[1]) - heading))
            if best is None or turn < best[0]:
                best = (turn, int(j), leg)
            if turn <= np.deg2rad(_MAX_GOAL_TURN_DEG):
                break
        if best is None:
            raise ValueError("indoor space: no goal reachable from a roadmap place")
        _, cur, leg = best
        points.extend(leg[1:])
        total += float(np.sum(np.linalg.norm(np.diff(leg, axis=0), axis=1)))
        d = leg[-1] - leg[-2]
        heading = float(np.arctan2(d[0], d[1]))
    return np.array(points)


def _vehicle_angles(rng: np.random.Generator) -> np.ndarray:
    """``[3, 3]`` yaw/pitch/roll sinusoids of a car: steering wobble and road bumps."""
    u = rng.uniform
    deg = np.pi / 180.0
    return np.array(
        [
            [0.6 * deg, u(6.0, 12.0), u(0, 2 * np.pi)],  # small steering wobble
            [0.4 * deg, u(0.7, 1.5), u(0, 2 * np.pi)],  # road bumps
            [0.3 * deg, u(1.0, 2.0), u(0, 2 * np.pi)],
        ]
    )


def _handheld_sway(f: dict[str, float], rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Head-turn sinusoids ``[3, 3]`` and hand shake ``[6, 3, 3]`` of a handheld flavour."""
    u = rng.uniform
    deg = np.pi / 180.0
    angles = np.array(
        [
            [f["yaw"] * deg * u(0.8, 1.2), f["yaw_period"] * u(0.8, 1.2), u(0, 2 * np.pi)],
            [f["pitch"] * deg * u(0.8, 1.2), f["yaw_period"] * u(0.5, 0.9), u(0, 2 * np.pi)],
            [f["roll"] * deg * u(0.8, 1.2), f["yaw_period"] * u(0.6, 1.1), u(0, 2 * np.pi)],
        ]
    )
    shake = _shake(rng, f["shake_rot"] * deg, f["shake_trans"], (1.5, 4.5))
    return angles, shake


def _sway(angles: np.ndarray, shake: np.ndarray, t: np.ndarray) -> list[np.ndarray]:
    """Yaw, pitch and roll (rad) of the head-turn sinusoids plus the shake, at times ``t``."""
    return [
        angles[i, 0] * np.sin(2 * np.pi * t / angles[i, 1] + angles[i, 2]) + _sines(shake[i], t)
        for i in range(3)
    ]


def _add_jitter(c: np.ndarray, t: np.ndarray, bob: float, shake: np.ndarray) -> None:
    """Add the walking bob (1.8 Hz, vertical) and the shake translations to centres ``c``."""
    c[:, 1] += bob * np.sin(2 * np.pi * 1.8 * t)
    for axis in range(3):
        c[:, axis] += _sines(shake[3 + axis], t)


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
