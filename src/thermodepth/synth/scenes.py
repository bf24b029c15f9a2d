"""Scene geometry and per-surface thermal properties: indoor rooms/corridors, outdoor streets.

World frame = the camera convention (x right, y *down*, z forward), floor/ground at ``y = 0``,
so heights are negative ``y``. Every object is an axis-aligned box (fast, exact slab ray
casting); the room itself is one box seen from inside; outdoors the ground is the plane
``y = 0`` and rays that hit nothing see the sky (GT depth 0).

Surface ids: 0 = sky / nothing, 1 = ground plane (outdoor), ``2 + m`` = box ``m``. Per-surface
arrays (``base_temp``, ``face_offset``, ...) are indexed by surface id, so the renderer shades
all pixels with one gather per property.

Thermal model of a surface (kelvin): ``base_temp + face_offset[face] + texture + halos``
(+ windows on facades, lane markings on the road; :mod:`thermodepth.synth.render`):
ordinary surfaces sit within a few kelvin of the sequence's ambient with tenths-of-kelvin
texture; hot/cold objects (lamps, radiators, monitors, people, engines, windows, sky) sit far
from it and warm nearby surfaces through Gaussian halos in 3-D (heat spreading on walls,
ceilings and road), so their histogram tail is spread rather than a single spike.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from thermodepth.synth.sequences import SequenceSpec

SKY_ID = 0
GROUND_ID = 1
FIRST_BOX_ID = 2
# Texture: a sum of plane waves in world coordinates, so the pattern is glued to the surface
# (view-consistent, the warp test relies on it). Wavelengths span hand-sized to room-sized.
N_WAVES = 8
WAVELENGTH_RANGE_M = (0.06, 2.5)

# Camera height above the floor/ground (m): handheld ≈ chest height; ViViD's car rig roof ≈ 1.7.
HANDHELD_HEIGHT_M = 1.45
VEHICLE_HEIGHT_M = 1.7

# Indoor hot and cold objects (K, or K relative to ambient: *_DT), shared by the per-sequence
# rooms below and the shared space (:mod:`thermodepth.synth.spaces`): fluorescent/LED fixtures
# ~50-90 °C when on, a switched-off lamp a little above ambient; monitors, radiators, people;
# glass facing outside a few kelvin colder than the room. A lamp's halo is this fraction of its
# excess temperature.
LAMP_ON_K = (325.0, 360.0)
LAMP_OFF_DT = (0.8, 2.0)
LAMP_HALO = 0.1
MONITOR_K = (303.0, 312.0)
RADIATOR_K = (315.0, 328.0)
WINDOW_DT = (4.0, 9.0)
PERSON_CLOTHES_K = (300.0, 304.0)
PERSON_SKIN_K = (305.5, 308.0)


@dataclass
class Scene:
    """A static scene ready for ray casting and shading.

    Attributes:
        box_min, box_max: float64 ``[M, 3]`` box corners.
        interior: bool ``[M]``: the box is seen from inside (the room).
        has_ground: whether the plane ``y = 0`` (id 1) exists.
        base_temp: float64 ``[S]`` kelvin per surface id (``S = M + 2``).
        face_offset: float64 ``[S, 6]`` kelvin per face (−x, +x, −y, +y, −z, +z).
        texture_amp: float64 ``[S]`` texture amplitude (K, standard deviation).
        texture_phase: float64 ``[S, N_WAVES]`` per-surface wave phases.
        halo_gain: float64 ``[S]``: 1 for ordinary surfaces, 0 for the hot objects themselves.
        window: float64 ``[S, 3]`` facade window grid (dT, spacing along the facade, spacing in
            height); dT = 0: no windows.
        wave_vec: float64 ``[N_WAVES, 3]`` texture wave vectors (rad/m); wave_amp ``[N_WAVES]``.
        hot_center: float64 ``[Q, 3]``, hot_amp ``[Q]`` (K), hot_sigma ``[Q]`` (m): halos.
        ambient: ambient temperature (K).
        sky_horizon, sky_zenith: sky temperatures (K) at the horizon and overhead.
        road_half_width, road_dT, sidewalk_dT, marking_dT: ground plane zones (outdoor).
        labels: ``[S]`` what each surface is (for documentation and figures).
        window_axis: int ``[S]``: the axis of the faces that carry the windows, 0 (±x faces,
            the grid along z) or 2 (±z faces, the grid along x).
        crossing_z: ``z`` (m) of a cross street's centre line (a road along ``x`` of the same
            half width), or None.
    """

    box_min: np.ndarray
    box_max: np.ndarray
    interior: np.ndarray
    has_ground: bool
    base_temp: np.ndarray
    face_offset: np.ndarray
    texture_amp: np.ndarray
    texture_phase: np.ndarray
    halo_gain: np.ndarray
    window: np.ndarray
    wave_vec: np.ndarray
    wave_amp: np.ndarray
    hot_center: np.ndarray
    hot_amp: np.ndarray
    hot_sigma: np.ndarray
    ambient: float
    sky_horizon: float
    sky_zenith: float
    road_half_width: float
    road_dT: float
    sidewalk_dT: float
    marking_dT: float
    labels: list[str]
    window_axis: np.ndarray
    crossing_z: float | None = None

    def summary(self) -> dict[str, int]:
        """How many boxes of each kind the scene contains (``{"lamp": 6, ...}``; a person, car
        or street lamp is two boxes)."""
        out: dict[str, int] = {}
        for label in self.labels[FIRST_BOX_ID:]:
            out[label] = out.get(label, 0) + 1
        return out


@dataclass
class _Builder:
    """Accumulates boxes and halos; :meth:`build` freezes them into a :class:`Scene`."""

    rng: np.random.Generator
    ambient: float
    boxes: list[tuple[np.ndarray, np.ndarray]] = field(default_factory=list)
    interior: list[bool] = field(default_factory=list)
    temps: list[float] = field(default_factory=list)
    faces: list[np.ndarray] = field(default_factory=list)
    tex: list[float] = field(default_factory=list)
    gains: list[float] = field(default_factory=list)
    windows: list[tuple[float, float, float]] = field(default_factory=list)
    window_axes: list[int] = field(default_factory=list)
    labels: list[str] = field(default_factory=list)
    hot: list[tuple[np.ndarray, float, float]] = field(default_factory=list)

    def box(
        self,
        lo: tuple[float, float, float],
        hi: tuple[float, float, float],
        temp: float,
        label: str,
        *,
        tex: float = 0.25,
        face_jitter: float = 0.3,
        hot: bool = False,
        interior: bool = False,
        window: tuple[float, float, float] = (0.0, 1.0, 1.0),
        window_axis: int = 0,
        faces: np.ndarray | None = None,
    ) -> None:
        lo_a, hi_a = np.asarray(lo, float), np.asarray(hi, float)
        lo_a, hi_a = np.minimum(lo_a, hi_a), np.maximum(lo_a, hi_a)
        self.boxes.append((lo_a, hi_a))
        self.interior.append(interior)
        self.temps.append(temp)
        if faces is None:
            faces = self.rng.uniform(-face_jitter, face_jitter, 6)
        self.faces.append(np.asarray(faces, float))
        self.tex.append(tex)
        self.gains.append(0.0 if hot else 1.0)
        if window_axis not in (0, 2):
            raise ValueError(f"window_axis must be 0 or 2, got {window_axis}")
        self.windows.append(window)
        self.window_axes.append(window_axis)
        self.labels.append(label)

    def halo(self, center: tuple[float, float, float], amp: float, sigma: float) -> None:
        self.hot.append((np.asarray(center, float), amp, sigma))

    def person(self, x: float, z: float, clothes: float, skin: float) -> None:
        """A standing person: body box (clothes) and head box (skin), with a faint halo."""
        w, d = 0.46, 0.3
        self.box(
            (x - w / 2, -1.45, z - d / 2),
            (x + w / 2, 0.0, z + d / 2),
            clothes,
            "person",
            tex=0.5,
            hot=True,
        )
        self.box(
            (x - 0.1, -1.72, z - 0.11),
            (x + 0.1, -1.47, z + 0.11),
            skin,
            "person",
            tex=0.3,
            hot=True,
        )
        self.halo((x, -1.0, z), 1.2, 0.35)

    def build(
        self,
        *,
        has_ground: bool,
        sky: tuple[float, float],
        ground: tuple[float, float, float, float],
        ground_tex: float,
        crossing_z: float | None = None,
    ) -> Scene:
        m = len(self.boxes)
        s = m + FIRST_BOX_ID
        base = np.full(s, self.ambient)
        base[FIRST_BOX_ID:] = self.temps
        face = np.zeros((s, 6))
        face[FIRST_BOX_ID:] = np.stack(self.faces) if m else face[FIRST_BOX_ID:]
        tex = np.zeros(s)
        tex[GROUND_ID] = ground_tex
        tex[FIRST_BOX_ID:] = self.tex
        gain = np.ones(s)
        gain[SKY_ID] = 0.0
        gain[FIRST_BOX_ID:] = self.gains
        win = np.zeros((s, 3))
        win[:, 1:] = 1.0
        win[FIRST_BOX_ID:] = np.asarray(self.windows, float).reshape(m, 3)
        win_axis = np.zeros(s, np.int64)
        win_axis[FIRST_BOX_ID:] = self.window_axes
        # Texture waves: log-uniform wavelengths, isotropic directions, amplitudes normalized so
        # that the summed texture has unit standard deviation (scaled per surface by texture_amp).
        log_lo, log_hi = np.log(WAVELENGTH_RANGE_M)
        lam = np.exp(self.rng.uniform(log_lo, log_hi, N_WAVES))
        direction = self.rng.normal(size=(N_WAVES, 3))
        direction /= np.linalg.norm(direction, axis=1, keepdims=True)
        wave_vec = direction * (2 * np.pi / lam)[:, None]
        wave_amp = self.rng.uniform(0.5, 1.0, N_WAVES)
        wave_amp *= np.sqrt(2.0 / np.sum(wave_amp**2))
        hot_c = np.array([h[0] for h in self.hot]).reshape(-1, 3)
        return Scene(
            box_min=np.array([b[0] for b in self.boxes]).reshape(m, 3),
            box_max=np.array([b[1] for b in self.boxes]).reshape(m, 3),
            interior=np.array(self.interior, bool),
            has_ground=has_ground,
            base_temp=base,
            face_offset=face,
            texture_amp=tex,
            texture_phase=self.rng.uniform(0, 2 * np.pi, (s, N_WAVES)),
            halo_gain=gain,
            window=win,
            wave_vec=wave_vec,
            wave_amp=wave_amp,
            hot_center=hot_c,
            hot_amp=np.array([h[1] for h in self.hot], float),
            hot_sigma=np.array([h[2] for h in self.hot], float),
            ambient=self.ambient,
            sky_horizon=sky[0],
            sky_zenith=sky[1],
            road_half_width=ground[0],
            road_dT=ground[1],
            sidewalk_dT=ground[2],
            marking_dT=ground[3],
            labels=["sky", "ground", *self.labels],
            window_axis=win_axis,
            crossing_z=crossing_z,
        )


def build_indoor(
    spec: SequenceSpec, rng: np.random.Generator, extent: tuple[float, float, float]
) -> Scene:
    """A room (or corridor) with furniture, pillars, lamps, radiators, monitors, people, windows.

    Args:
        spec: the sequence (``dark``: lamps off; ``varying``: about half of them on).
        rng: the sequence's generator (consumed in a fixed order: determinism).
        extent: ``(half_width_needed, z_min, z_max)`` the camera path occupies (m); the room
            is built around it with at least 1 m clearance behind and 3 m ahead.
    """
    u = rng.uniform
    # Thermal is illumination-invariant: "dark" changes what is hot (lamps off), not the light.
    ambient = u(291.5, 294.0) if spec.condition == "dark" else u(294.0, 297.5)
    b = _Builder(rng, ambient)
    path_half, z_lo, z_hi = extent
    corridor = (not spec.local) and u() < 0.4
    if corridor:
        width = max(u(2.4, 3.2), 2 * path_half + 1.2)
        length = max(u(20.0, 32.0), z_hi + 6.0)
        height = u(2.5, 2.9)
    else:
        width = max(u(5.5, 9.0), 2 * path_half + 3.0)
        length = max(u(8.0, 14.0), z_hi + 4.0)
        height = u(2.7, 3.3)
    hw = width / 2
    z0 = min(z_lo - 1.0, -1.0)
    z1 = z0 + length
    # Warm air rises: ceiling a bit warmer than the walls, floor a bit cooler.
    room_faces = np.array(
        [u(-0.6, 0.6), u(-0.6, 0.6), u(0.3, 1.0), -u(0.3, 1.0), u(-0.6, 0.6), u(-0.6, 0.6)]
    )
    b.box(
        (-hw, -height, z0),
        (hw, 0.0, z1),
        ambient,
        "room" if not corridor else "corridor",
        tex=u(0.15, 0.3),
        interior=True,
        faces=room_faces,
    )

    # Ceiling lamps on a grid (fluorescent/LED fixtures ~ 50–90 °C when on).
    xs = [0.0] if corridor else [-width / 4, width / 4]
    pitch = u(2.5, 3.5)
    for z in np.arange(z0 + u(1.0, 2.0), z1 - 0.8, pitch):
        for x in xs:
            on = spec.condition != "dark" and (spec.condition != "varying" or u() < 0.5)
            temp = u(*LAMP_ON_K) if on else ambient + u(*LAMP_OFF_DT)
            b.box(
                (x - 0.3, -height, z - 0.6),
                (x + 0.3, -height + 0.06, z + 0.6),
                temp,
                "lamp",
                tex=0.4,
                hot=on,
            )
            if on:
                b.halo((x, -height, z), LAMP_HALO * (temp - ambient), 0.45)

    # Along both side walls: furniture (rooms) or doors (corridors), radiators, windows, pillars.
    for side in (-1.0, 1.0):
        wall = side * hw
        z = z0 + u(0.3, 1.5)
        while z < z1 - 1.0:
            kind = rng.choice(
                ["desk", "cabinet", "radiator", "pillar", "window", "gap"],
                p=[0.3, 0.2, 0.15, 0.12, 0.13, 0.1],
            )
            if corridor and kind in ("desk", "cabinet"):
                kind = "door"
            length_z = u(0.9, 1.8)
            if kind == "desk":
                depth = u(0.6, 0.8)
                top = -u(0.72, 0.78)
                lo_x, hi_x = wall - side * depth, wall
                b.box(
                    (lo_x, top, z),
                    (hi_x, top + 0.04, z + length_z),
                    ambient + u(-1.5, 0.8),
                    "desk",
                    tex=u(0.2, 0.4),
                )
                b.box(
                    (lo_x + side * 0.05, top + 0.04, z + 0.1),
                    (hi_x, 0.0, z + length_z - 0.1),
                    ambient + u(-1.0, 0.5),
                    "desk",
                )
                if u() < 0.7:  # a monitor on the desk, screen facing the room
                    mz = z + length_z / 2
                    mx = wall - side * depth * 0.6
                    temp = u(*MONITOR_K)
                    b.box(
                        (mx - 0.03, top - 0.38, mz - 0.28),
                        (mx + 0.03, top - 0.02, mz + 0.28),
                        temp,
                        "monitor",
                        tex=0.3,
                        hot=True,
                    )
                    b.halo((mx, top - 0.2, mz), 0.15 * (temp - ambient), 0.3)
            elif kind == "cabinet":
                depth = u(0.4, 0.6)
                b.box(
                    (wall - side * depth, -u(1.6, 2.1), z),
                    (wall, 0.0, z + length_z),
                    ambient + u(-1.5, 1.0),
                    "cabinet",
                    tex=u(0.2, 0.4),
                )
            elif kind == "door":
                b.box(
                    (wall - side * 0.04, -2.1, z),
                    (wall, 0.0, z + 0.95),
                    ambient + u(-1.2, 0.4),
                    "door",
                    tex=0.2,
                )
                length_z = 0.95
            elif kind == "radiator":
                temp = u(*RADIATOR_K)
                b.box(
                    (wall - side * 0.1, -0.85, z),
                    (wall, -0.15, z + length_z),
                    temp,
                    "radiator",
                    tex=0.5,
                    hot=True,
                )
                b.halo((wall, -1.1, z + length_z / 2), 4.0, 0.5)
            elif kind == "pillar":
                length_z = u(0.35, 0.6)
                b.box(
                    (wall - side * u(0.25, 0.5), -height, z),
                    (wall, 0.0, z + length_z),
                    ambient + u(-0.8, 0.8),
                    "pillar",
                    tex=u(0.15, 0.3),
                )
            elif kind == "window" and not corridor:
                # Glass is opaque in LWIR and colder than the room (it faces outside).
                b.box(
                    (wall - side * 0.03, -2.1, z),
                    (wall, -0.9, z + length_z),
                    ambient - u(*WINDOW_DT),
                    "window",
                    tex=0.3,
                    hot=True,
                )
            z += length_z + u(0.2, 1.2)

    # Free-standing pillars in wide rooms (clear of the camera path).
    if not corridor and hw - 1.8 > path_half + 0.6:
        for z in np.arange(z0 + u(2.0, 4.0), z1 - 2.0, u(4.0, 6.0)):
            x = rng.choice([-1.0, 1.0]) * (hw - 1.6)
            b.box(
                (x - 0.2, -height, z - 0.2),
                (x + 0.2, 0.0, z + 0.2),
                ambient + u(-0.6, 0.6),
                "pillar",
                tex=0.2,
            )

    # Cabinets along the far wall (the view ahead) and a couple of people.
    for x in np.arange(-hw + 0.2, hw - 0.8, u(1.2, 2.0)):
        if u() < 0.5:
            b.box(
                (x, -u(1.0, 2.0), z1 - u(0.4, 0.6)),
                (x + u(0.6, 1.0), 0.0, z1),
                ambient + u(-1.5, 1.0),
                "cabinet",
                tex=0.3,
            )
    n_people = int(rng.integers(1, 3))
    for _ in range(n_people):
        if corridor:
            x, z = rng.choice([-1.0, 1.0]) * (hw - 0.35), u(z_hi + 1.0, z1 - 0.5)
        else:
            x, z = rng.choice([-1.0, 1.0]) * (hw - u(0.7, 1.0)), u(z0 + 1.0, z1 - 1.0)
        b.person(x, z, u(*PERSON_CLOTHES_K), u(*PERSON_SKIN_K))
    return b.build(
        has_ground=False, sky=(ambient, ambient), ground=(0.0, 0.0, 0.0, 0.0), ground_tex=0.0
    )


def build_outdoor(
    spec: SequenceSpec, rng: np.random.Generator, extent: tuple[float, float, float]
) -> Scene:
    """A street: road and sidewalks (ground plane), facades with windows, parked cars (some
    with hot engines), street lamps on poles, pedestrians, and the sky (no depth).

    Args:
        spec: ``day`` (warmer ambient, sun-heated road and facades, lamps off) or ``night``
            (colder ambient, very cold sky, hot lamps).
        rng: the sequence's generator.
        extent: ``(lane_half_width, z_min, z_max)`` of the vehicle path (m).
    """
    u = rng.uniform
    night = spec.condition == "night"
    ambient = u(274.0, 282.0) if night else u(288.0, 296.0)
    b = _Builder(rng, ambient)
    _, z_lo, z_hi = extent
    road = u(4.0, 5.0)  # half width: two lanes plus parking
    z_start, z_end = z_lo - 20.0, z_hi + 140.0
    # Night: buildings release stored heat; day: sun-heated, the sun-facing side more so.
    for side in (-1.0, 1.0):
        z = z_start
        x_front = side * (road + u(2.5, 4.0))
        while z < z_end:
            length_z, height = u(8.0, 25.0), u(5.0, 18.0)
            temp = ambient + (u(0.0, 2.5) if night else u(1.0, 5.0))
            faces = rng.uniform(-0.4, 0.4, 6)
            if not night and side < 0:
                faces[1] += u(2.0, 5.0)  # left facades' +x faces look at the sun side
            # Glass reflects the cold sky: windows colder than the wall.
            win = (-(u(3.0, 7.0) if night else u(2.0, 5.0)), u(2.0, 3.5), u(2.8, 3.4))
            b.box(
                (x_front, -height, z),
                (x_front + side * u(8.0, 12.0), 0.0, z + length_z),
                temp,
                "facade",
                tex=u(0.3, 0.6),
                faces=faces,
                window=win,
            )
            z += length_z + u(1.0, 6.0)
        # Parked cars along the curb; about half recently driven (hot engine, warm road).
        z = z_start + u(0.0, 5.0)
        while z < z_end:
            if u() < 0.6:
                _car(b, rng, side * (road - 1.0), z, night)
            z += u(5.5, 12.0)
        # Street lamps on poles along the sidewalk.
        z = z_start + u(0.0, 10.0)
        while z < z_end:
            _street_lamp(b, rng, side * (road + 0.6), z, night)
            z += u(18.0, 30.0)
        for _ in range(int(rng.integers(0, 3))):
            pz = u(z_lo + 5.0, z_hi + 30.0)
            b.person(side * (road + u(1.0, 2.0)), pz, ambient + u(14.0, 20.0), u(304.0, 307.0))
    horizon = ambient - (u(6.0, 10.0) if night else u(4.0, 8.0))
    zenith = ambient - (u(30.0, 40.0) if night else u(15.0, 25.0))
    ground = (
        road,
        u(1.0, 3.0) if night else u(6.0, 12.0),
        0.5 if night else u(3.0, 6.0),
        -0.8 if night else -3.0,
    )
    return b.build(has_ground=True, sky=(horizon, zenith), ground=ground, ground_tex=u(0.3, 0.6))


def _car(b: _Builder, rng: np.random.Generator, x: float, z: float, night: bool) -> None:
    u = rng.uniform
    length = u(4.0, 4.8)
    amb = b.ambient
    body = amb + (u(-2.0, 0.5) if night else u(3.0, 10.0))  # metal radiates to the night sky
    b.box((x - 0.9, -0.95, z), (x + 0.9, -0.25, z + length), body, "car", tex=0.3)
    cab0 = z + u(0.25, 0.35) * length
    b.box(
        (x - 0.8, -1.45, cab0),
        (x + 0.8, -0.95, cab0 + 0.45 * length),
        amb - u(3.0, 6.0),
        "car",
        tex=0.3,
        hot=True,
    )
    if u() < 0.5:  # engine still hot: the hood and the road below it
        front = rng.choice([0.0, 1.0])
        hz = z + front * (length - 1.1)
        temp = u(315.0, 335.0)
        b.box((x - 0.85, -0.97, hz), (x + 0.85, -0.95, hz + 1.1), temp, "engine", tex=0.5, hot=True)
        b.halo((x, -0.3, hz + 0.55), 6.0, 0.9)


def _street_lamp(b: _Builder, rng: np.random.Generator, x: float, z: float, night: bool) -> None:
    u = rng.uniform
    height = u(6.0, 8.0)
    b.box(
        (x - 0.08, -height, z - 0.08),
        (x + 0.08, 0.0, z + 0.08),
        b.ambient + u(-1.0, 1.0),
        "pole",
        tex=0.2,
    )
    inward = -np.sign(x)
    arm_end = x + inward * 1.3
    b.box(
        (x, -height, z - 0.05),
        (arm_end, -height + 0.1, z + 0.05),
        b.ambient + u(-1.0, 1.0),
        "pole",
        tex=0.2,
    )
    temp = u(330.0, 370.0) if night else b.ambient + u(2.0, 5.0)
    b.box(
        (arm_end - 0.25, -height + 0.1, z - 0.15),
        (arm_end + 0.25, -height + 0.25, z + 0.15),
        temp,
        "street_lamp",
        tex=0.4,
        hot=night,
    )
    if night:
        b.halo((arm_end, -height + 0.2, z), 0.08 * (temp - b.ambient), 0.5)
