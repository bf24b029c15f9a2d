"""Where a camera may go inside a shared space, and how it gets from place to place.

Plan view only (world ``x`` right, ``z`` forward; heights are handled by the scene): a clearance
map of the walkable floor (:class:`FreeSpace`), a roadmap of places connected by clear straight
lines (:class:`Roadmap`), smooth paths made of straight legs joined by circular arcs
(:func:`fillet_path`) and their timing under a speed limit that slows down in tight turns
(:func:`time_along_path`).

Headings: ``h`` is the yaw of the camera's forward axis, forward = ``(sin h, cos h)`` in
``(x, z)`` (the convention of :mod:`thermodepth.synth.trajectories`, ``R = Ry(h) ...``).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import cv2
import numpy as np

# Camera centre to the nearest obstacle footprint (m). Every visible point is then at least this
# far away in 3-D, so its z-depth is >= 0.6 cos(37 deg) ~ 0.48 m (37 deg: the half diagonal of
# the 60 deg x ~50 deg view): the camera can never pass through, or touch, the geometry.
CLEARANCE_M = 0.6
# Largest sideways weave of a handheld walk (m, trajectories draws 0.1-0.4): paths keep
# CLEARANCE_M + MAX_WEAVE_M from obstacles so that the weaving camera keeps CLEARANCE_M.
MAX_WEAVE_M = 0.4
# Arc-length step of sampled paths (m) and time step of their timing (s): fine enough that
# linear interpolation is exact to well under a millimetre at 20 fps.
PATH_STEP_M = 0.01
TIME_STEP_S = 0.005
# Speed limit where a path does not turn (m/s): above any walking or campus driving speed.
V_CAP = 20.0
# Speed through tight corners (m/s, see time_along_path) and the slowest speed anywhere.
V_MIN_TURN = 0.25
V_STALL = 0.03


@dataclass(frozen=True)
class FreeSpace:
    """Clearance map of a floor plan.

    Attributes:
        origin: ``(x, z)`` of the centre of cell ``[0, 0]`` (m).
        cell: cell size (m).
        clearance: float32 ``[Nz, Nx]``: distance (m) from the cell centre to the nearest
            obstacle footprint, minus one cell (a conservative bound); <= 0 inside obstacles
            and outside the plan.
    """

    origin: tuple[float, float]
    cell: float
    clearance: np.ndarray

    def at(self, points: np.ndarray) -> np.ndarray:
        """Clearance (m) at points ``[..., 2]`` ``(x, z)`` (nearest cell; 0 outside the map)."""
        p = np.asarray(points, dtype=np.float64)
        ix = np.rint((p[..., 0] - self.origin[0]) / self.cell).astype(np.int64)
        iz = np.rint((p[..., 1] - self.origin[1]) / self.cell).astype(np.int64)
        nz, nx = self.clearance.shape
        inside = (ix >= 0) & (ix < nx) & (iz >= 0) & (iz < nz)
        out = np.zeros(ix.shape, np.float32)
        out[inside] = self.clearance[iz[inside], ix[inside]]
        return out

    def segment_clear(self, a: np.ndarray, b: np.ndarray, margin: float) -> bool:
        """Whether every point of the segment ``a``–``b`` (``(x, z)``) keeps ``margin``."""
        n = max(int(np.ceil(np.linalg.norm(b - a) / (0.5 * self.cell))), 1) + 1
        s = np.linspace(0.0, 1.0, n)[:, None]
        return bool(np.all(self.at(a + s * (b - a)) >= margin))


def free_space(
    footprints: np.ndarray, bounds: tuple[float, float, float, float], cell: float = 0.05
) -> FreeSpace:
    """Clearance map of the plan ``bounds = (x0, z0, x1, z1)`` with obstacle rectangles
    ``footprints [K, 4]`` rows ``(x0, z0, x1, z1)``; everything outside ``bounds`` is solid."""
    x0, z0, x1, z1 = bounds
    nx, nz = int(np.ceil((x1 - x0) / cell)), int(np.ceil((z1 - z0) / cell))
    xs = x0 + (np.arange(nx) + 0.5) * cell
    zs = z0 + (np.arange(nz) + 0.5) * cell
    free = np.ones((nz + 2, nx + 2), np.uint8)  # a solid border ring: outside the plan
    free[0, :] = free[-1, :] = free[:, 0] = free[:, -1] = 0
    for fx0, fz0, fx1, fz1 in np.asarray(footprints, dtype=np.float64).reshape(-1, 4):
        cols = np.flatnonzero((xs >= fx0) & (xs <= fx1)) + 1
        rows = np.flatnonzero((zs >= fz0) & (zs <= fz1)) + 1
        if cols.size and rows.size:
            free[rows[0] : rows[-1] + 1, cols[0] : cols[-1] + 1] = 0
    dist = cv2.distanceTransform(free, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)[1:-1, 1:-1]
    clearance = (dist * cell - cell).astype(np.float32)
    return FreeSpace((float(xs[0]), float(zs[0])), cell, clearance)


@dataclass(frozen=True)
class Roadmap:
    """Places of a space and the clear straight lines between them.

    Attributes:
        nodes: float64 ``[N, 2]`` ``(x, z)``; all in one connected component.
        dist: float64 ``[N, N]`` shortest-path length along edges (inf: unreachable).
        next_hop: int64 ``[N, N]`` first node after ``i`` on a shortest path to ``j``.
        margin: the clearance every edge keeps (m).
    """

    nodes: np.ndarray
    dist: np.ndarray
    next_hop: np.ndarray
    margin: float

    def route(self, i: int, j: int) -> list[int]:
        """Node indices of a shortest path ``i → j`` (both included)."""
        path = [i]
        while path[-1] != j:
            path.append(int(self.next_hop[path[-1], j]))
        return path


def roadmap(space: FreeSpace, candidates: np.ndarray, margin: float, max_edge: float) -> Roadmap:
    """Keep the candidate places with ``margin`` clearance, join those closer than ``max_edge``
    by clear straight lines, keep the largest connected component and precompute all shortest
    paths (Floyd–Warshall: a few hundred nodes at most)."""
    pts = np.asarray(candidates, dtype=np.float64).reshape(-1, 2)
    pts = pts[space.at(pts) >= margin]
    n = len(pts)
    edge = np.full((n, n), np.inf)
    np.fill_diagonal(edge, 0.0)
    gap = np.linalg.norm(pts[:, None] - pts[None], axis=2)
    for i, j in zip(*np.nonzero(np.triu(gap <= max_edge, 1)), strict=True):
        if space.segment_clear(pts[i], pts[j], margin):
            edge[i, j] = edge[j, i] = gap[i, j]
    dist, nxt = _all_shortest_paths(edge)
    reach = np.isfinite(dist)
    best = int(np.argmax(reach.sum(axis=1)))  # a node of the largest component
    keep = np.flatnonzero(reach[best])
    if keep.size < 2:
        raise ValueError("roadmap: the space has no two connected places")
    dist, nxt = _all_shortest_paths(edge[np.ix_(keep, keep)])
    return Roadmap(pts[keep], dist, nxt, margin)


def _all_shortest_paths(edge: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    n = len(edge)
    dist = edge.copy()
    nxt = np.where(np.isfinite(edge), np.arange(n)[None, :], -1)
    for k in range(n):
        alt = dist[:, k : k + 1] + dist[k : k + 1, :]
        better = alt < dist
        dist = np.where(better, alt, dist)
        nxt = np.where(better, nxt[:, k : k + 1], nxt)
    return dist, nxt


def pull_string(space: FreeSpace, points: np.ndarray, margin: float) -> np.ndarray:
    """Drop the intermediate points of a polyline ``[K, 2]`` wherever a straight line keeps
    ``margin`` (greedy: from each kept point, the farthest visible one). Ends are kept."""
    out = [0]
    while out[-1] < len(points) - 1:
        i = out[-1]
        j = len(points) - 1
        while j > i + 1 and not space.segment_clear(points[i], points[j], margin):
            j -= 1
        out.append(j)
    return points[out]


@dataclass(frozen=True)
class SampledPath:
    """A plan-view path sampled every :data:`PATH_STEP_M` of arc length.

    Attributes:
        s: float64 ``[M]`` arc length (m), from 0.
        x, z: float64 ``[M]`` position (m).
        heading: float64 ``[M]`` unwrapped yaw of the tangent (rad).
        radius: float64 ``[M]`` turn radius (m), inf on straight parts.
    """

    s: np.ndarray
    x: np.ndarray
    z: np.ndarray
    heading: np.ndarray
    radius: np.ndarray

    @property
    def length(self) -> float:
        return float(self.s[-1])


def wrap_angle(a: float) -> float:
    """``a`` wrapped to ``[-π, π)`` (rad)."""
    return float((a + np.pi) % (2 * np.pi) - np.pi)


def fillet_path(
    space: FreeSpace | None, waypoints: np.ndarray, radius: float, margin: float
) -> SampledPath:
    """Straight legs through ``waypoints [K, 2]`` with each corner replaced by a circular arc of
    ``radius`` — smaller where the legs are short (the arc takes at most half of each leg) or
    where the arc would come closer than ``margin`` to an obstacle of ``space`` (halved until it
    keeps it; a tiny arc hugs the corner, which is clear; ``space`` None: no obstacles, e.g. a
    road). Consecutive duplicate waypoints are dropped.
    """
    pts = [np.asarray(waypoints[0], dtype=np.float64)]
    for p in np.asarray(waypoints, dtype=np.float64)[1:]:
        if np.linalg.norm(p - pts[-1]) > 1e-6:
            pts.append(p)
    if len(pts) < 2:
        raise ValueError("fillet_path: need two distinct waypoints")
    legs = [b - a for a, b in itertools.pairwise(pts)]
    lengths = [float(np.linalg.norm(d)) for d in legs]
    dirs = [d / n for d, n in zip(legs, lengths, strict=True)]
    heads = [float(np.arctan2(d[0], d[1])) for d in dirs]
    # Corner k (at pts[k], 1 <= k <= K-2): signed turn, radius and tangent length.
    turns, radii, tangents = [0.0], [np.inf], [0.0]
    for k in range(1, len(pts) - 1):
        turn = wrap_angle(heads[k] - heads[k - 1])
        if abs(turn) < 1e-9:
            turns.append(0.0)
            radii.append(np.inf)
            tangents.append(0.0)
            continue
        half = np.tan(abs(turn) / 2)
        r = min(radius, 0.5 * min(lengths[k - 1], lengths[k]) / half)
        while space is not None and r > 0.02:
            arc = _arc_points(pts[k] - dirs[k - 1] * r * half, heads[k - 1], turn, r)
            if np.all(space.at(arc) >= margin):
                break
            r *= 0.5
        turns.append(turn)
        radii.append(r)
        tangents.append(r * half)
    turns.append(0.0)
    radii.append(np.inf)
    tangents.append(0.0)

    xs, zs, hs, rs = [], [], [], []
    heading = heads[0]
    for k in range(len(pts) - 1):
        # Straight part of leg k, from the end of corner k's arc to the start of corner k+1's.
        start = pts[k] + dirs[k] * tangents[k]
        run = lengths[k] - tangents[k] - tangents[k + 1]
        n = int(np.ceil(run / PATH_STEP_M - 1e-9))
        if n > 0:
            u = np.arange(n) * (run / n)
            xs.append(start[0] + dirs[k][0] * u)
            zs.append(start[1] + dirs[k][1] * u)
            hs.append(np.full(n, heading))
            rs.append(np.full(n, np.inf))
        turn, r = turns[k + 1], radii[k + 1]
        if turn != 0.0:
            arc_start = pts[k + 1] - dirs[k] * tangents[k + 1]
            n = max(int(np.ceil(r * abs(turn) / PATH_STEP_M)), 1)
            sigma = np.arange(n) * (r * abs(turn) / n)
            h = heading + np.sign(turn) * sigma / r
            xs.append(arc_start[0] + np.sign(turn) * r * (np.cos(heading) - np.cos(h)))
            zs.append(arc_start[1] + np.sign(turn) * r * (np.sin(h) - np.sin(heading)))
            hs.append(h)
            rs.append(np.full(n, r))
            heading += turn
    xs.append(np.array([pts[-1][0]]))
    zs.append(np.array([pts[-1][1]]))
    hs.append(np.array([heading]))
    rs.append(np.array([np.inf]))
    x, z = np.concatenate(xs), np.concatenate(zs)
    s = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(x), np.diff(z)))])
    return SampledPath(s, x, z, np.concatenate(hs), np.concatenate(rs))


def _arc_points(start: np.ndarray, heading: float, turn: float, r: float) -> np.ndarray:
    """Points ``[n, 2]`` of an arc of radius ``r`` turning by ``turn`` from ``start``."""
    h = heading + np.linspace(0.0, turn, max(int(np.ceil(r * abs(turn) / 0.02)), 2))
    sign = np.sign(turn)
    x = start[0] + sign * r * (np.cos(heading) - np.cos(h))
    z = start[1] + sign * r * (np.sin(h) - np.sin(heading))
    return np.stack([x, z], axis=1)


def straight_path(
    start: np.ndarray, heading: float, length: float, offset: tuple[float, float, float]
) -> SampledPath:
    """A straight path with a sideways sinusoidal offset ``a sin(2π s / period + phase)``
    (lane keeping: ``offset = (a, period, phase)``); the heading follows the tangent."""
    n = max(int(np.ceil(length / (5 * PATH_STEP_M))), 1) + 1
    s = np.linspace(0.0, length, n)
    x = start[0] + np.sin(heading) * s
    z = start[1] + np.cos(heading) * s
    x, z, h = lane_weave(s, x, z, heading, offset)
    return SampledPath(s, x, z, h, np.full(n, np.inf))


def lane_weave(
    s: np.ndarray,
    x: np.ndarray,
    z: np.ndarray,
    heading: np.ndarray | float,
    offset: tuple[float, float, float],
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A car's lane keeping: points ``(x, z) [T]`` at arc length ``s [T]`` of a path with
    ``heading`` (rad) moved sideways (to the right) by ``a sin(2π s / period + phase)``,
    ``offset = (a, period, phase)``; the heading turned to follow the offset's tangent.
    Returns ``(x, z, heading)``, each ``[T]``."""
    a, period, phase = offset
    w = 2 * np.pi / period
    lateral = a * np.sin(w * s + phase)
    x = x + lateral * np.cos(heading)
    z = z - lateral * np.sin(heading)
    return x, z, heading + np.arctan(a * w * np.cos(w * s + phase))


