"""Vectorized ray casting and thermal shading of one sequence; the in-memory library API.

One ray per pixel centre through ``K⁻¹ [u, v, 1]ᵀ``: with the unnormalized direction whose camera
z-component is 1, the ray parameter of the first hit *is* the z-depth (not the ray length), the
depth convention of the raw layout. Boxes are intersected with the slab method, each over the
pixel block its projected corners cover (objects far away or off to the side cost little).

Example:
    >>> from thermodepth.params import load_params  # doctest: +SKIP
    >>> seq = render_sequence("indoor_robust_global", load_params().synth, 3)  # doctest: +SKIP
    >>> seq.frames.dtype, seq.frames.shape  # doctest: +SKIP
    (dtype('uint16'), (3, 256, 320))
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from thermodepth.camera import centred_intrinsics, project_points, unit_depth_rays
from thermodepth.params import SynthParams
from thermodepth.synth.radiometry import Response, get_response, temperature_to_counts
from thermodepth.synth.scenes import FIRST_BOX_ID, GROUND_ID, Scene, build_indoor, build_outdoor
from thermodepth.synth.sensor import Sensor, expose, make_sensor
from thermodepth.synth.sequences import SequenceSpec, parse_sequence, sequence_seed, space_seed
from thermodepth.synth.spaces import indoor_space, street_route
from thermodepth.synth.trajectories import (
    SampledTrajectory,
    Trajectory,
    make_shared_trajectory,
    make_trajectory,
    route_travel,
)

# Horizontal field of view of the synthetic camera (deg); ViViD's thermal camera is ≈ 50–60°.
HFOV_DEG = 60.0
# Rays start this far in front of the centre (m): no self-hits, nothing closer is visible.
NEAR_M = 0.05
# Texture prefilter: Gaussian of this many pixels (≈ a pixel's box footprint) so that fine
# texture far away averages out instead of aliasing into flicker.
PREFILTER_PX = 0.4
# Independent random streams of a sequence (SeedSequence spawn keys).
_STREAM_TRAJECTORY, _STREAM_SCENE, _STREAM_SENSOR, _STREAM_FRAME = 0, 1, 2, 3


@dataclass(frozen=True)
class SequenceData:
    """A rendered sequence in memory (what :func:`write_dataset` writes to the raw layout).

    Attributes:
        name: sequence name.
        frames: uint16 ``[N, H, W]`` raw values (``synth.sensor``'s units: 14-bit counts by
            default).
        depth: float32 ``[N, H, W]`` z-depth (m), 0 = no measurement (sky, beyond range).
        poses: float64 ``[N, 3, 4]`` camera-to-world ``[R | t]``.
        K: float64 ``[3, 3]`` intrinsics at the rendered resolution.
        speeds: float64 ``[N]`` per-frame speed (m/s), as ``avg_velocity_thermal.txt``.
        temperature: float32 ``[N, H, W]`` scene temperature (K) before the sensor (no blur,
            no noise): ground truth for heat-map views.
        ambient: the sequence's ambient temperature (K).
        scene: the rendered :class:`~thermodepth.synth.scenes.Scene`.
    """

    name: str
    frames: np.ndarray
    depth: np.ndarray
    poses: np.ndarray
    K: np.ndarray
    speeds: np.ndarray
    temperature: np.ndarray
    ambient: float
    scene: Scene


@dataclass(frozen=True)
class SequencePlan:
    """Everything about a sequence that is fixed before its frames are rendered."""

    spec: SequenceSpec
    seed: int
    K: np.ndarray
    shape: tuple[int, int]
    times: np.ndarray
    poses: np.ndarray
    speeds: np.ndarray
    trajectory: Trajectory | SampledTrajectory
    scene: Scene
    sensor: Sensor
    response: Response
    depth_range: float


def intrinsics(height: int, width: int) -> np.ndarray:
    """Pinhole ``K`` ``[3, 3]``: square pixels, :data:`HFOV_DEG` across the width, principal
    point at the image centre (:func:`thermodepth.camera.centred_intrinsics`)."""
    return centred_intrinsics(width / (2.0 * np.tan(np.deg2rad(HFOV_DEG) / 2)), height, width)


def _rng(seed: int, *key: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([seed, *key]))


def plan_sequence(name: str, params: SynthParams, num_frames: int | None = None) -> SequencePlan:
    """Draw scene, trajectory and sensor of sequence ``name`` (cheap: no rendering).

    ``num_frames`` (default: ``params.frames_per_sequence[scene]``) frames are planned. Scene and
    trajectory are sized for ``max(num_frames, configured)`` frames, so a shorter render is
    exactly a prefix of the configured sequence.

    ``synth.layout``: ``shared_space`` — the scene is the scene type's one space, drawn from the
    master seed (:mod:`thermodepth.synth.spaces`) under the sequence's condition, and the
    trajectory is planned through it from the sequence's seed; ``unseen_rooms`` — a room or
    street of the sequence's own, built around its closed-form trajectory.
    """
    spec = parse_sequence(name)
    configured = params.frames_per_sequence[spec.scene]
    n = configured if num_frames is None else num_frames
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError(f"num_frames must be a positive integer, got {num_frames!r}")
    seed = sequence_seed(params.seed, name)
    duration = max(n, configured) / params.fps
    traj: Trajectory | SampledTrajectory
    if params.layout == "unseen_rooms":
        traj = make_trajectory(spec, _rng(seed, _STREAM_TRAJECTORY))
        extent = traj.extent(duration)
        build = build_indoor if spec.scene == "indoor" else build_outdoor
        scene = build(spec, _rng(seed, _STREAM_SCENE), extent)
    elif params.layout == "shared_space":
        shared = space_seed(params.seed, spec.scene)
        space = (
            indoor_space(shared)
            if spec.scene == "indoor"
            else street_route(shared, route_travel(duration), params.street == "crossing")
        )
        traj = make_shared_trajectory(spec, _rng(seed, _STREAM_TRAJECTORY), space, duration)
        scene = space.scene(spec.condition)
    else:
        raise ValueError(f"unknown synth.layout {params.layout!r}")
    shape = (params.height, params.width)
    # synth.sensor changes the response only: scene, trajectory and every random draw stay
    # the same (the sensor's draws are scaled by the response's slope).
    response = get_response(params.sensor)
    sensor = make_sensor(
        _rng(seed, _STREAM_SENSOR), shape, scene.ambient, params.netd, params.blur_sigma, response
    )
    times = np.arange(n) / params.fps
    return SequencePlan(
        spec=spec,
        seed=seed,
        K=intrinsics(*shape),
        shape=shape,
        times=times,
        poses=traj.poses(times),
        speeds=traj.speeds(times, params.fps),
        trajectory=traj,
        scene=scene,
        sensor=sensor,
        response=response,
        depth_range=params.depth_range[spec.scene],
    )


def iter_frames(plan: SequencePlan) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Render the planned frames one at a time: ``(raw uint16 [H, W], depth float32 [H, W],
    temperature float32 [H, W])``. Frame ``i``'s noise comes from its own generator."""
    rays_cam = camera_rays(plan.K, plan.shape)
    for i, (t, pose) in enumerate(zip(plan.times, plan.poses, strict=True)):
        temp, depth = render_view(plan.scene, pose, plan.K, rays_cam, plan.depth_range)
        counts = temperature_to_counts(temp, plan.response)
        raw = expose(counts, plan.sensor, float(t), _rng(plan.seed, _STREAM_FRAME, i))
        yield raw, depth, temp


