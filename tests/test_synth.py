"""Synthetic raw-thermal source: geometry/pose/intrinsics conventions via an independent warp,
the paper's raw-vs-normalized phenomena, determinism, parameter errors and the raw layout."""

from __future__ import annotations

import dataclasses
import hashlib
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from thermodepth.camera import centred_intrinsics
from thermodepth.config import ParamsError, from_mapping, to_dict
from thermodepth.data import layout
from thermodepth.data.extract import select_frames
from thermodepth.fileio import OUTPUT_MARKER
from thermodepth.params import SynthParams, load_params
from thermodepth.synth import (
    default_sequence_names,
    parse_sequence,
    plan_sequence,
    render_sequence,
    write_dataset,
)
from thermodepth.synth.radiometry import (
    counts_to_temperature,
    response_slope,
    temperature_to_counts,
)
from thermodepth.synth.render import camera_rays, render_view
from thermodepth.synth.sensor import expose
from thermodepth.synth.sequences import space_seed
from thermodepth.synth.spaces import indoor_space

ROOT = Path(__file__).resolve().parents[1]


def small(**overrides: object) -> SynthParams:
    """Default params at a small size (fast), with overrides."""
    base = dict(
        seed=0,
        layout="shared_space",
        street="straight",
        height=64,
        width=80,
        frames_per_sequence={"indoor": 12, "outdoor": 12},
        fps=10.0,
        num_val_sequences=1,
        netd=0.05,
        blur_sigma=0.7,
        sensor="flir14",
        depth_range={"indoor": 20.0, "outdoor": 100.0},
        workers=1,
    )
    base.update(overrides)
    return SynthParams(**base)  # type: ignore[arg-type]


# --- independent numpy warp (the check of depth, pose and K conventions) ------------------------