def time_along_path(
    path: SampledPath,
    v_target: np.ndarray,
    turn_rate: float,
    accel: float,
) -> np.ndarray:
    """Arc length ``s(t) [T]`` on the uniform time grid of ``v_target [T]`` (m/s, step
    :data:`TIME_STEP_S`, ``s = 0`` at the first sample).

    The speed is ``min(v_target(t), v_turn(s))`` where ``v_turn = turn_rate · radius`` on arcs
    (the heading never turns faster than ``turn_rate``), smoothed so that braking before and
    speeding up after a turn stay within ``accel`` (m/s²). Raises if the path is too short.
    """
    # At corners so sharp that their arc is tiny, keep walking at up to V_MIN_TURN as long as
    # the heading turns at most twice as fast as turn_rate (a quick corner), and never stall.
    v = turn_rate * path.radius
    v = np.maximum(v, np.minimum(V_MIN_TURN, 2.0 * v))
    limit = np.clip(v, V_STALL, V_CAP).tolist()
    ds = np.diff(path.s, prepend=0.0).tolist()
    for i in range(len(limit) - 2, -1, -1):  # brake before turns
        limit[i] = min(limit[i], math.sqrt(limit[i + 1] ** 2 + 2 * accel * ds[i + 1]))
    for i in range(1, len(limit)):  # and speed up after them
        limit[i] = min(limit[i], math.sqrt(limit[i - 1] ** 2 + 2 * accel * ds[i]))
    v_turn = np.asarray(limit)
    if np.all(v_turn >= V_CAP):  # no turn anywhere: the target speed alone
        s = np.concatenate([[0.0], np.cumsum(TIME_STEP_S * np.asarray(v_target))[:-1]])
    else:
        s = np.empty(len(v_target))
        pos = 0.0
        for k, v in enumerate(np.asarray(v_target).tolist()):
            s[k] = pos
            pos += TIME_STEP_S * min(v, float(np.interp(pos, path.s, v_turn)))
    if s[-1] > path.length:
        raise ValueError("time_along_path: the path is shorter than the motion")
    return s