def render_sequence(name: str, params: SynthParams, num_frames: int | None = None) -> SequenceData:
    """Render sequence ``name`` in memory (the same bytes :func:`write_dataset` writes).

    Args:
        name: a ViViD sequence name or ``indoor_val<k>``/``outdoor_val<k>``
            (:func:`thermodepth.synth.sequences.parse_sequence`).
        params: the ``synth`` section (resolution, frames, seed, sensor).
        num_frames: render only the first ``num_frames`` frames (default: all configured).

    Returns:
        :class:`SequenceData` with frames ``[N, H, W]`` uint16, depth, poses ``[N, 3, 4]``, K,
        speeds ``[N]`` and the scene temperature.
    """
    plan = plan_sequence(name, params, num_frames)
    n, (h, w) = plan.times.size, plan.shape
    frames = np.empty((n, h, w), np.uint16)
    depth = np.empty((n, h, w), np.float32)
    temperature = np.empty((n, h, w), np.float32)
    for i, (raw, d, temp) in enumerate(iter_frames(plan)):
        frames[i], depth[i], temperature[i] = raw, d, temp
    return SequenceData(
        name=name,
        frames=frames,
        depth=depth,
        poses=plan.poses,
        K=plan.K,
        speeds=plan.speeds,
        temperature=temperature,
        ambient=plan.scene.ambient,
        scene=plan.scene,
    )


