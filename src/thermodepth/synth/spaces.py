"""Shared spaces (``synth.layout: shared_space``): ONE indoor space and ONE street route per
dataset, drawn from the master seed, that every sequence of the scene type moves through.

This is how ViViD was recorded: its indoor sequences are different trajectories through one
space under different lighting (``global``/``local`` lit, ``dark`` lamps off, ``varying`` lamps
switched), its outdoor sequences drive one campus route by day and by night, and its validation
protocol validates in the same spaces. A network can then learn the space from the training
sequences and be tested on new motion and new lighting in it (``unseen_rooms``, one random room
per sequence, is the harder generalization test).

Geometry and thermal properties come from separate random streams, and every thermal value a
condition could need is drawn for every condition in a fixed order, so:

* the geometry (every box) is identical for all sequences of a scene type;
* the condition changes only temperatures: which lamps are on, the ambient level (indoor
  ``dark``: a bit colder), sun-heated road and facades (``day``) or a cold sky and hot street
  lamps (``night``); surface texture and the other objects' offsets stay the same.

Indoor: a room of about 10 × 14 m (windows, radiators and desks with monitors on the outer wall,
cabinets and desks along the others, a desk island, free-standing pillars, ceiling lamps, people
standing still) and a corridor beside it behind a partition with two wide doorways, so that walks
can loop room → corridor → room. Outdoor (``synth.street``): ``straight`` — a straight street of a
few hundred metres (facades with windows, parked cars, some with hot engines, street lamps,
pedestrians), long enough for every sequence to start at its own place and drive its whole
length in either direction with 140 m of street ahead (the legacy street's look-ahead);
``crossing`` — the same kind of street crossed at right angles by a second one, both with that
look-ahead, so that every drive can turn at the crossroads (boxes stay axis-aligned: the cross
street is a straight street turned by 90°).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from thermodepth.synth.navigation import (
    CLEARANCE_M,
    MAX_WEAVE_M,
    FreeSpace,
    Roadmap,
    free_space,
    roadmap,
)
from thermodepth.synth.scenes import (
    LAMP_HALO,
    LAMP_OFF_DT,
    LAMP_ON_K,
    MONITOR_K,
    PERSON_CLOTHES_K,
    PERSON_SKIN_K,
    RADIATOR_K,
    WINDOW_DT,
    Scene,
    _Builder,
)

WALL_T = 0.2  # wall, floor and ceiling slab thickness (m)
DOOR_HEIGHT = 2.2
# Heights (y, down negative) a walking camera holder occupies: obstacles are the boxes reaching
# into this band (lamps, lintels and ceilings do not).
_WALK_BAND = (-2.0, -0.02)
# Roadmap of the indoor space: a lattice of candidate places, joined within this distance.
_LATTICE_M = 1.0
_MAX_EDGE_M = 1.8
# Outdoor route: street ahead of every sequence's end (m), span of the sequences' start
# positions (m), fastest vehicle speed (m/s: trajectories draws 3-5 m/s, +20 % variation).
LOOK_AHEAD_M = 140.0
START_SPAN_M = 80.0
VEHICLE_V_MAX = 6.0

# add(kind, lo, hi, halo=None): append a part to the layout being built.
_Add = Callable[..., None]


@dataclass(frozen=True)
class Part:
    """One box of a shared space's geometry (what it is decides its thermal behaviour).

    Attributes:
        kind: ``wall``, ``floor``, ``ceiling``, ``lamp``, ``desk``, ``desk_top``, ``monitor``,
            ``cabinet``, ``radiator``, ``window``, ``pillar``, ``door``, ``person`` (a body
            and head pair); outdoors ``facade``, ``car``, ``cabin``, ``engine`` (the hood:
            hot or at the body's temperature), ``pole``, ``street_lamp``, ``person``.
        lo, hi: box corners (m).
        halo: where a hot object's heat halo is centred (m), if it has one.
        side: the street side (−1 left, +1 right, seen driving along the street's axis towards
            its far end) outdoors; 0 indoors.
        window: facade window grid spacing ``(along the street, in height)`` (m).
        street_axis: the world axis the part's street runs along: 2 (``z``, the main street) or
            0 (``x``, the cross street of ``synth.street: crossing``).
    """

    kind: str
    lo: tuple[float, float, float]
    hi: tuple[float, float, float]
    halo: tuple[float, float, float] | None = None
    side: float = 0.0
    window: tuple[float, float] = (1.0, 1.0)
    street_axis: int = 2

    def halo_centre(self) -> tuple[float, float, float]:
        """:attr:`halo`, of a part that has one (lamps, monitors, radiators, engines)."""
        if self.halo is None:
            raise ValueError(f"a {self.kind} part without a heat halo centre")
        return self.halo


def _corners(
    lo: tuple[float, ...], hi: tuple[float, ...]
) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """Min and max corner of the box spanned by two opposite corners, as float triples."""
    a, b = np.minimum(lo, hi), np.maximum(lo, hi)
    return (float(a[0]), float(a[1]), float(a[2])), (float(b[0]), float(b[1]), float(b[2]))


@dataclass(frozen=True)
class IndoorSpace:
    """The dataset's one indoor space.

    Attributes:
        parts: the geometry, in a fixed order.
        thermal_seed: seed of the thermal draws (:meth:`scene`).
        free: clearance map of the floor (m).
        roads: places a walk goes between (margin ``CLEARANCE_M + MAX_WEAVE_M``).
        room: ``(x0, z0, x1, z1)`` of the main room (m).
    """

    parts: tuple[Part, ...]
    thermal_seed: int
    free: FreeSpace
    roads: Roadmap
    room: tuple[float, float, float, float]

    def scene(self, condition: str) -> Scene:
        """The space under ``condition`` (``global`` | ``local`` | ``dark`` | ``varying``)."""
        return _indoor_scene(self, condition)


@dataclass(frozen=True)
class StreetRoute:
    """The dataset's one outdoor route: a street along ``z`` from 0 to ``length``, and with
    ``synth.street: crossing`` a cross street along ``x`` centred on ``z = crossing_z``, of the
    same width.

    Attributes:
        parts: the geometry, in a fixed order.
        thermal_seed: seed of the thermal draws (:meth:`scene`).
        road_half_width: half width of the road (m); lanes are 1.5–1.9 m off the centre line.
        length: street length (m).
        travel: the farthest a sequence drives (m).
        crossing_z: where the cross street crosses (m), or None (a straight street).
    """

    parts: tuple[Part, ...]
    thermal_seed: int
    road_half_width: float
    length: float
    travel: float
    crossing_z: float | None = None

    def start_window(self, direction: int) -> tuple[float, float]:
        """Where a sequence driving towards ``+z`` (``direction`` 1) or ``−z`` (−1) may start,
        so that its whole drive has :data:`LOOK_AHEAD_M` of street ahead (straight street)."""
        if self.crossing_z is not None:
            raise ValueError("start_window: a drive through the crossing starts from it")
        if direction > 0:
            return LOOK_AHEAD_M, LOOK_AHEAD_M + START_SPAN_M
        return self.length - LOOK_AHEAD_M - START_SPAN_M, self.length - LOOK_AHEAD_M

    def scene(self, condition: str) -> Scene:
        """The street by ``day`` or by ``night``."""
        return _street_scene(self, condition)


def _rng(seed: int, stream: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([seed, stream]))


@functools.lru_cache(maxsize=4)
def indoor_space(seed: int) -> IndoorSpace:
    """Build the indoor space of master-derived ``seed`` (cached: every sequence shares it)."""
    g = _rng(seed, 0)
    parts, room, nodes = _indoor_layout(g)
    band = [p for p in parts if p.lo[1] < _WALK_BAND[1] and p.hi[1] > _WALK_BAND[0]]
    foot = np.array([(p.lo[0], p.lo[2], p.hi[0], p.hi[2]) for p in band])
    x_max = max(p.hi[0] for p in parts if p.kind == "wall")
    z_max = max(p.hi[2] for p in parts if p.kind == "wall")
    free = free_space(foot, (-WALL_T, -WALL_T, x_max, z_max))
    roads = roadmap(free, nodes, CLEARANCE_M + MAX_WEAVE_M, _MAX_EDGE_M)
    return IndoorSpace(tuple(parts), int(g.integers(2**63)), free, roads, room)


@functools.lru_cache(maxsize=4)
def street_route(seed: int, travel: float, crossing: bool = False) -> StreetRoute:
    """Build the street of master-derived ``seed`` for drives of up to ``travel`` metres
    (``crossing``: with a cross street that every drive turns into, ``synth.street``)."""
    g = _rng(seed, 0)
    road = g.uniform(5.5, 6.0)  # half width: a lane each way plus parking
    if not crossing:
        length = 2 * LOOK_AHEAD_M + START_SPAN_M + travel
        parts = _street_layout(g, road, length)
        return StreetRoute(tuple(parts), int(g.integers(2**63)), road, length, travel)
    # A drive reaches the crossing within ``travel`` of its start and then drives at most
    # ``travel`` along the cross street; both streets go on for LOOK_AHEAD_M beyond that.
    zc = max(travel, LOOK_AHEAD_M) + 10.0
    half = travel + LOOK_AHEAD_M + 10.0
    main = _clear_crossing(_street_layout(g, road, 2 * zc), zc, road)
    cross = _clear_crossing(_street_layout(g, road, 2 * half), half, road)
    parts = main + [_turned(p, half, zc) for p in cross]
    return StreetRoute(tuple(parts), int(g.integers(2**63)), road, 2 * zc, travel, zc)


# --- indoor geometry ----------------------------------------------------------------------------


def _indoor_layout(
    g: np.random.Generator,
) -> tuple[list[Part], tuple[float, float, float, float], np.ndarray]:
    """Parts, room rectangle and candidate roadmap places of the indoor space."""
    u = g.uniform
    t = WALL_T
    width, length, height = u(9.5, 11.0), u(13.0, 15.0), u(2.9, 3.3)
    cw, ch = u(2.8, 3.2), u(2.5, 2.8)  # corridor width and height
    xc0, xc1 = width + t, width + t + cw  # corridor between the partition and its outer wall
    door_w = u(2.3, 2.6)
    doors = (u(2.2, 3.5), length - u(2.2, 3.5))  # doorway centres (z) in the partition
    parts: list[Part] = []

    def add(
        kind: str,
        lo: tuple[float, ...],
        hi: tuple[float, ...],
        halo: tuple[float, float, float] | None = None,
    ) -> None:
        parts.append(Part(kind, *_corners(lo, hi), halo))

    # Shell: floor, ceilings, outer walls, the partition with two doorways and their lintels.
    add("floor", (-t, 0.0, -t), (xc1 + t, t, length + t))
    add("ceiling", (-t, -height - t, -t), (xc0, -height, length + t))
    add("ceiling", (xc0, -ch - t, -t), (xc1 + t, -ch, length + t))
    add("wall", (-t, -height, -t), (0.0, 0.0, length + t))
    add("wall", (xc1, -ch, -t), (xc1 + t, 0.0, length + t))
    add("wall", (-t, -height, -t), (xc1 + t, 0.0, 0.0))
    add("wall", (-t, -height, length), (xc1 + t, 0.0, length + t))
    edges = [0.0, doors[0] - door_w / 2, doors[0] + door_w / 2]
    edges += [doors[1] - door_w / 2, doors[1] + door_w / 2, length]
    for z0, z1 in zip(edges[0::2], edges[1::2], strict=True):
        add("wall", (width, -height, z0), (xc0, 0.0, z1))
    for zd in doors:
        add("wall", (width, -height, zd - door_w / 2), (xc0, -DOOR_HEIGHT, zd + door_w / 2))

    # Ceiling lamps: three rows along the room, one along the corridor.
    for z in np.arange(u(1.0, 2.0), length - 0.8, u(2.6, 3.2)):
        for x in (width / 6, width / 2, 5 * width / 6):
            add(
                "lamp",
                (x - 0.3, -height, z - 0.6),
                (x + 0.3, -height + 0.06, z + 0.6),
                halo=(x, -height, z),
            )
    xm = (xc0 + xc1) / 2
    for z in np.arange(u(0.8, 1.8), length - 0.6, u(2.5, 3.5)):
        add("lamp", (xm - 0.3, -ch, z - 0.6), (xm + 0.3, -ch + 0.06, z + 0.6), halo=(xm, -ch, z))

    desks: list[tuple[float, float, float]] = []  # (x, z, inward normal x) of people's places
    # Outer wall (x = 0): window bays with a radiator below, and desks between them.
    z = u(0.4, 1.0)
    while z < length - 1.4:
        run = u(1.2, 1.8)
        kind = g.choice(["window", "desk", "cabinet", "gap"], p=[0.4, 0.35, 0.1, 0.15])
        if kind == "window":
            add("window", (0.0, -2.1, z), (0.03, -0.95, z + run))
            add(
                "radiator",
                (0.0, -0.85, z + 0.1),
                (0.1, -0.15, z + run - 0.1),
                halo=(0.0, -1.1, z + run / 2),
            )
        else:
            _wall_item(g, add, kind, "x", 0.0, 1.0, z, z + run, desks)
        z += run + u(0.2, 0.8)
    # Near and far walls (z = 0, z = length) and the room side of the partition.
    for axis, plane, inward, a0, a1 in (
        ("z", 0.0, 1.0, 0.3, width - 0.3),
        ("z", length, -1.0, 0.3, width - 0.3),
        ("x", width, -1.0, doors[0] + door_w / 2 + 0.8, doors[1] - door_w / 2 - 0.8),
    ):
        a = a0 + u(0.0, 0.6)
        while a < a1 - 0.9:
            run = min(u(0.9, 1.8), a1 - a)
            kind = g.choice(["desk", "cabinet", "pillar", "gap"], p=[0.35, 0.35, 0.1, 0.2])
            _wall_item(g, add, str(kind), axis, plane, inward, a, a + run, desks)
            a += run + u(0.2, 1.0)
    # Corridor outer wall: doors to other rooms and radiators (shallow: the corridor stays open).
    z = u(0.3, 1.0)
    while z < length - 1.2:
        if u() < 0.6:
            add("door", (xc1 - 0.04, -2.1, z), (xc1, 0.0, z + 0.95))
            z += 0.95
        else:
            run = u(0.9, 1.4)
            add(
                "radiator",
                (xc1 - 0.1, -0.85, z),
                (xc1, -0.15, z + run),
                halo=(xc1, -1.1, z + run / 2),
            )
            z += run
        z += u(0.8, 2.5)

    # The room's middle: a desk island (two rows back to back, monitors facing out) and pillars.
    ix, iz, il = width * u(0.42, 0.58), length * u(0.45, 0.58), u(2.4, 3.2)
    for side in (-1.0, 1.0):
        _desk(g, add, "x", ix, side, iz - il / 2, iz + il / 2, 0.75, desks)
    for px, pz in (
        (width * u(0.22, 0.3), length * u(0.22, 0.32)),
        (width * u(0.7, 0.78), length * u(0.72, 0.8)),
    ):
        add("pillar", (px - 0.22, -height, pz - 0.22), (px + 0.22, 0.0, pz + 0.22))

    # People standing still at a few desks (their body is an obstacle like any furniture).
    if desks:
        for k in g.choice(len(desks), size=min(3, len(desks)), replace=False):
            x, z, nx = desks[int(k)]
            parts.append(_person(x + nx * 0.45, z))

    # Candidate places: a lattice over the room, the corridor's centre line between the two
    # doorways (no dead end: walks loop room -> corridor -> room), both doorways.
    lx, lz = np.meshgrid(np.arange(0.5, width, _LATTICE_M), np.arange(0.5, length, _LATTICE_M))
    nodes = [np.stack([lx.ravel(), lz.ravel()], axis=1)]
    nodes.append(np.stack([np.full(30, xm), np.linspace(doors[0], doors[1], 30)], axis=1))
    for zd in doors:
        nodes.append(np.array([[width + t / 2 + dx, zd] for dx in (-1.2, -0.6, 0.0, 0.6)]))
    return parts, (0.0, 0.0, width, length), np.concatenate(nodes)


def _person(x: float, z: float, side: float = 0.0) -> Part:
    """A standing person's bounding box (:meth:`_Builder.person` draws the body and head)."""
    return Part("person", (x - 0.23, -1.72, z - 0.15), (x + 0.23, 0.0, z + 0.15), side=side)


def _against(
    axis: str,
    plane: float,
    inward: float,
    a0: float,
    a1: float,
    d0: float,
    d1: float,
    y0: float,
    y1: float,
) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """Box corners for something against a wall: the wall is ``axis = plane``, the box spans
    ``[a0, a1]`` along the wall, ``[d0, d1]`` away from it (towards ``inward``), ``[y0, y1]``."""
    n0, n1 = plane + inward * d0, plane + inward * d1
    if axis == "x":
        return (n0, y0, a0), (n1, y1, a1)
    return (a0, y0, n0), (a1, y1, n1)


def _wall_item(
    g: np.random.Generator,
    add: _Add,
    kind: str,
    axis: str,
    plane: float,
    inward: float,
    a0: float,
    a1: float,
    desks: list[tuple[float, float, float]],
) -> None:
    """A desk (with a monitor), cabinet or wall pillar against a wall (``gap``: nothing)."""
    if kind == "desk":
        _desk(g, add, axis, plane, inward, a0, a1, g.uniform(0.6, 0.8), desks)
    elif kind == "cabinet":
        add(
            "cabinet",
            *_against(
                axis, plane, inward, a0, a1, 0.0, g.uniform(0.4, 0.6), -g.uniform(1.6, 2.1), 0.0
            ),
        )
    elif kind == "pillar":
        a1 = a0 + g.uniform(0.35, 0.6)
        add("pillar", *_against(axis, plane, inward, a0, a1, 0.0, g.uniform(0.25, 0.5), -3.4, 0.0))


def _desk(
    g: np.random.Generator,
    add: _Add,
    axis: str,
    plane: float,
    inward: float,
    a0: float,
    a1: float,
    depth: float,
    desks: list[tuple[float, float, float]],
) -> None:
    """A desk against ``axis = plane`` (a wall or the island's spine), maybe with a monitor
    facing away from it; records where a person could stand in front of it."""
    top = -g.uniform(0.72, 0.78)
    add("desk_top", *_against(axis, plane, inward, a0, a1, 0.0, depth, top, top + 0.04))
    add(
        "desk",
        *_against(axis, plane, inward, a0 + 0.1, a1 - 0.1, 0.0, depth - 0.05, top + 0.04, 0.0),
    )
    mid = (a0 + a1) / 2
    if g.uniform() < 0.7:
        d = depth * 0.4
        lo, hi = _against(
            axis, plane, inward, mid - 0.28, mid + 0.28, d - 0.03, d + 0.03, top - 0.38, top - 0.02
        )
        center = tuple((np.asarray(lo) + np.asarray(hi)) / 2)
        add("monitor", lo, hi, halo=center)
    if axis == "x":
        desks.append((plane + inward * depth, mid, inward))


# --- outdoor geometry ---------------------------------------------------------------------------


def _street_layout(g: np.random.Generator, road: float, length: float) -> list[Part]:
    """Facades, parked cars, street lamps and pedestrians along both sides of the street."""
    u = g.uniform
    parts: list[Part] = []

    def add(
        kind: str,
        lo: tuple[float, ...],
        hi: tuple[float, ...],
        side: float,
        halo: tuple[float, float, float] | None = None,
        window: tuple[float, float] = Part.window,
    ) -> None:
        parts.append(Part(kind, *_corners(lo, hi), halo=halo, side=side, window=window))

    for side in (-1.0, 1.0):
        z = 0.0
        x_front = side * (road + u(2.5, 4.0))
        while z < length:
            run, height = u(8.0, 25.0), u(5.0, 18.0)
            depth = side * u(8.0, 12.0)
            add(
                "facade",
                (x_front, -height, z),
                (x_front + depth, 0.0, z + run),
                side,
                window=(u(2.0, 3.5), u(2.8, 3.4)),
            )
            z += run + u(1.0, 6.0)
        # Parked cars along the curb, clear of the lanes: their inner side is >= 3.5 m from
        # the centre line, the moving vehicle's outer side (lane + weave + 0.9 m) <= 3.3 m.
        z = u(0.0, 5.0)
        x = side * (road - 1.1)
        while z < length:
            if u() < 0.6:
                car = u(4.0, 4.8)
                add("car", (x - 0.9, -0.95, z), (x + 0.9, -0.25, z + car), side)
                cab = z + u(0.25, 0.35) * car
                add("cabin", (x - 0.8, -1.45, cab), (x + 0.8, -0.95, cab + 0.45 * car), side)
                hz = z + g.choice([0.0, 1.0]) * (car - 1.1)
                add(
                    "engine",
                    (x - 0.85, -0.97, hz),
                    (x + 0.85, -0.95, hz + 1.1),
                    side,
                    halo=(x, -0.3, hz + 0.55),
                )
            z += u(5.5, 12.0)
        z = u(0.0, 10.0)
        x = side * (road + 0.6)
        while z < length:
            height = u(6.0, 8.0)
            arm = x - side * 1.3
            add("pole", (x - 0.08, -height, z - 0.08), (x + 0.08, 0.0, z + 0.08), side)
            add("pole", (x, -height, z - 0.05), (arm, -height + 0.1, z + 0.05), side)
            add(
                "street_lamp",
                (arm - 0.25, -height + 0.1, z - 0.15),
                (arm + 0.25, -height + 0.25, z + 0.15),
                side,
                halo=(arm, -height + 0.2, z),
            )
            z += u(18.0, 30.0)
        for pz in np.sort(u(0.0, length, int(g.integers(3, 8)))):
            parts.append(_person(side * (road + u(1.0, 2.0)), pz, side))
    return parts


# Around a crossing: facades keep the cross street's road and sidewalks clear (the road's half
# width + this, m); parked cars, lamps and pedestrians keep clear of the corner by more.
_CROSSING_FACADE_M = 3.0
_CROSSING_CLEAR_M = 8.0


def _clear_crossing(parts: list[Part], at: float, road: float) -> list[Part]:
    """The parts of a straight street (along ``z``) with a cross street of half width ``road``
    at ``z = at`` cut out: facades reaching into it are cut back to its sidewalks (pieces
    shorter than 2 m dropped), the other parts near the corner dropped."""
    out: list[Part] = []
    for p in parts:
        if p.kind != "facade":
            if p.hi[2] > at - road - _CROSSING_CLEAR_M and p.lo[2] < at + road + _CROSSING_CLEAR_M:
                continue
            out.append(p)
            continue
        gap_lo, gap_hi = at - road - _CROSSING_FACADE_M, at + road + _CROSSING_FACADE_M
        for lo_z, hi_z in ((p.lo[2], min(p.hi[2], gap_lo)), (max(p.lo[2], gap_hi), p.hi[2])):
            if hi_z - lo_z >= 2.0:
                out.append(
                    dataclasses.replace(p, lo=(p.lo[0], p.lo[1], lo_z), hi=(p.hi[0], p.hi[1], hi_z))
                )
    return out


def _turned(p: Part, half: float, zc: float) -> Part:
    """A part of a straight street laid out along ``z`` over ``[0, 2 half]``, turned by 90° onto
    the cross street: local ``z`` becomes world ``x = z − half``, local ``x`` world
    ``z = zc − x`` (so the local street's left side, ``x < 0``, is on the cross street's ``+z``
    side: its left driving towards ``+x``). Boxes stay axis-aligned."""

    def turn(q: tuple[float, float, float]) -> tuple[float, float, float]:
        return (q[2] - half, q[1], zc - q[0])

    lo, hi = _corners(turn(p.lo), turn(p.hi))
    halo = None if p.halo is None else turn(p.halo)
    return dataclasses.replace(p, lo=lo, hi=hi, halo=halo, street_axis=0)


# A box's faces (−x, +x, −y, +y, −z, +z) after :func:`_turned`: world face k is local face
# _TURNED_FACES[k] (world −x/+x = local −z/+z, world −z/+z = local +x/−x).
_TURNED_FACES = np.array([4, 5, 2, 3, 1, 0])


# --- thermal state per condition ---------------------------------------------------------------


def _indoor_scene(space: IndoorSpace, condition: str) -> Scene:
    if condition not in ("global", "local", "dark", "varying"):
        raise ValueError(f"indoor space: unknown condition {condition!r}")
    t = _rng(space.thermal_seed, 0)
    u = t.uniform
    lit_ambient, dark_ambient = u(294.0, 297.5), u(291.5, 294.0)
    ambient = dark_ambient if condition == "dark" else lit_ambient
    b = _Builder(t, ambient)
    # Warm air rises: ceilings a bit warmer than the walls, the floor a bit cooler.
    floor_dt, ceiling_dt = -u(0.3, 1.0), u(0.3, 1.0)
    for p in space.parts:
        k = p.kind
        if k in ("floor", "ceiling"):
            faces = t.uniform(-0.2, 0.2, 6)
            faces[2 if k == "floor" else 3] += floor_dt if k == "floor" else ceiling_dt
            b.box(p.lo, p.hi, ambient, k, tex=u(0.15, 0.3), faces=faces)
        elif k == "wall":
            b.box(p.lo, p.hi, ambient + u(-0.3, 0.3), k, tex=u(0.15, 0.3), face_jitter=0.6)
        elif k == "lamp":
            on_temp, off_dt, draw = u(*LAMP_ON_K), u(*LAMP_OFF_DT), u()
            on = condition in ("global", "local") or (condition == "varying" and draw < 0.5)
            temp = on_temp if on else ambient + off_dt
            b.box(p.lo, p.hi, temp, k, tex=0.4, hot=on)
            if on:
                b.halo(p.halo_centre(), LAMP_HALO * (temp - ambient), 0.45)
        elif k == "monitor":
            temp = u(*MONITOR_K)
            b.box(p.lo, p.hi, temp, k, tex=0.3, hot=True)
            b.halo(p.halo_centre(), 0.15 * (temp - ambient), 0.3)
        elif k == "radiator":
            b.box(p.lo, p.hi, u(*RADIATOR_K), k, tex=0.5, hot=True)
            b.halo(p.halo_centre(), 4.0, 0.5)
        elif k == "window":  # glass is opaque in LWIR and colder than the room
            b.box(p.lo, p.hi, ambient - u(*WINDOW_DT), k, tex=0.3, hot=True)
        elif k == "person":
            x, z = (p.lo[0] + p.hi[0]) / 2, (p.lo[2] + p.hi[2]) / 2
            b.person(x, z, u(*PERSON_CLOTHES_K), u(*PERSON_SKIN_K))
        else:  # desk, desk_top, cabinet, pillar, door: ordinary surfaces near ambient
            lo_dt, hi_dt = {
                "desk_top": (-1.5, 0.8),
                "desk": (-1.0, 0.5),
                "cabinet": (-1.5, 1.0),
                "pillar": (-0.8, 0.8),
                "door": (-1.2, 0.4),
            }[k]
            b.box(p.lo, p.hi, ambient + u(lo_dt, hi_dt), k.replace("_top", ""), tex=u(0.2, 0.4))
    return b.build(
        has_ground=False, sky=(ambient, ambient), ground=(0.0, 0.0, 0.0, 0.0), ground_tex=0.0
    )


def _street_scene(route: StreetRoute, condition: str) -> Scene:
    if condition not in ("day", "night"):
        raise ValueError(f"street route: unknown condition {condition!r}")
    night = condition == "night"
    t = _rng(route.thermal_seed, 0)
    u = t.uniform

    def pick(day: tuple[float, float], at_night: tuple[float, float]) -> float:
        # Both values are drawn whatever the condition: the draws stay aligned across conditions.
        a, n = u(*day), u(*at_night)
        return n if night else a

    ambient = pick((288.0, 296.0), (274.0, 282.0))
    b = _Builder(t, ambient)
    body = ambient  # the last car's body temperature (a hood follows its car)
    for p in route.parts:
        k = p.kind
        if k == "facade":  # day: sun-heated, the left facades' road side most; night: stored heat
            temp = ambient + pick((1.0, 5.0), (0.0, 2.5))
            faces = t.uniform(-0.4, 0.4, 6)  # in the street's own frame (along z)
            sun = u(2.0, 5.0)
            if not night and p.side < 0:
                faces[1] += sun
            win = -pick((2.0, 5.0), (3.0, 7.0))  # glass reflects the cold sky
            # Windows on the faces looking at the street: ±x for the main street, ±z across.
            axis = 0
            if p.street_axis == 0:
                faces, axis = faces[_TURNED_FACES], 2
            b.box(
                p.lo,
                p.hi,
                temp,
                k,
                tex=u(0.3, 0.6),
                faces=faces,
                window=(win, *p.window),
                window_axis=axis,
            )
        elif k == "car":  # metal radiates to the night sky; sun-heated by day
            body = ambient + pick((3.0, 10.0), (-2.0, 0.5))
            b.box(p.lo, p.hi, body, k, tex=0.3)
        elif k == "cabin":
            b.box(p.lo, p.hi, ambient - u(3.0, 6.0), "car", tex=0.3, hot=True)
        elif k == "engine":  # about half the cars were driven recently: hot engine, warm road
            engine, hot_day, hot_night = u(315.0, 335.0), u() < 0.5, u() < 0.5
            hot = hot_night if night else hot_day
            b.box(p.lo, p.hi, engine if hot else body, k, tex=0.5, hot=hot)
            if hot:
                b.halo(p.halo_centre(), 6.0, 0.9)
        elif k == "pole":
            b.box(p.lo, p.hi, ambient + u(-1.0, 1.0), k, tex=0.2)
        elif k == "street_lamp":
            on_temp, off_dt = u(330.0, 370.0), u(2.0, 5.0)
            temp = on_temp if night else ambient + off_dt
            b.box(p.lo, p.hi, temp, k, tex=0.4, hot=night)
            if night:
                b.halo(p.halo_centre(), 0.08 * (temp - ambient), 0.5)
        elif k == "person":
            x, z = (p.lo[0] + p.hi[0]) / 2, (p.lo[2] + p.hi[2]) / 2
            b.person(x, z, ambient + u(14.0, 20.0), u(304.0, 307.0))
        else:
            raise ValueError(f"street route: unknown part {k!r}")
    horizon = ambient - pick((4.0, 8.0), (6.0, 10.0))
    zenith = ambient - pick((15.0, 25.0), (30.0, 40.0))
    ground = (
        route.road_half_width,
        pick((6.0, 12.0), (1.0, 3.0)),
        pick((3.0, 6.0), (0.5, 0.5)),
        -0.8 if night else -3.0,
    )
    return b.build(
        has_ground=True,
        sky=(horizon, zenith),
        ground=ground,
        ground_tex=u(0.3, 0.6),
        crossing_z=route.crossing_z,
    )