def _bilinear(img: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    u0, v0 = np.floor(u).astype(int), np.floor(v).astype(int)
    a, b = u - u0, v - v0
    f = img.astype(np.float64)
    return (
        f[v0, u0] * (1 - a) * (1 - b)
        + f[v0, u0 + 1] * a * (1 - b)
        + f[v0 + 1, u0] * (1 - a) * b
        + f[v0 + 1, u0 + 1] * a * b
    )


def warp_to_target(
    tgt_depth: np.ndarray,
    ref_img: np.ndarray,
    ref_depth: np.ndarray,
    ref_T_tgt: np.ndarray,
    K: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, float]:
    """Sample ``ref_img`` at the projection of every target pixel:
    ``(values [H, W], valid [H, W], fraction of smooth in-view pixels whose depth agrees)``.

    Valid: GT depth present, lands inside the reference image, not occluded there (the
    reference GT depth agrees with the projected depth), away from depth discontinuities.
    """
    h, w = tgt_depth.shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T
    pts = rays * tgt_depth[..., None]  # z-depth times a ray with z = 1
    ref_pts = pts @ ref_T_tgt[:3, :3].T + ref_T_tgt[:3, 3]
    z = ref_pts[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        pu = K[0, 0] * ref_pts[..., 0] / z + K[0, 2]
        pv = K[1, 1] * ref_pts[..., 1] / z + K[1, 2]
    inside = (tgt_depth > 0) & (z > 0.1) & (pu >= 1) & (pu < w - 2) & (pv >= 1) & (pv < h - 2)
    pu_s, pv_s = np.where(inside, pu, 1.0), np.where(inside, pv, 1.0)
    # Inverse depth is affine on planes, so its bilinear interpolation is exact there.
    ref_inv = _bilinear(np.where(ref_depth > 0, 1.0 / np.maximum(ref_depth, 1e-6), 0.0), pu_s, pv_s)
    visible = inside & (np.abs(ref_inv * z - 1.0) < 0.01)

    def smooth(d: np.ndarray) -> np.ndarray:
        # No depth edge within 2 px: inverse depth is affine in (u, v) on a plane, so its second
        # differences vanish there and are large at occlusion boundaries and creases.
        inv = np.where(d > 0, 1.0 / np.maximum(d, 1e-6), 0.0).astype(np.float32)
        lap = np.abs(cv2.Laplacian(inv, cv2.CV_32F, ksize=1))
        edge = (lap > 0.02 * np.maximum(inv, 1e-3)) | (d <= 0)
        return cv2.dilate(edge.astype(np.uint8), np.ones((5, 5), np.uint8)) == 0

    ok = smooth(ref_depth)[np.rint(pv_s).astype(int), np.rint(pu_s).astype(int)]
    valid = visible & smooth(tgt_depth) & ok
    # GT depth consistency: where both views see smooth surfaces, the reference GT depth must
    # equal the projected target depth (few pixels are occluded between nearby frames).
    smooth_inside = inside & smooth(tgt_depth) & ok
    consistent = float(np.sum(valid)) / max(float(np.sum(smooth_inside)), 1.0)
    return np.where(valid, _bilinear(ref_img, pu_s, pv_s), 0.0), valid, consistent


def relative(poses: np.ndarray, tgt: int, ref: int) -> np.ndarray:
    """``ref_T_tgt = inv(world_T_ref) @ world_T_tgt`` (docs/architecture.md)."""

    def h(p: np.ndarray) -> np.ndarray:
        return np.vstack([p, [0, 0, 0, 1]])

    return np.linalg.inv(h(poses[ref])) @ h(poses[tgt])


@pytest.mark.parametrize(
    ("name", "gap"),
    # Indoor: 3 frames of shaky handheld motion (~7 cm, ~7°); outdoor: one frame (~0.8 m).
    [("indoor_unstable_global", 3), ("outdoor_robust_night1", 1), ("outdoor_robust_day2", 1)],
)
def test_gt_warp_reproduces_frames_at_noise_level(name: str, gap: int) -> None:
    params = small(height=96, width=120)
    seq = render_sequence(name, params, num_frames=4)
    sensor = plan_sequence(name, params, 4).sensor
    tgt, ref = 0, gap
    warped, valid, consistent = warp_to_target(
        seq.depth[tgt], seq.frames[ref], seq.depth[ref], relative(seq.poses, tgt, ref), seq.K
    )
    assert valid.mean() > 0.2, "too few pixels to judge the warp"
    assert consistent > 0.95  # GT depth of both frames agrees under the GT relative pose
    res = np.abs(warped - seq.frames[tgt].astype(np.float64))[valid]
    # Two independent frames' worth of temporal noise and (moved) fixed pattern: the
    # noise floor of a perfect warp. |N(0, s)| has median 0.674 s.
    floor = np.sqrt(2 * (sensor.noise_std**2 + float(np.var(sensor.offset))))
    assert np.median(res) < 1.2 * 0.674 * floor
    # The same check with a wrong pose (the target's own: the reference pixel at the same
    # place) must fail clearly (mean: edges and hot objects carry the misalignment, the
    # low-contrast walls in between hardly do).
    res_w = np.abs(seq.frames[ref].astype(np.float64) - seq.frames[tgt])[valid]
    assert np.mean(res_w) > 2.0 * np.mean(res)


def test_depth_is_z_depth_of_a_known_plane() -> None:
    # Indoor rooms are boxes: the floor is the plane y = 0 (world, y down). With the camera at
    # height h, a floor pixel's z-depth is h / y_ray in camera coordinates for a level camera;
    # in general, back-projected floor pixels must land on y = 0 in the world.
    seq = render_sequence("indoor_robust_local", small(), num_frames=2)
    K, pose, depth = seq.K, seq.poses[0], seq.depth[0]
    h, w = depth.shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T
    world = (rays * depth[..., None]) @ pose[:, :3].T + pose[:, 3]
    floor_rows = world[-3:, w // 3 : 2 * w // 3]  # bottom rows, central columns: the floor
    assert np.allclose(floor_rows[..., 1], 0.0, atol=2e-3)
    assert np.all(depth[-3:] > 0)


# --- the paper's phenomena --------------------------------------------------------------------


@pytest.mark.parametrize(
    ("name", "gap"), [("indoor_aggresive_dark", 5), ("outdoor_robust_night1", 3)]
)
def test_per_frame_normalization_breaks_consistency_raw_keeps_it(name: str, gap: int) -> None:
    seq = render_sequence(name, small(height=96, width=120), num_frames=40)
    span = np.ptp(seq.frames.reshape(len(seq.frames), -1).astype(np.float64), axis=1)
    change = np.abs(np.log(span[gap:] / span[:-gap]))
    t = int(np.argmax(change))
    # A hot object enters or leaves: the per-frame range changes by a third or more.
    assert np.exp(change[t]) > 1.3
    warped, valid, _ = warp_to_target(
        seq.depth[t],
        seq.frames[t + gap],
        seq.depth[t + gap],
        relative(seq.poses, t, t + gap),
        seq.K,
    )
    assert valid.mean() > 0.1
    a, b = seq.frames[t].astype(np.float64), seq.frames[t + gap].astype(np.float64)
    # Raw, on one fixed scale for both frames (the pair's joint range) vs per-frame min–max.
    lo, hi = min(a.min(), b.min()), max(a.max(), b.max())
    raw_change = np.abs(warped - a)[valid] / (hi - lo)
    norm_a = (a - a.min()) / np.ptp(a)
    norm_warped = (warped - b.min()) / np.ptp(b)
    norm_change = np.abs(norm_warped - norm_a)[valid]
    assert np.median(norm_change) > 5 * np.median(raw_change)


@pytest.mark.parametrize("name", ["indoor_robust_varying", "outdoor_robust_night1"])
def test_raw_histogram_is_sparse(name: str) -> None:
    seq = render_sequence(name, small(height=96, width=120), num_frames=20)
    # Frames that see a hot object (a wide range): most pixels sit in a small part of the
    # range and few pixels spread over most of it (paper, Sec. III-B, Fig. 3 (d)).
    frames = [f.astype(np.float64).ravel() for f in seq.frames]
    wide = [f for f in frames if np.ptp(f) > 1000]
    assert len(wide) >= len(frames) // 2
    for f in wide:
        hist, _ = np.histogram(f, bins=100, range=(f.min(), f.max()))
        # The fullest bins, taken until they hold 90 % of the pixels, cover < 20 % of the
        # range; the other 10 % of the pixels spread over the remaining > 80 %.
        fullest = np.cumsum(np.sort(hist)[::-1])
        assert np.searchsorted(fullest, 0.9 * f.size) + 1 <= 20
        # ... and most of TCTR's 30 bins are (near) empty: a sparse, gappy histogram.
        hist30, _ = np.histogram(f, bins=30, range=(f.min(), f.max()))
        assert np.sum(hist30 < 0.002 * f.size) >= 10


def test_scene_within_few_kelvin_of_ambient_with_hot_and_cold_objects() -> None:
    seq = render_sequence("indoor_robust_global", small(), num_frames=6)
    dev = seq.temperature - seq.ambient
    assert np.median(np.abs(dev)) < 2.0
    assert np.max(dev) > 20.0  # lamps, radiators
    labels = seq.scene.summary()
    assert {"lamp", "radiator"} & set(labels)
    night = render_sequence("outdoor_robust_night1", small(), num_frames=2)
    sky = night.depth == 0
    assert np.all(night.temperature[sky & (np.arange(64)[None, :, None] < 10)] < night.ambient - 5)


def test_radiometry_roundtrip_and_slope() -> None:
    t = np.linspace(240.0, 380.0, 50)
    assert np.allclose(counts_to_temperature(temperature_to_counts(t)), t, atol=1e-9)
    eps = 1e-4
    numeric = (temperature_to_counts(t + eps) - temperature_to_counts(t - eps)) / (2 * eps)
    assert np.allclose(response_slope(t), numeric, rtol=1e-6)
    assert temperature_to_counts(400.0) < layout.RAW_MAX  # 14-bit range holds hot lamps
    assert np.all(np.diff(response_slope(t)) > 0)  # Planck: hotter → more counts per kelvin


def test_temporal_noise_is_netd_and_fixed_pattern_is_fixed() -> None:
    plan = plan_sequence("indoor_robust_local", small(height=128, width=160, netd=0.05), 1)
    ambient_counts = np.full((128, 160), float(temperature_to_counts(plan.scene.ambient)))
    a = expose(ambient_counts, plan.sensor, 0.0, np.random.default_rng(1)).astype(np.float64)
    b = expose(ambient_counts, plan.sensor, 0.0, np.random.default_rng(2)).astype(np.float64)
    # Frame difference of a static scene: only temporal noise is left, sqrt(2) NETD in kelvin.
    netd_k = np.std(a - b) / np.sqrt(2) / float(response_slope(plan.scene.ambient))
    assert netd_k == pytest.approx(0.05, rel=0.05)
    # The fixed pattern survives averaging over time; temporal noise does not.
    assert np.corrcoef((a - a.mean()).ravel(), (b - b.mean()).ravel())[0, 1] > 0.2


# --- trajectories and sizes -------------------------------------------------------------------


def test_default_sequences_survive_extraction_subsampling() -> None:
    params = load_params(ROOT / "params.yaml")
    names = default_sequence_names(params.synth.num_val_sequences)
    assert len(names) == 14 + 2 * params.synth.num_val_sequences
    for name in names:
        plan = plan_sequence(name, params.synth)
        kept = select_frames(plan.speeds, params.extract.min_speed)
        # groups t ± 5 (mapping.interval) and 5-frame pose snippets need ≳ 30 kept frames
        assert kept.size >= 30, (name, kept.size)


def _group_motion(poses: np.ndarray, interval: int) -> tuple[np.ndarray, np.ndarray]:
    """Rotation angle (deg) and translation (m) between frames t and t + interval."""
    rot, pos = poses[:, :, :3], poses[:, :, 3]
    rel = np.einsum("nji,njk->nik", rot[:-interval], rot[interval:])  # R_t^T R_{t+i}
    cos = np.clip((np.trace(rel, axis1=1, axis2=2) - 1) / 2, -1, 1)
    return np.degrees(np.arccos(cos)), np.linalg.norm(pos[interval:] - pos[:-interval], axis=1)


def test_default_group_motion_fits_the_photometric_basin() -> None:
    """The default data must be learnable: between a target and its references
    (mapping.interval apart after extraction) the motion stays small enough for the photometric
    loss to find it, and the translation big enough to carry parallax. With the first default
    (10 fps, faster yaw: aggresive median 34 deg per group) training stayed at the constant
    baseline; these bounds are the measured ones of the current default with some margin."""
    params = load_params(ROOT / "params.yaml")
    interval = params.mapping.interval
    limits = {"robust": 3.0, "unstable": 3.5, "aggresive": 8.0}  # median rotation, deg
    print(f"\nper-group motion (t, t+{interval} kept frames), {params.synth.layout}:")
    for name in default_sequence_names(params.synth.num_val_sequences):
        spec = parse_sequence(name)
        plan = plan_sequence(name, params.synth)
        kept = select_frames(plan.speeds, params.extract.min_speed)
        angle, dist = _group_motion(plan.poses[kept], interval)
        p90 = np.percentile(angle, 90)
        print(
            f"{name:24s} rotation median {np.median(angle):5.2f} p90 {p90:5.2f} max"
            f" {angle.max():5.2f} deg, translation median {np.median(dist):.3f} m,"
            f" mean speed {plan.speeds.mean():.2f} m/s"
        )
        if spec.scene == "outdoor":
            assert np.median(angle) < 1.5, (name, np.median(angle))
            assert 0.4 < np.median(dist) < 2.0, (name, np.median(dist))
        else:
            assert np.median(angle) < limits[spec.motion], (name, np.median(angle))
            assert 0.05 < np.median(dist) < 0.5, (name, np.median(dist))


def test_speeds_match_poses_and_motion_flavours() -> None:
    params = small(frames_per_sequence={"indoor": 40, "outdoor": 40})
    speeds = {}
    for name in ["indoor_robust_global", "indoor_aggresive_global", "outdoor_robust_day1"]:
        plan = plan_sequence(name, params)
        c = plan.poses[:, :, 3]
        step = np.linalg.norm(np.diff(c, axis=0), axis=1) * params.fps
        assert np.allclose(plan.speeds[1:], step, rtol=1e-9)
        rot = plan.poses[:, :, :3]
        assert np.allclose(rot @ rot.transpose(0, 2, 1), np.eye(3), atol=1e-9)
        speeds[name] = plan.speeds.mean()
    assert speeds["indoor_robust_global"] < speeds["indoor_aggresive_global"]
    assert speeds["outdoor_robust_day1"] > 2.0  # a vehicle, faster than any handheld walk
    assert speeds["indoor_aggresive_global"] < 1.5


def test_intrinsics_convention() -> None:
    K = plan_sequence("indoor_robust_global", small(), 1).K
    assert K[0, 2] == pytest.approx((80 - 1) / 2) and K[1, 2] == pytest.approx((64 - 1) / 2)
    assert K[0, 0] == K[1, 1] and K[2, 2] == 1.0


# --- determinism ------------------------------------------------------------------------------


def test_same_seed_same_bytes_and_prefix_property() -> None:
    a = render_sequence("indoor_unstable_dark", small(), num_frames=5)
    b = render_sequence("indoor_unstable_dark", small(), num_frames=5)
    assert np.array_equal(a.frames, b.frames) and np.array_equal(a.depth, b.depth)
    full = render_sequence("indoor_unstable_dark", small())
    assert np.array_equal(full.frames[:5], a.frames)
    assert np.array_equal(full.poses[:5], a.poses)
    other = render_sequence("indoor_unstable_dark", small(seed=1), num_frames=5)
    assert not np.array_equal(other.frames, a.frames)


def _digest(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


@pytest.mark.slow
def test_dataset_bytes_independent_of_workers_and_match_library(tmp_path: Path) -> None:
    params = small(height=24, width=32, frames_per_sequence={"indoor": 3, "outdoor": 3})
    one = write_dataset(tmp_path / "one", params)
    write_dataset(tmp_path / "two", dataclasses.replace(params, workers=2))
    assert _digest(tmp_path / "one") == _digest(tmp_path / "two")
    assert [r.name for r in one] == default_sequence_names(1)
    # One sequence rendered alone equals the same sequence in the full set.
    seq = render_sequence("outdoor_val1", params)
    root = tmp_path / "one" / "outdoor_val1"
    for i in range(3):
        stem = layout.frame_name(i + 1)
        png = cv2.imread(str(root / layout.RAW_THERMAL_DIR / f"{stem}.png"), cv2.IMREAD_UNCHANGED)
        assert png.dtype == np.uint16 and np.array_equal(png, seq.frames[i])
        depth = np.load(root / layout.RAW_DEPTH_DIR / f"{stem}.npy", allow_pickle=False)
        assert depth.dtype == np.float32 and np.array_equal(depth, seq.depth[i])
    poses = np.loadtxt(root / layout.RAW_POSES)
    assert np.allclose(poses.reshape(-1, 3, 4), seq.poses, atol=1e-8)


# --- layout -----------------------------------------------------------------------------------


def test_raw_layout_written(tmp_path: Path) -> None:
    params = small(
        height=24, width=32, frames_per_sequence={"indoor": 4, "outdoor": 2}, num_val_sequences=2
    )
    out = tmp_path / "raw"
    write_dataset(out, params)
    calib = yaml.safe_load((out / layout.RAW_CALIB).read_text())
    K = np.array(calib[layout.RAW_CALIB_KEY])
    assert K.shape == (3, 3) and K[0, 2] == pytest.approx(15.5)
    names = sorted(p.name for p in out.iterdir() if p.name not in ("calibration", OUTPUT_MARKER))
    assert names == sorted(default_sequence_names(2))
    assert "indoor_val2" in names and "outdoor_val2" in names
    for name in names:
        n = params.frames_per_sequence[parse_sequence(name).scene]
        seq = out / name
        pngs = layout.sorted_frames(seq / layout.RAW_THERMAL_DIR, ".png")
        npys = layout.sorted_frames(seq / layout.RAW_DEPTH_DIR, ".npy")
        assert [p.stem for p in pngs] == [layout.frame_name(i) for i in range(1, n + 1)]
        assert [p.stem for p in npys] == [p.stem for p in pngs]
        img = cv2.imread(str(pngs[0]), cv2.IMREAD_UNCHANGED)
        assert img.shape == (24, 32) and img.dtype == np.uint16 and img.max() < layout.RAW_MAX
        d = np.load(npys[0], allow_pickle=False)
        assert d.shape == (24, 32) and d.dtype == np.float32 and d.min() >= 0
        assert np.loadtxt(seq / layout.RAW_POSES, ndmin=2).shape == (n, 12)
        assert np.loadtxt(seq / layout.RAW_VELOCITY, ndmin=1).shape == (n,)
    assert not list(tmp_path.glob(".raw.*")), "temporary folder left behind"


# --- errors -----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("key", "value", "message"),
    [
        ("height", -5, "height"),
        ("width", 0, "width"),
        ("frames_per_sequence", {"indoor": 0, "outdoor": 4}, "frames_per_sequence.indoor"),
        ("frames_per_sequence", {"indoor": 4, "outdoor": 4, "forest": 4}, "forest"),
        ("frames_per_sequence", {"indoor": 4}, "outdoor"),
        ("depth_range", {"indoor": -1.0, "outdoor": 80.0}, "depth_range.indoor"),
        ("fps", 0.0, "fps"),
        ("workers", 0, "workers"),
        ("netd", -0.1, "netd"),
        ("num_val_sequences", -1, "num_val_sequences"),
        ("layout", "one_room", "layout"),
        ("street", "roundabout", "street"),
    ],
)
def test_bad_params_fail_with_a_clear_message(key: str, value: object, message: str) -> None:
    data = to_dict(small())
    data[key] = value
    with pytest.raises(ParamsError, match=message) as err:
        from_mapping(SynthParams, data, source="params.yaml", prefix="synth")
    assert "params.yaml: synth" in str(err.value)


def test_unknown_sequence_and_frame_count_fail_before_rendering(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="unknown synthetic sequence"):
        render_sequence("indoor_robust_sunny", small())
    with pytest.raises(ValueError, match="num_frames"):
        render_sequence("indoor_robust_global", small(), num_frames=0)
    with pytest.raises(ValueError, match="unknown synthetic sequence"):
        write_dataset(tmp_path / "raw", small(), names=["indoor_robust_global", "forest_1"])
    assert not (tmp_path / "raw").exists()


@pytest.mark.slow
def test_stage_cli(tmp_path: Path) -> None:
    params = yaml.safe_load((ROOT / "params.yaml").read_text())
    params["synth"].update(
        height=16, width=20, num_val_sequences=0, frames_per_sequence={"indoor": 2, "outdoor": 2}
    )
    good = tmp_path / "params.yaml"
    good.write_text(yaml.safe_dump(params))
    cmd = [sys.executable, str(ROOT / "pipeline" / "synthesize.py"), str(tmp_path / "raw")]
    proc = subprocess.run([*cmd, "--params", str(good)], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert "14 sequences, 28 frames" in proc.stdout
    params["synth"]["height"] = -1
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump(params))
    proc = subprocess.run([*cmd, "--params", str(bad)], capture_output=True, text=True)
    assert proc.returncode == 1
    assert proc.stderr.strip().startswith("error:") and "synth" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1


# --- layouts: shared spaces (ViViD's protocol) and unseen rooms -----------------------------------


def _digest_sequence(seq: object) -> str:
    h = hashlib.sha256()
    for name in ("frames", "depth", "poses", "speeds", "temperature"):
        h.update(np.ascontiguousarray(getattr(seq, name)).tobytes())
    return h.hexdigest()[:16]


# sha256 (first 16 hex digits) of frames, depth, poses, speeds and temperature of the first 3
# frames at 32x40 (frames_per_sequence 12, fps 10), rendered by the renderer before the
# shared-space layout existed (commit 0bc8e08). Floating-point results can differ in the last
# bit on another CPU or numpy build; on this project's machines they are bit-identical.
_UNSEEN_ROOMS_DIGESTS = {
    "indoor_unstable_global": "438f99fbac7fca55",
    "indoor_robust_local": "ceabd9b6fb046467",
    "indoor_aggresive_dark": "b7cc526fe155d6be",
    "outdoor_robust_night1": "a8be35de038cbf29",
}


@pytest.mark.parametrize("name", sorted(_UNSEEN_ROOMS_DIGESTS))
def test_unseen_rooms_is_the_former_renderer_bit_for_bit(name: str) -> None:
    params = small(layout="unseen_rooms", height=32, width=40)
    seq = render_sequence(name, params, num_frames=3)
    assert _digest_sequence(seq) == _UNSEEN_ROOMS_DIGESTS[name]


# sha256 (first 16 hex digits) of 4 frames of small() rendered by the renderer before
# synth.sensor existed (commit 7599e30): the default response flir14 must stay bit for bit.
_DEFAULT_SENSOR_DIGESTS = {
    "indoor_robust_global": "9920161712614510",
    "outdoor_robust_night1": "bdfb92ce66c59a4c",
}


@pytest.mark.parametrize("name", sorted(_DEFAULT_SENSOR_DIGESTS))
def test_default_sensor_is_the_former_renderer_bit_for_bit(name: str) -> None:
    frames = render_sequence(name, small(sensor="flir14"), num_frames=4).frames
    assert hashlib.sha256(frames.tobytes()).hexdigest()[:16] == _DEFAULT_SENSOR_DIGESTS[name]


def test_sensor_responses_change_the_values_only() -> None:
    """Same scene, trajectory and random draws: lepton14 is the default's counts through another
    gain and offset (0.4 x, +1450, before rounding), tlinear16 is 0.01 K per level."""
    name = "indoor_robust_global"
    flir = render_sequence(name, small(sensor="flir14"), num_frames=3)
    lepton = render_sequence(name, small(sensor="lepton14"), num_frames=3)
    tlinear = render_sequence(name, small(sensor="tlinear16"), num_frames=3)
    for other in (lepton, tlinear):
        assert np.array_equal(other.depth, flir.depth) and np.array_equal(other.poses, flir.poses)
        assert np.array_equal(other.temperature, flir.temperature)
    # every noise/pattern amplitude scales with the slope, so the whole frame is affine
    expected = 0.4 * flir.frames.astype(np.float64) + 1450.0
    assert np.abs(lepton.frames - expected).max() <= 0.5 + 0.4 * 0.5 + 1e-6
    assert 2900 < np.median(lepton.frames) < 3300  # a Lepton 3 room recording's range
    assert lepton.frames.max() < 2**14
    # TLinear: temperature in centi-kelvin, 16-bit, near the true scene temperature
    assert 27000 < np.median(tlinear.frames) < 31000 and tlinear.frames.max() > 2**14
    error_k = tlinear.frames / 100.0 - tlinear.temperature
    assert abs(np.median(error_k)) < 0.15  # fixed pattern, drift, noise: tenths of a kelvin
    with pytest.raises(ParamsError, match="sensor"):
        from_mapping(SynthParams, {**to_dict(small()), "sensor": "boson"}, source="p", prefix="")


def test_responses_hold_the_scene_in_their_output_word() -> None:
    from thermodepth.synth.radiometry import RESPONSES, representable_range

    for response in RESPONSES.values():
        lo, hi = representable_range(response)
        assert lo < 230.0 and hi > 400.0, response.name  # cold night sky .. hot lamps
        t = np.linspace(240.0, 380.0, 20)
        back = counts_to_temperature(temperature_to_counts(t, response), response)
        np.testing.assert_allclose(back, t, atol=1e-9)


def _geometry(plan: object) -> tuple[np.ndarray, np.ndarray, list[str]]:
    scene = plan.scene  # type: ignore[attr-defined]
    return scene.box_min, scene.box_max, scene.labels


def test_shared_space_one_geometry_for_every_sequence_of_a_scene_type() -> None:
    params = small()
    for scene in ("indoor", "outdoor"):
        # train, test and validation sequences of the scene type, every condition
        names = [n for n in default_sequence_names(2) if parse_sequence(n).scene == scene]
        plans = [plan_sequence(n, params) for n in names]
        lo, hi, labels = _geometry(plans[0])
        assert len(lo) > 40  # a furnished space, not a bare box
        for plan in plans[1:]:
            lo2, hi2, labels2 = _geometry(plan)
            assert np.array_equal(lo, lo2) and np.array_equal(hi, hi2) and labels == labels2
        # ... while the trajectories are the sequences' own
        starts = {tuple(np.round(p.poses[0, :, 3], 6)) for p in plans}
        assert len(starts) == len(plans)
    # Same condition: the very same scene (temperatures, texture) for different motions.
    a = plan_sequence("indoor_robust_global", params).scene
    b = plan_sequence("indoor_aggresive_global", params).scene
    for field in dataclasses.fields(a):
        va, vb = getattr(a, field.name), getattr(b, field.name)
        assert np.array_equal(va, vb) if isinstance(va, np.ndarray) else va == vb, field.name
    # unseen_rooms: every sequence its own room, sized around its own trajectory.
    rooms = small(layout="unseen_rooms")
    r1 = plan_sequence("indoor_robust_global", rooms).scene
    r2 = plan_sequence("indoor_val1", rooms).scene
    assert r1.box_min.shape != r2.box_min.shape or not np.array_equal(r1.box_min, r2.box_min)


def test_shared_space_comes_from_the_master_seed_only() -> None:
    a = plan_sequence("indoor_robust_global", small())
    again = plan_sequence("indoor_robust_global", small())
    assert np.array_equal(a.poses, again.poses)
    assert np.array_equal(a.scene.base_temp, again.scene.base_temp)
    other_seed = plan_sequence("indoor_robust_global", small(seed=1))
    assert other_seed.scene.box_min.shape != a.scene.box_min.shape or not np.array_equal(
        other_seed.scene.box_min, a.scene.box_min
    )
    # the space does not depend on the frame count of the sequences (indoor) ...
    longer = plan_sequence(
        "indoor_robust_global", small(frames_per_sequence={"indoor": 30, "outdoor": 12})
    )
    assert np.array_equal(longer.scene.box_min, a.scene.box_min)
    # ... and a longer configuration only extends a trajectory (its beginning is unchanged)
    assert np.allclose(longer.poses[:12], a.poses, atol=1e-6)


def test_condition_changes_temperatures_only() -> None:
    params = small(height=48, width=60)
    lit = plan_sequence("indoor_robust_global", params)
    for other in ("indoor_unstable_dark", "indoor_robust_varying"):
        scene = plan_sequence(other, params).scene
        rays = camera_rays(lit.K, lit.shape)
        lamps = np.array([label == "lamp" for label in lit.scene.labels])
        # the sequence's own poses, and one looking straight up at each lamp that differs
        off = lamps & (scene.halo_gain == 1)
        centre = (scene.box_min[off[2:]] + scene.box_max[off[2:]]) / 2
        up = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])  # Rx(90°): z up
        looks = [np.hstack([up, [[c[0]], [-1.45], [c[2]]]]) for c in centre]
        for k, pose in enumerate([*lit.poses[::4], *looks]):
            t_lit, d_lit = render_view(lit.scene, pose, lit.K, rays, 20.0)
            t_oth, d_oth = render_view(scene, pose, lit.K, rays, 20.0)
            assert np.array_equal(d_lit, d_oth)  # same geometry, same GT depth
            if k >= len(lit.poses[::4]):  # ... but the lamp overhead is off in the other
                assert t_lit[24, 30] - t_oth[24, 30] > 20.0
        lamp_on = lit.scene.halo_gain == 0
        # every lamp is on when lit; dark: all off; varying: about half
        assert np.all(lamp_on[lamps])
        on = np.mean((scene.halo_gain == 0)[lamps])
        assert on == 0.0 if other.endswith("dark") else 0.2 < on < 0.8
        # ordinary surfaces keep their offset from ambient and their texture
        plain = ~lamps & (lit.scene.halo_gain == 1)
        plain[:2] = False
        assert np.allclose(
            (lit.scene.base_temp - lit.scene.ambient)[plain],
            (scene.base_temp - scene.ambient)[plain],
        )
        assert np.array_equal(lit.scene.texture_phase, scene.texture_phase)
    dark = plan_sequence("indoor_unstable_dark", params).scene
    assert dark.ambient < lit.scene.ambient  # "dark": lamps off and a bit colder
    day = plan_sequence("outdoor_robust_day1", params)
    night = plan_sequence("outdoor_robust_night1", params).scene
    rays = camera_rays(day.K, day.shape)
    t_day, d_day = render_view(day.scene, day.poses[0], day.K, rays, 100.0)
    t_night, d_night = render_view(night, day.poses[0], day.K, rays, 100.0)
    assert np.array_equal(d_day, d_night)
    sky = d_day == 0
    assert np.median(t_night[sky]) < np.median(t_day[sky]) - 5  # a colder night sky
    road = (d_day > 0) & (np.arange(48)[:, None] > 40)
    assert np.median(t_day[road] - day.scene.ambient) > np.median(t_night[road] - night.ambient)


def _box_distance(points: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Euclidean distance ``[N, M]`` of points ``[N, 3]`` to boxes ``[M, 3]`` (0 inside)."""
    gap = np.maximum(np.maximum(lo[None] - points[:, None], points[:, None] - hi[None]), 0.0)
    return np.linalg.norm(gap, axis=2)


def test_trajectories_stay_inside_the_shared_space_with_clearance() -> None:
    """Over the default sequences' whole length, no camera comes closer than 0.55 m (indoor:
    ``navigation.CLEARANCE_M`` less a grid cell) or 1.0 m (a car's half width and a margin)
    to any box, and every indoor camera is inside the space's walls."""
    params = load_params(ROOT / "params.yaml").synth
    for name in default_sequence_names(params.num_val_sequences):
        spec = parse_sequence(name)
        plan = plan_sequence(name, params)
        scene = plan.scene
        t = np.linspace(0.0, plan.times[-1], 4 * plan.times.size)
        centres = plan.trajectory.positions(t)
        dist = _box_distance(centres, scene.box_min, scene.box_max).min(axis=1)
        if spec.scene == "indoor":
            assert dist.min() > 0.55, (name, dist.min())
            walls = [i for i, label in enumerate(scene.labels[2:]) if label == "wall"]
            lo, hi = scene.box_min[walls].min(axis=0), scene.box_max[walls].max(axis=0)
            assert np.all((centres > lo) & (centres < hi)), name
        else:
            assert dist.min() > 1.0, (name, dist.min())


@pytest.mark.slow
def test_gt_depth_keeps_clear_of_the_camera_over_whole_sequences() -> None:
    # Rendered at a small size over the full default length: nothing nearer than 0.3 m is ever
    # in view and indoors every pixel sees a surface (the space is closed: no holes).
    params = dataclasses.replace(load_params(ROOT / "params.yaml").synth, height=24, width=32)
    for name in ("indoor_aggresive_global", "indoor_unstable_local", "indoor_val2"):
        plan = plan_sequence(name, params)
        rays = camera_rays(plan.K, plan.shape)
        nearest = np.inf
        for pose in plan.poses:
            _, depth = render_view(plan.scene, pose, plan.K, rays, 20.0)
            assert np.all(depth > 0), name
            nearest = min(nearest, float(depth.min()))
        assert nearest > 0.3, (name, nearest)


def test_long_sequences_vary_their_motion() -> None:
    """Default-length walks turn to new headings, slow down and speed up, and visit both the
    room and the corridor between them; drives go both ways along the street."""
    params = load_params(ROOT / "params.yaml").synth
    names = default_sequence_names(params.num_val_sequences)
    room_width = indoor_space(space_seed(params.seed, "indoor")).room[2]
    in_corridor, directions = 0, set()
    for name in names:
        spec = parse_sequence(name)
        plan = plan_sequence(name, params)
        traj = plan.trajectory
        if spec.scene == "outdoor":
            assert plan.speeds.min() < 0.8 * np.median(plan.speeds)  # slow parts
            for seed in range(4):  # each drive picks its direction: both occur
                poses = plan_sequence(name, dataclasses.replace(params, seed=seed), 2).poses
                directions.add(int(np.sign(poses[1, 2, 3] - poses[0, 2, 3])))
            continue
        heading = np.interp(plan.times, traj.times, traj.heading)
        assert np.ptp(heading) > np.deg2rad(60), name  # not one heading throughout
        if not spec.local:
            assert plan.speeds.min() < 0.6 * np.median(plan.speeds), name  # slow parts
            in_corridor += int(np.any(plan.poses[:, 0, 3] > room_width))
    assert in_corridor >= 2
    assert directions == {-1, 1}


# --- synth.street: crossing ---------------------------------------------------------------------


def _crossing_params() -> SynthParams:
    return dataclasses.replace(load_params(ROOT / "params.yaml").synth, street="crossing")


def test_crossing_needs_the_shared_space() -> None:
    data = {**to_dict(small()), "street": "crossing", "layout": "unseen_rooms"}
    with pytest.raises(ParamsError, match="street: crossing needs layout: shared_space"):
        from_mapping(SynthParams, data, source="params.yaml", prefix="synth")


def test_crossing_drives_turn_at_intersection_rates_and_stay_in_lane() -> None:
    """Every default-length drive of ``street: crossing`` turns by about 90° at the crossing,
    at 12–25°/s at its fastest (a car at an intersection turns 15–20°/s; the straight street's
    drives never exceed 5°/s), on the road and clear of every box; left and right turns and
    both directions along the main street occur."""
    params = _crossing_params()
    turns, directions = set(), set()
    for seed in (0, 1):
        params = dataclasses.replace(params, seed=seed)
        for name in default_sequence_names(params.num_val_sequences):
            if parse_sequence(name).scene != "outdoor":
                continue
            plan = plan_sequence(name, params)
            scene, R = plan.scene, plan.poses[:, :, :3]
            assert scene.crossing_z is not None
            yaw = np.unwrap(np.arctan2(R[:, 0, 2], R[:, 2, 2]))
            total = np.rad2deg(yaw[-1] - yaw[0])
            assert 75.0 < abs(total) < 105.0, (name, total)
            rate = np.rad2deg(np.abs(yaw[5:] - yaw[:-5])) * params.fps / 5
            assert 12.0 < rate.max() < 25.0, (name, rate.max())
            turns.add(int(np.sign(total)))
            directions.add(int(np.sign(plan.poses[1, 2, 3] - plan.poses[0, 2, 3])))
            t = np.linspace(0.0, plan.times[-1], 4 * plan.times.size)
            c = plan.trajectory.positions(t)
            dist = _box_distance(c, scene.box_min, scene.box_max).min(axis=1)
            assert dist.min() > 1.0, (name, dist.min())
            # never off the road (the turn's arc starts a few metres before the crossing),
            # mostly in a lane: within 2.5 m of a street's centre line
            dx, dz = np.abs(c[:, 0]), np.abs(c[:, 2] - scene.crossing_z)
            half = scene.road_half_width - 0.9  # a car's half width
            assert np.all((dx < half) | (dz < half)), name
            assert np.mean((dx < 2.5) | (dz < 2.5)) > 0.8, name
            assert plan.speeds.min() > 0.5 and plan.speeds.max() < 6.5, name
    assert turns == {-1, 1} and directions == {-1, 1}


def test_crossing_lanes_are_clear_and_the_cross_street_is_turned_geometry() -> None:
    plan = plan_sequence("outdoor_robust_day1", _crossing_params())
    scene = plan.scene
    zc = scene.crossing_z
    assert zc is not None
    lo, hi = scene.box_min, scene.box_max
    # No box reaches into either street's driving lanes (|offset| < 3.3 m: parked cars end
    # 3.5 m from the centre line) ...
    in_main = (lo[:, 0] < 3.3) & (hi[:, 0] > -3.3)
    in_cross = (lo[:, 2] < zc + 3.3) & (hi[:, 2] > zc - 3.3)
    assert not np.any(in_main | in_cross)
    # ... and both streets are furnished: facades with windows face each street.
    facade = np.array([lb == "facade" for lb in scene.labels[2:]])
    axis = scene.window_axis[2:]
    assert np.sum(facade & (axis == 0)) > 10 and np.sum(facade & (axis == 2)) > 10
    assert np.all(scene.window_axis[2:][~facade] == 0)
    # The straight street's scene has windows on ±x faces only.
    straight = plan_sequence("outdoor_robust_day1", small()).scene
    assert straight.crossing_z is None and np.all(straight.window_axis == 0)


def test_crossing_renders_the_cross_streets_road_and_windows() -> None:
    """Looking down at the cross street's curb, the road (nearer the crossing's centre line)
    is warmer than the sidewalk by day; a scene without the crossing shows sidewalk only. Looking
    at a cross-street facade's road side, its windows are there (±z faces)."""
    plan = plan_sequence("outdoor_robust_day1", _crossing_params())
    scene = plan.scene
    zc, half = scene.crossing_z, scene.road_half_width
    assert zc is not None
    K = centred_intrinsics(40.0, 48, 64)
    rays = camera_rays(K, (48, 64))
    down = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])  # forward = +y
    pose = np.hstack([down, [[10.0], [-3.0], [zc + half]]])  # image rows run towards −z
    for crossing, expect in ((zc, True), (None, False)):
        t, depth = render_view(
            dataclasses.replace(scene, crossing_z=crossing), pose, K, rays, 100.0
        )
        assert np.all(depth > 0)
        step = float(np.median(t[30:]) - np.median(t[:18]))  # road rows minus sidewalk rows
        assert (step > 1.0) if expect else (abs(step) < 0.5), (crossing, step)
    # A cross-street facade seen from the road: windows change its temperature pattern.
    facades = [
        m
        for m, lb in enumerate(scene.labels[2:])
        if lb == "facade" and scene.window_axis[2 + m] == 2 and scene.box_min[m, 2] > zc
    ]
    m = max(facades, key=lambda k: scene.box_max[k, 0] - scene.box_min[k, 0])
    x_mid = (scene.box_min[m, 0] + scene.box_max[m, 0]) / 2
    pose = np.hstack([np.eye(3), [[x_mid], [-4.0], [zc]]])  # on the crossing, facing +z
    no_windows = scene.window.copy()
    no_windows[2 + m, 0] = 0.0
    with_w, _ = render_view(scene, pose, K, rays, 100.0)
    without, _ = render_view(dataclasses.replace(scene, window=no_windows), pose, K, rays, 100.0)
    assert np.abs(with_w - without).max() > 1.0