def camera_rays(K: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """float32 ``[2, H, W]``: :func:`thermodepth.camera.unit_depth_rays` (x and y of
    ``K⁻¹ [u, v, 1]ᵀ``, z = 1, through pixel centres) at the renderer's precision."""
    return unit_depth_rays(K, *shape).astype(np.float32)


def render_view(
    scene: Scene, pose: np.ndarray, K: np.ndarray, rays_cam: np.ndarray, depth_range: float
) -> tuple[np.ndarray, np.ndarray]:
    """Scene temperature and z-depth seen from camera-to-world ``pose [3, 4]``.

    Args:
        rays_cam: ``[2, H, W]`` from :func:`camera_rays` (camera-frame x, y at z = 1).

    Returns:
        ``(temperature float32 [H, W] in K, depth float32 [H, W] in m, 0 = no measurement)``.
    """
    if pose.shape != (3, 4):
        raise ValueError(f"render_view: pose must be [3, 4], got {pose.shape}")
    R, origin = pose[:, :3], pose[:, 3]
    # World directions, one array per axis (structure of arrays: contiguous float32 vector ops
    # are several times faster here than [N, 3] rows with tiny matrix products).
    r32 = R.astype(np.float32)
    dirs = [r32[a, 0] * rays_cam[0] + r32[a, 1] * rays_cam[1] + r32[a, 2] for a in range(3)]
    t, ids = _cast(scene, R, origin, K, dirs)
    temp = _shade(scene, R, origin, K, dirs, t, ids)
    depth = np.where((ids > 0) & (t <= depth_range), t, np.float32(0)).astype(np.float32)
    return temp, depth


def _cast(
    scene: Scene, R: np.ndarray, origin: np.ndarray, K: np.ndarray, dirs: list[np.ndarray]
) -> tuple[np.ndarray, np.ndarray]:
    """First hit of every ray: ``(t float32 [H, W], surface id int32 [H, W])``; id 0 = none."""
    h, w = dirs[0].shape
    best = np.full((h, w), np.inf, np.float32)
    ids = np.zeros((h, w), np.int32)
    o = origin.astype(np.float32)
    with np.errstate(divide="ignore"):
        inv = [np.float32(1.0) / d for d in dirs]
    if scene.has_ground:
        # Ground plane y = 0 below the camera (y down): hit where the ray goes down.
        with np.errstate(invalid="ignore"):
            tg = -o[1] * inv[1]
        hit = (dirs[1] > 0) & (tg > NEAR_M)
        best[hit] = tg[hit]
        ids[hit] = GROUND_ID
    lo32, hi32 = scene.box_min.astype(np.float32), scene.box_max.astype(np.float32)
    for m, block in _box_blocks(scene, R, origin, K, (h, w)):
        sl = (slice(block[0], block[1]), slice(block[2], block[3]))
        near, far = [], []
        with np.errstate(invalid="ignore"):
            for a in range(3):
                iv = inv[a][sl]
                t1 = (lo32[m, a] - o[a]) * iv
                t2 = (hi32[m, a] - o[a]) * iv
                # fmin/fmax ignore the NaN of 0·inf (a ray on a slab plane, parallel to it).
                near.append(np.fmin(t1, t2))
                far.append(np.fmax(t1, t2))
            t_in = np.fmax(np.fmax(near[0], near[1]), near[2])
            t_out = np.fmin(np.fmin(far[0], far[1]), far[2])
        if scene.interior[m]:
            tt, hit = t_out, t_out > NEAR_M  # seen from inside: the exit point is the wall
        else:
            tt, hit = t_in, (t_in <= t_out) & (t_in > NEAR_M)
        b = best[sl]
        closer = hit & (tt < b)
        b[closer] = tt[closer]
        ids[sl][closer] = FIRST_BOX_ID + m
    return best, ids


def _pixel_block(
    u: np.ndarray, v: np.ndarray, shape: tuple[int, int]
) -> tuple[int, int, int, int] | None:
    """Pixel block ``(v0, v1, u0, u1)`` covering the projections ``(u, v)`` ``[P]`` of points
    (all in front of the camera), clipped to the image; None if it is empty."""
    h, w = shape
    u0, u1 = max(int(np.floor(u.min())), 0), min(int(np.ceil(u.max())) + 1, w)
    v0, v1 = max(int(np.floor(v.min())), 0), min(int(np.ceil(v.max())) + 1, h)
    if u0 >= u1 or v0 >= v1:
        return None
    return v0, v1, u0, u1


def _box_blocks(
    scene: Scene, R: np.ndarray, origin: np.ndarray, K: np.ndarray, shape: tuple[int, int]
) -> list[tuple[int, tuple[int, int, int, int]]]:
    """``(box index, (v0, v1, u0, u1))`` for every box in view: the pixel block it can cover.

    A convex body projects inside the bounding rectangle of its projected corners when all
    corners are in front of the camera; a box straddling the camera plane (or the room, seen
    from inside) gets the full image; a box entirely behind is skipped. Vectorized over boxes.
    """
    h, w = shape
    corners = np.where(_CORNERS[None], scene.box_max[:, None], scene.box_min[:, None])
    cam = (corners - origin) @ R  # [M, 8, 3]: Rᵀ (X − c) for each corner
    z = cam[..., 2]
    front = np.all(z > NEAR_M, axis=1)
    full = scene.interior | (~front & np.any(z > NEAR_M, axis=1))
    with np.errstate(divide="ignore", invalid="ignore"):  # corners behind: not used below
        u, v = project_points(K, cam)
    out: list[tuple[int, tuple[int, int, int, int]]] = []
    for m in np.flatnonzero(front | full):
        block = (0, h, 0, w) if full[m] else _pixel_block(u[m], v[m], shape)
        if block is not None:
            out.append((int(m), block))
    return out


_CORNERS = np.array([[i >> 2 & 1, i >> 1 & 1, i & 1] for i in range(8)], bool)


def _pulse(x: np.ndarray, a: float, b: float, width: np.ndarray) -> np.ndarray:
    """Box ``[a, b]`` indicator convolved with a box of ``width`` (an anti-aliased step pair)."""
    return np.clip((x - a) / width + 0.5, 0, 1) - np.clip((x - b) / width + 0.5, 0, 1)


def _shade(
    scene: Scene,
    R: np.ndarray,
    origin: np.ndarray,
    K: np.ndarray,
    dirs: list[np.ndarray],
    t: np.ndarray,
    ids: np.ndarray,
) -> np.ndarray:
    """Temperature (K) of the first hit of every ray, float32 ``[H, W]`` (the model is in the
    docstring of :mod:`thermodepth.synth.scenes`)."""
    h, w = ids.shape
    f32 = np.float32
    sky = ids == 0
    tv = np.where(sky, f32(0), t)
    X = [f32(origin[a]) + tv * dirs[a] for a in range(3)]
    norm = np.sqrt(dirs[0] ** 2 + dirs[1] ** 2 + dirs[2] ** 2)

    # Which face was hit: the box plane nearest to the hit point (ground and sky: the −y face).
    # Faces are numbered 2·axis + side (side 0: the min plane, 1: the max plane).
    box = ids >= FIRST_BOX_ID
    m = np.where(box, ids - FIRST_BOX_ID, 0)
    lo, hi = scene.box_min.astype(f32), scene.box_max.astype(f32)
    near_plane, side = [], []
    for a in range(3):
        d_lo, d_hi = np.abs(X[a] - lo[m, a]), np.abs(X[a] - hi[m, a])
        near_plane.append(np.minimum(d_lo, d_hi))
        side.append(d_hi < d_lo)
    axis = np.where(
        (near_plane[0] <= near_plane[1]) & (near_plane[0] <= near_plane[2]),
        0,
        np.where(near_plane[1] <= near_plane[2], 1, 2),
    )
    axis = np.where(box, axis, 1)
    face = 2 * axis + np.where(box, np.choose(axis, side), 0)
    temp = scene.base_temp.astype(f32)[ids] + scene.face_offset.astype(f32)[ids, face]

    # Pixel footprint on the surface (m): distance / focal / cos(incidence).
    cos_inc = np.abs(np.choose(axis, dirs)) / norm
    footprint = tv * norm / f32(K[0, 0]) / np.maximum(cos_inc, f32(0.15))

    # Texture: plane waves glued to the surface, each prefiltered by a Gaussian of the pixel
    # footprint (attenuation exp(-(k σ)² / 2)) so that fine texture far away does not alias.
    tex = np.zeros((h, w), f32)
    phases = scene.texture_phase.T.astype(f32)  # [N_WAVES, S]: one 1-D gather per wave
    for j, (kv, amp) in enumerate(zip(scene.wave_vec, scene.wave_amp, strict=True)):
        kn = f32(np.linalg.norm(kv) * PREFILTER_PX)
        arg = f32(kv[0]) * X[0] + f32(kv[1]) * X[1] + f32(kv[2]) * X[2] + phases[j][ids]
        tex += f32(amp) * np.sin(arg) * np.exp(f32(-0.5) * (kn * footprint) ** 2)
    temp += scene.texture_amp.astype(f32)[ids] * tex

    # Halos around hot objects (3-D Gaussians) on ordinary surfaces, over the pixel block the
    # halo's 3-sigma bounding box projects to.
    gain = scene.halo_gain.astype(f32)[ids]
    for c, a, s in zip(scene.hot_center, scene.hot_amp, scene.hot_sigma, strict=True):
        r = 3.0 * s
        cube = c + r * (2.0 * _CORNERS - 1.0)
        cam = (cube - origin) @ R
        if np.all(cam[:, 2] <= NEAR_M):
            continue
        straddles = np.any(cam[:, 2] <= NEAR_M)
        block = (0, h, 0, w) if straddles else _pixel_block(*project_points(K, cam), (h, w))
        if block is None:
            continue
        sl = (slice(block[0], block[1]), slice(block[2], block[3]))
        d2 = (X[0][sl] - f32(c[0])) ** 2 + (X[1][sl] - f32(c[1])) ** 2 + (X[2][sl] - f32(c[2])) ** 2
        temp[sl] += gain[sl] * f32(a) * np.exp(f32(-0.5 / s**2) * d2)

    # Facade windows on the faces looking at the road (±x for the main street, ±z for a cross
    # street: Scene.window_axis), a grid in (position along the facade, height).
    win = (scene.window[ids, 0] != 0) & (axis == scene.window_axis[ids]) & box
    if np.any(win):
        sid = ids[win]
        dT, sx, sy = scene.window[sid].T
        fp = footprint[win]
        along = np.where(axis[win] == 0, 2, 0)  # the grid runs along z on ±x faces, else x
        start = scene.box_min[sid - FIRST_BOX_ID, along]
        uu = np.mod(np.where(along == 2, X[2][win], X[0][win]) - start, sx) / sx
        vv = np.mod(-X[1][win], sy) / sy
        pat = _pulse(uu, 0.25, 0.75, np.clip(fp / sx, 1e-3, 0.25))
        pat *= _pulse(vv, 0.35, 0.8, np.clip(fp / sy, 1e-3, 0.2))
        temp[win] += (dT * pat).astype(f32)

    # Ground: road vs sidewalk, dashed centre line (a cross street's too, none on the crossing).
    gnd = ids == GROUND_ID
    if np.any(gnd):
        xg, zg, fp = X[0][gnd], X[2][gnd], np.maximum(footprint[gnd], f32(1e-3))
        half = scene.road_half_width
        road = _pulse(xg, -half, half, fp)
        line = _pulse(xg, -0.07, 0.07, fp)
        line *= _pulse(np.mod(zg, 6.0) / 6.0, 0.25, 0.75, np.clip(fp / 6.0, 1e-3, 0.25))
        if scene.crossing_z is not None:
            zc = zg - f32(scene.crossing_z)
            cross = _pulse(zc, -half, half, fp)
            cross_line = _pulse(zc, -0.07, 0.07, fp)
            cross_line *= _pulse(np.mod(xg, 6.0) / 6.0, 0.25, 0.75, np.clip(fp / 6.0, 1e-3, 0.25))
            line = line * (1 - cross) + cross_line * (1 - road)
            road = np.maximum(road, cross)
        g = scene.sidewalk_dT + (scene.road_dT - scene.sidewalk_dT) * road
        temp[gnd] += (g + scene.marking_dT * line).astype(f32)

    if np.any(sky):
        elev = np.sqrt(np.clip(-dirs[1][sky] / norm[sky], 0.0, 1.0))
        temp[sky] = scene.sky_horizon + (scene.sky_zenith - scene.sky_horizon) * elev
    return temp
