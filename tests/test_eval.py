"""Tests for thermodepth.predict, thermodepth.evaluation and the training validation's baselines
and best_pose criterion, on a tiny processed dataset.

The dataset is written by hand in the processed layout; its thermal frames encode the GT depth
(raw = 1000 + 1000·depth), so an "oracle" depth predictor can be patched in to check that the
stage pairs every prediction with its own GT frame (errors exactly 0), and an oracle pose
predictor returning the contract's ``(i+1)_T_i`` checks the chaining conventions end to end.
Two training sequences (``train_indoor.txt``) feed the layout prior and the constant-velocity
baseline, which are recomputed independently here.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from thermodepth import geometry, predict
from thermodepth.checkpoint import load_checkpoint, save_checkpoint
from thermodepth.data.processed import load_sequence
from thermodepth.evaluation import depth as eval_depth
from thermodepth.evaluation import pose as eval_pose
from thermodepth.metric_keys import DEPTH_METRIC_KEYS
from thermodepth.models import DepthPoseNet
from thermodepth.odometry import StreamingOdometry
from thermodepth.params import Params, load_params
from thermodepth.report import render_report
from thermodepth.training import validation
from thermodepth.vivid import POSE_SEQUENCES

ROOT = Path(__file__).resolve().parents[1]
H, W = 64, 96  # processed size = model resolution (deepest map 2x3: reflection pad needs >1)
N_FRAMES = 7
TEST_NAMES = ("indoor_robust_dark", "indoor_aggresive_local", "indoor_robust_varying")
TRAIN_NAMES = ("indoor_robust_global", "indoor_unstable_global")


def tiny_params() -> Params:
    params = load_params(ROOT / "params.yaml")
    return dataclasses.replace(
        params,
        train=dataclasses.replace(params.train, height=H, width=W),
        model=dataclasses.replace(params.model, pretrained_weights=None),
        eval=dataclasses.replace(params.eval, device="cpu", batch_size=3, num_figure_frames=2),
    )


def _rot_y(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _curved_poses(n: int) -> np.ndarray:
    """``[n, 3, 4]`` camera-to-world poses: yaw 0.05 rad per frame, accelerating translation."""
    return np.stack(
        [np.hstack([_rot_y(0.05 * i), [[0.3 * i], [0.02 * i * i], [0.5 * i]]]) for i in range(n)]
    )


def _write_sequence(
    root: Path, name: str, seed: int, poses: np.ndarray | None = None, n_frames: int = N_FRAMES
) -> None:
    rng = np.random.default_rng(seed)
    seq = root / name
    (seq / "Thermal").mkdir(parents=True)
    (seq / "Depth_T").mkdir()
    # deeper towards the bottom rows for the training sequences, so the layout prior has rows
    ramp = np.linspace(0.0, 3.0, H)[:, None] if name in TRAIN_NAMES else 0.0
    for i in range(n_frames):
        # millimetre steps, so that the raw encoding below is exact
        depth = np.round(rng.uniform(1.0, 6.0, size=(H, W)) + ramp, 3).astype(np.float32)
        depth[:2] = 0.0  # rows without a measurement
        depth[rng.random((H, W)) < 0.1] = 0.0
        if i == 3 and name == "indoor_robust_dark":
            depth[:] = 0.0  # a frame with no valid GT at all: skipped, counted
        raw = np.rint(1000 + 1000 * depth.astype(np.float64)).astype(np.uint16)
        stem = f"{i + 1:06d}"
        cv2.imwrite(str(seq / "Thermal" / f"{stem}.png"), raw)
        np.save(seq / "Depth_T" / f"{stem}.npy", depth)
    poses = _curved_poses(n_frames) if poses is None else poses
    np.savetxt(seq / "poses_T.txt", poses.reshape(-1, 12))
    np.savetxt(seq / "cam_T.txt", np.array([[50.0, 0, W / 2], [0, 50.0, H / 2], [0, 0, 1]]))


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("processed")
    for k, name in enumerate(TEST_NAMES + TRAIN_NAMES):
        _write_sequence(root, name, k)
    (root / "test_indoor.txt").write_text("\n".join(TEST_NAMES) + "\n")
    (root / "test_indoor_lit.txt").write_text("indoor_aggresive_local\nindoor_robust_varying\n")
    (root / "test_indoor_dark.txt").write_text("indoor_robust_dark\n")
    (root / "train_indoor.txt").write_text("\n".join(TRAIN_NAMES) + "\n")
    return root


def _independent_layout_prior(root: Path) -> np.ndarray:
    """np.median per row of every valid training GT pixel; rows without GT copy the nearest."""
    stack = np.stack(
        [
            np.load(path).astype(np.float64)
            for name in TRAIN_NAMES
            for path in sorted((root / name / "Depth_T").glob("*.npy"))
        ]
    )
    rows = []
    for r in range(H):
        values = stack[:, r][(stack[:, r] > 1e-3) & (stack[:, r] < 10.0)]
        rows.append(np.median(values) if values.size else np.nan)
    rows = np.array(rows)
    assert np.isnan(rows[:2]).all() and not np.isnan(rows[2:]).any()
    rows[:2] = rows[2]  # rows 0-1 never have GT in the fixture
    return np.repeat(rows[:, None], W, axis=1)


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory: pytest.TempPathFactory) -> Path:
    torch.manual_seed(0)
    params = tiny_params()
    model = DepthPoseNet(params.model)
    folder = tmp_path_factory.mktemp("checkpoints")
    for name in ("best_depth", "best_pose"):
        save_checkpoint(
            folder / f"{name}.pt",
            model=model,
            optimizer=None,
            epoch=2,
            global_step=10,
            params=params,
            metrics={},
            best={},
        )
    return folder


@pytest.fixture(autouse=True)
def _no_tracking(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("THERMODEPTH_TRACKING", "off")


def _oracle_depth(model: object, raws: np.ndarray, params: Params, **_: object) -> np.ndarray:
    depth = (raws.astype(np.float64) - 1000.0) / 1000.0
    return (np.where(depth > 0, depth, 5.0) / 4.0).astype(np.float32)  # scale 1/4 on purpose


@pytest.mark.slow
def test_evaluate_depth_oracle_gives_zero_errors(
    dataset: Path, checkpoints: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(eval_depth, "predict_depth", _oracle_depth)
    out = eval_depth.evaluate_depth(
        dataset, checkpoints, "indoor", tiny_params(), tmp_path / "d.json", tmp_path / "d.png"
    )
    assert set(out["groups"]) == {"indoor_lit", "indoor_dark"}
    dark = out["groups"]["indoor_dark"]
    assert (dark["n_images"], dark["n_skipped"]) == (N_FRAMES - 1, 1)
    assert out["groups"]["indoor_lit"]["n_images"] == 2 * N_FRAMES
    for group in out["groups"].values():
        ours = group["ours"]
        assert ours["abs_rel"] == pytest.approx(0.0, abs=1e-6)
        assert ours["a1"] == 1.0
        assert ours["ratio_median"] == pytest.approx(4.0, rel=1e-6)
        assert ours["ratio_std"] == pytest.approx(0.0, abs=1e-6)
    assert json.loads((tmp_path / "d.json").read_text())["epoch"] == 2
    assert cv2.imread(str(tmp_path / "d.png")) is not None


@pytest.fixture(scope="module")
def real_run(dataset: Path, checkpoints: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Both stages once with the (untrained) network: ``metrics/{depth,pose}_indoor.json``."""
    torch.set_num_threads(1)
    params = tiny_params()
    out = tmp_path_factory.mktemp("run")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("THERMODEPTH_TRACKING", "off")
        eval_depth.evaluate_depth(
            dataset,
            checkpoints,
            "indoor",
            params,
            out / "metrics" / "depth_indoor.json",
            out / "depth_indoor.png",
        )
        eval_pose.evaluate_pose(
            dataset,
            checkpoints,
            "indoor",
            params,
            out / "metrics" / "pose_indoor.json",
            out / "trajectory_indoor.png",
        )
    return out


@pytest.mark.slow
def test_constant_baseline_matches_independent_computation(dataset: Path, real_run: Path) -> None:
    out = json.loads((real_run / "metrics" / "depth_indoor.json").read_text())
    abs_rels, a1s = [], []
    for i in range(N_FRAMES):
        gt = np.load(dataset / "indoor_robust_dark" / "Depth_T" / f"{i + 1:06d}.npy")
        valid = gt.astype(np.float64)[(gt > 1e-3) & (gt < 10.0)]
        if valid.size == 0:
            continue
        pred = np.full_like(valid, np.median(valid))  # constant, median-scaled
        abs_rels.append(np.mean(np.abs(valid - pred) / valid))
        a1s.append(np.mean(np.maximum(valid / pred, pred / valid) < 1.25))
    base = out["groups"]["indoor_dark"]["constant_depth"]
    assert base["abs_rel"] == pytest.approx(np.mean(abs_rels))
    assert base["a1"] == pytest.approx(np.mean(a1s))
    ours = out["groups"]["indoor_dark"]["ours"]  # the untrained network: finite numbers
    assert all(math.isfinite(ours[k]) for k in ("abs_rel", "rmse", "ratio_median"))
    assert cv2.imread(str(real_run / "depth_indoor.png")) is not None


def test_layout_prior_matches_independent_computation(dataset: Path, real_run: Path) -> None:
    out = json.loads((real_run / "metrics" / "depth_indoor.json").read_text())
    assert out["layout_prior"] == {"train_sequences": list(TRAIN_NAMES), "n_train_frames": 14}
    prior = _independent_layout_prior(dataset)
    for group, names in (
        ("indoor_dark", ["indoor_robust_dark"]),
        ("indoor_lit", ["indoor_aggresive_local", "indoor_robust_varying"]),
    ):
        abs_rels, rmses = [], []
        for name in names:
            for path in sorted((dataset / name / "Depth_T").glob("*.npy")):
                gt = np.load(path).astype(np.float64)
                valid = (gt > 1e-3) & (gt < 10.0)
                if not valid.any():
                    continue
                pred = prior[valid] * np.median(gt[valid]) / np.median(prior[valid])
                pred = np.clip(pred, 1e-3, 10.0)
                abs_rels.append(np.mean(np.abs(gt[valid] - pred) / gt[valid]))
                rmses.append(np.sqrt(np.mean((gt[valid] - pred) ** 2)))
        base = out["groups"][group]["layout_prior"]
        assert base["abs_rel"] == pytest.approx(np.mean(abs_rels), rel=1e-9)
        assert base["rmse"] == pytest.approx(np.mean(rmses), rel=1e-9)
        assert base["n_images"] == out["groups"][group]["constant_depth"]["n_images"]
        # the bottom rows of the training GT are deeper: the prior is not a constant
        assert base["abs_rel"] != out["groups"][group]["constant_depth"]["abs_rel"]


@pytest.mark.slow
def test_layout_prior_predictor_scores_exactly_the_layout_prior(
    dataset: Path, checkpoints: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    prior = (_independent_layout_prior(dataset) * 0.1).astype(np.float32)  # any scale

    def predict_prior(model: object, raws: np.ndarray, params: Params, **_: object) -> np.ndarray:
        return np.repeat(prior[None], len(raws), axis=0)

    monkeypatch.setattr(eval_depth, "predict_depth", predict_prior)
    out = eval_depth.evaluate_depth(
        dataset, checkpoints, "indoor", tiny_params(), tmp_path / "d.json", tmp_path / "d.png"
    )
    for group in out["groups"].values():
        for key in (*DEPTH_METRIC_KEYS, "ratio_std", "n_images"):
            assert group["ours"][key] == pytest.approx(group["layout_prior"][key], abs=1e-6), key


def _oracle_relative(dataset: Path, scale: float):
    def fn(model: object, raws: np.ndarray, params: Params, *a: object, **k: object) -> np.ndarray:
        # find the sequence by its first frame, return the contract's (i+1)_T_i
        for seq_dir in dataset.iterdir():
            first = seq_dir / "Thermal" / "000001.png"
            if first.is_file() and np.array_equal(cv2.imread(str(first), -1), raws[0]):
                world = np.loadtxt(seq_dir / "poses_T.txt").reshape(-1, 3, 4)
                homo = np.tile(np.eye(4), (len(world), 1, 1))
                homo[:, :3] = world
                rel = np.linalg.inv(homo[1:]) @ homo[:-1]
                rel[:, :3, 3] *= scale
                return rel
        raise AssertionError("unknown sequence")

    return fn


@pytest.mark.slow
def test_evaluate_pose_oracle_gives_zero_errors(
    dataset: Path, checkpoints: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(eval_pose, "consecutive_relative_poses", _oracle_relative(dataset, 0.3))
    out = eval_pose.evaluate_pose(
        dataset, checkpoints, "indoor", tiny_params(), tmp_path / "p.json", tmp_path / "p.png"
    )
    assert list(out["sequences"]) == list(POSE_SEQUENCES["indoor"])
    for res in out["sequences"].values():
        assert res["n_snippets"] == N_FRAMES - 5 + 1
        assert res["ate_mean"] == pytest.approx(0.0, abs=1e-9)
        assert res["re_mean"] == pytest.approx(0.0, abs=1e-7)
        assert res["negative_scale_fraction"] == 0.0
        assert res["trajectory_rmse_scale"] == pytest.approx(0.0, abs=1e-9)
        assert res["trajectory_rmse_sim3"] == pytest.approx(0.0, abs=1e-9)
        static = res["baselines"]["static"]
        assert static["n_snippets"] == res["n_snippets"]
        assert static["ate_mean"] > 0.05 and static["re_mean"] > 0.05  # the camera moves
        # static: scale 0, ATE = mean ‖gt_t‖_F / L, RE = mean angle / L, by hand
        poses = load_sequence(dataset, "indoor_robust_dark").poses
        ates, res_ = [], []
        for start in range(N_FRAMES - 4):
            gt = predict.poses_relative_to_first(poses[start : start + 5])
            ates.append(np.linalg.norm(gt[:, :, 3]) / 5)
            res_.append(sum(math.acos((np.trace(g[:, :3]) - 1) / 2) for g in gt) / 5)
        hand = out["sequences"]["indoor_robust_dark"]["baselines"]["static"]
        assert hand["ate_mean"] == pytest.approx(np.mean(ates))
        assert hand["re_mean"] == pytest.approx(np.mean(res_))
    assert cv2.imread(str(tmp_path / "p.png")) is not None


@pytest.mark.slow
def test_evaluate_pose_detects_reversed_convention(
    dataset: Path, checkpoints: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # a pose predictor returning i_T_(i+1) instead of (i+1)_T_i must show errors
    oracle = _oracle_relative(dataset, 1.0)
    monkeypatch.setattr(
        eval_pose,
        "consecutive_relative_poses",
        lambda *a, **k: np.linalg.inv(oracle(*a, **k)),
    )
    out = eval_pose.evaluate_pose(
        dataset, checkpoints, "indoor", tiny_params(), tmp_path / "p.json", tmp_path / "p.png"
    )
    for res in out["sequences"].values():
        assert res["re_mean"] > 0.01
        # the least-squares scale flips every reversed snippet: ATE alone is fooled, the
        # negative-scale fraction says so
        assert res["negative_scale_fraction"] == 1.0
        assert res["ate_mean"] < 0.5 * res["baselines"]["static"]["ate_mean"]
        assert res["ate_nonneg_mean"] == pytest.approx(res["baselines"]["static"]["ate_mean"])
        assert res["re_mean"] > res["baselines"]["static"]["re_mean"]


def _constant_motion(n: int, step: np.ndarray, start: np.ndarray) -> np.ndarray:
    """Camera-to-world poses with ``(i+1)_T_i = step`` for every i, from ``start [4, 4]``."""
    world = [start]
    for _ in range(n - 1):
        world.append(world[-1] @ np.linalg.inv(step))
    return np.stack(world)[:, :3, :]


@pytest.mark.slow
def test_constant_velocity_is_exact_on_constant_motion(
    checkpoints: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    step = np.eye(4)
    step[:3, :3] = _rot_y(0.04)
    step[:3, 3] = [0.05, -0.01, -0.3]
    root = tmp_path / "processed"
    for k, name in enumerate((*TEST_NAMES, *TRAIN_NAMES)):
        start = np.eye(4)
        start[:3, :3] = _rot_y(0.7 * k)  # other starting poses, the same motion
        start[:3, 3] = [k, 0.5, -2.0 * k]
        _write_sequence(root, name, k, _constant_motion(9, step, start), n_frames=9)
    (root / "test_indoor.txt").write_text("\n".join(TEST_NAMES) + "\n")
    (root / "train_indoor.txt").write_text("\n".join(TRAIN_NAMES) + "\n")
    # ours: a static camera (any predictor will do; the baselines are what is tested)
    monkeypatch.setattr(
        eval_pose,
        "consecutive_relative_poses",
        lambda model, raws, *a, **k: predict.constant_relative_poses(np.eye(4), len(raws)),
    )
    out = eval_pose.evaluate_pose(
        root, checkpoints, "indoor", tiny_params(), tmp_path / "p.json", tmp_path / "p.png"
    )
    cv = out["constant_velocity_step"]
    np.testing.assert_allclose(cv["matrix"], step, atol=1e-12)
    assert cv["rotation_angle"] == pytest.approx(0.04)
    for res in out["sequences"].values():
        velocity, static = res["baselines"]["constant_velocity"], res["baselines"]["static"]
        assert velocity["n_snippets"] == 5
        assert velocity["ate_mean"] == pytest.approx(0.0, abs=1e-12)
        assert velocity["re_mean"] == pytest.approx(0.0, abs=1e-7)
        assert static["ate_mean"] > 0.1 and static["re_mean"] > 0.05
        assert res["ate_mean"] == pytest.approx(static["ate_mean"])  # ours is static here
        aligned = res["baselines"]["alignment_cv"]  # random frames: only its shape is known
        assert aligned["n_snippets"] == 5 and math.isfinite(aligned["ate_mean"])
        orb = res["baselines"]["orb_essential"]  # the classical row, on the same snippets
        assert orb["n_snippets"] == 5 and math.isfinite(orb["ate_mean"])
        assert 0.0 <= orb["failed_fraction"] <= 1.0
    saved = json.loads((tmp_path / "p.json").read_text())
    assert saved["sequences"]["indoor_robust_dark"]["baselines"]["static"]["ate_mean"] > 0.1


def test_alignment_baseline_recovers_the_rotation_and_keeps_the_given_translation() -> None:
    # frames of one textured scene seen under yaw k*a (pure rotation, a constant-depth warp by
    # thermodepth.geometry, independent of the alignment), at 2x the model's resolution
    params = tiny_params()
    h, w, a = 2 * H, 2 * W, 0.02
    focal = 1.3 * w
    K = np.array([[focal, 0.0, (w - 1) / 2], [0.0, focal, (h - 1) / 2], [0.0, 0.0, 1.0]])
    g = torch.Generator().manual_seed(3)
    coarse = torch.randn(1, 1, h // 8, w // 8, generator=g)
    base = torch.nn.functional.interpolate(coarse, size=(h, w), mode="bicubic")
    views = []
    for k in range(5):
        T = torch.eye(4)[None]
        T[0, :3, :3] = torch.from_numpy(_rot_y(k * a)).float()  # base_R_k
        depth = torch.full((1, 1, h, w), 3.0)
        Kt = torch.from_numpy(K).float()[None]
        view, _ = geometry.inverse_warp(base, depth, T, Kt, padding_mode="border")
        views.append(view[0, 0].numpy())
    raws = np.clip(np.stack(views) * 400 + 8000, 0, 2**14 - 1).astype(np.uint16)
    t = np.array([0.01, -0.02, 0.3])
    rel = eval_pose.alignment_relative_poses(raws, params, K, t, batch_size=2)
    assert rel.shape == (4, 4, 4)
    np.testing.assert_allclose(rel[:, :3, 3], np.tile(t, (4, 1)))
    np.testing.assert_allclose(rel[:, 3], np.tile([0.0, 0.0, 0.0, 1.0], (4, 1)))
    # (k+1)_R_k = inv(base_R_(k+1)) base_R_k: yaw -a each step
    np.testing.assert_allclose(rel[:, :3, :3], np.tile(_rot_y(-a), (4, 1, 1)), atol=2e-3)
    with pytest.raises(ValueError, match="translation"):
        eval_pose.alignment_relative_poses(raws, params, K, t[:2])


def test_real_network_pose_and_report(real_run: Path) -> None:
    metrics = real_run / "metrics"
    pose = json.loads((metrics / "pose_indoor.json").read_text())
    for res in pose["sequences"].values():
        assert math.isfinite(res["ate_mean"]) and res["ate_std"] >= 0
    report = render_report(metrics)
    depth = json.loads((metrics / "depth_indoor.json").read_text())
    dark = depth["groups"]["indoor_dark"]["ours"]
    assert "| Indoor Dark | Ours (" in report
    assert f"| {dark['abs_rel']:.3f} | {dark['sq_rel']:.3f} |" in report
    assert "Constant depth" in report
    first = pose["sequences"]["indoor_robust_dark"]
    assert f"{first['ate_mean']:.4f}±{first['ate_std']:.4f}" in report
    assert "M_slow + I_dark ATE" in report
    assert "![trajectory_indoor.png](figures/trajectory_indoor.png)" in report
    # the baselines beside ours, and one verdict per group / sequence
    layout = depth["groups"]["indoor_dark"]["layout_prior"]
    assert (
        f"| Indoor Dark | Layout prior (train GT row median, median-scaled) | - | - | - | 0-10m "
        f"| {layout['abs_rel']:.3f} | {layout['sq_rel']:.3f} |"
    ) in report
    beats = "yes" if dark["abs_rel"] < layout["abs_rel"] else "**no**"
    assert (
        f"- Indoor Dark: beats layout prior: {beats} (AbsRel {dark['abs_rel']:.4f} vs "
        f"{layout['abs_rel']:.4f}, ×{dark['abs_rel'] / layout['abs_rel']:.3f}); "
        "beats constant depth: "
    ) in report
    assert report.count("- Indoor Well-lit: beats layout prior: ") == 1
    for name, label in (
        ("static", "Static camera (identity)"),
        ("constant_velocity", "Constant velocity (train mean step)"),
        ("orb_essential", "ORB + essential matrix (OpenCV, mapped frames)"),
    ):
        cells = " | ".join(
            f"{s['ate_mean']:.4f}±{s['ate_std']:.4f} | {s['re_mean']:.4f}±{s['re_std']:.4f}"
            for s in (pose["sequences"][n]["baselines"][name] for n in POSE_SEQUENCES["indoor"])
        )
        assert f"| Indoor | {label} | {cells} |" in report
    static = first["baselines"]["static"]
    assert "- M_slow + I_dark: beats static (ATE and RE): " in report
    assert (
        f"(ATE {first['ate_mean']:.4f} vs {static['ate_mean']:.4f}, RE {first['re_mean']:.4f}"
        in report
    )
    assert report.count("beats constant velocity (ATE): ") == 3
    failed = f"{100 * first['baselines']['orb_essential']['failed_fraction']:.0f}%"
    assert f"ORB failed on {failed} of the pairs (scored by its last pose)" in report
    negative = f"{100 * first['negative_scale_fraction']:.0f}%"
    assert f"| indoor_robust_dark | {N_FRAMES} | {N_FRAMES - 4} | {negative} |" in report


# --- predict helpers --------------------------------------------------------------------------


def test_chain_relative_poses_composes_inverses() -> None:
    rng = np.random.default_rng(0)
    world = np.tile(np.eye(4), (5, 1, 1))
    for i in range(1, 5):
        world[i, :3, :3] = _rot_y(rng.uniform(-0.5, 0.5))
        world[i, :3, 3] = rng.normal(size=3)
    rel = np.linalg.inv(world[1:]) @ world[:-1]  # (i+1)_T_i
    chained = predict.chain_relative_poses(rel)
    expected = predict.poses_relative_to_first(world[:, :3, :])
    np.testing.assert_allclose(chained[:, :3, :], expected, atol=1e-12)
    # SfMLearner's GT convention: inv(R_0) @ [R_i | t_i - t_0]
    sfm = np.linalg.inv(world[0, :3, :3]) @ np.concatenate(
        [world[:, :3, :3], (world[:, :3, 3] - world[0, :3, 3])[:, :, None]], axis=2
    )
    np.testing.assert_allclose(expected, sfm, atol=1e-12)


def test_snippet_windows() -> None:
    assert predict.snippet_windows(7, 5) == [range(0, 5), range(1, 6), range(2, 7)]
    assert predict.snippet_windows(4, 5) == []
    with pytest.raises(ValueError):
        predict.snippet_windows(7, 1)


def test_predict_depth_resizes_and_matches_direct_forward(checkpoints: Path) -> None:
    from thermodepth.checkpoint import load_model
    from thermodepth.data.preprocess import raw_to_input, resize_thermal

    model, params = load_model(checkpoints / "best_depth.pt", torch.device("cpu"))
    raws = np.random.default_rng(1).integers(7000, 9000, size=(3, 40, 48), dtype=np.uint16)
    depth = predict.predict_depth(model, raws, params, batch_size=2)
    assert depth.shape == (3, H, W) and depth.dtype == np.float32
    x = raw_to_input(
        resize_thermal(raws[1], H, W),
        params.model.input_mean,
        params.model.input_std,
        params.model.input_normalization,
        params.model.input_units,
    )
    with torch.no_grad():
        direct = 1.0 / model(torch.from_numpy(x)[None, None])[0][0, 0].numpy()
    np.testing.assert_allclose(depth[1], direct, rtol=1e-5)
    with pytest.raises(ValueError, match="uint16"):
        predict.prepare_inputs(raws.astype(np.uint8), H, W, 0.45, 0.225, "fixed", "counts14")


def test_consecutive_relative_poses_uses_pose_tgt_ref_order(checkpoints: Path) -> None:
    from thermodepth.checkpoint import load_model
    from thermodepth.geometry import pose_vec2mat

    model, params = load_model(checkpoints / "best_pose.pt", torch.device("cpu"))
    raws = np.random.default_rng(2).integers(7000, 9000, size=(4, H, W), dtype=np.uint16)
    K = np.array([[60.0, 0.0, (W - 1) / 2], [0.0, 60.0, (H - 1) / 2], [0.0, 0.0, 1.0]])
    rel = predict.consecutive_relative_poses(model, raws, params, batch_size=2, K=K)
    assert rel.shape == (3, 4, 4)
    x = torch.from_numpy(
        predict.prepare_inputs(
            raws,
            H,
            W,
            params.model.input_mean,
            params.model.input_std,
            params.model.input_normalization,
            params.model.input_units,
        )
    )
    with torch.no_grad():
        K_t = torch.from_numpy(K).float()[None]
        expected = (
            pose_vec2mat(model.pose(x[1:2], x[2:3], K=K_t))[0].double().numpy()
        )  # tgt 1, ref 2
    np.testing.assert_allclose(rel[1], expected, rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize(
    "model_keys",
    [
        {},  # the default: concat_squeeze, rotation from alignment
        {"pose_prior": "none", "pose_net": "squeeze_each"},
        {"pose_net": "separate_encoder", "pose_input_scale": 2},
    ],
    ids=["concat_squeeze", "squeeze_each-none", "separate_encoder-x2"],
)
def test_streaming_odometry_equals_whole_stack_and_encodes_each_frame_once(
    model_keys: dict[str, object],
) -> None:
    """``infer --trajectory``'s stream: batches of 3, 1 and 2 frames of raws at another size than
    the model's give the depth of :func:`predict_depth` and the poses of
    :func:`consecutive_relative_poses` on the whole stack; a shared-encoder head runs the depth
    encoder once per batch (each frame once), where depth and pose apart run it twice."""
    params = tiny_params()
    params = dataclasses.replace(params, model=dataclasses.replace(params.model, **model_keys))
    torch.manual_seed(3)
    model = DepthPoseNet(params.model, load_pretrained=False).eval()
    raws = np.random.default_rng(4).integers(7000, 9000, size=(6, 80, 120), dtype=np.uint16)
    K = np.array([[90.0, 0.0, 59.5], [0.0, 90.0, 39.5], [0.0, 0.0, 1.0]])
    K_or_none = None if params.model.pose_prior == "none" else K
    calls = []
    hook = model.encoder.register_forward_hook(lambda m, i, o: calls.append(len(i[0])))
    stream = StreamingOdometry(model, params, K_or_none, (80, 120))
    parts = [stream.add(raws[a:b]) for a, b in ((0, 3), (3, 4), (4, 6))]
    hook.remove()
    assert [len(rel) for _, rel in parts] == [2, 1, 2]
    # the frames of each batch, once: for depth and a shared-encoder head's pose both (a
    # separate pose encoder is another network)
    assert calls == [3, 1, 2]
    depth = np.concatenate([d for d, _ in parts])
    relative = np.concatenate([rel for _, rel in parts])
    np.testing.assert_allclose(depth, predict.predict_depth(model, raws, params), rtol=1e-5)
    whole = predict.consecutive_relative_poses(model, raws, params, batch_size=5, K=K_or_none)
    np.testing.assert_allclose(relative, whole, atol=1e-6)
    assert not np.allclose(relative, np.eye(4), atol=1e-4)  # real poses of an untrained net
    with pytest.raises(ValueError, match="80, 120"):
        stream.add(raws[:2, :40])
    if K_or_none is not None:
        with pytest.raises(ValueError, match="needs K"):
            StreamingOdometry(model, params, None, (80, 120))


# --- viz, params, stage entry point -----------------------------------------------------------


def test_colorize_depth_near_is_bright_and_invalid_black() -> None:
    from thermodepth.viz import colorize_depth

    depth = np.array([[1.0, 2.0, 4.0, 0.0]])
    rgb = colorize_depth(depth, (0.25, 1.0)).astype(int)
    brightness = rgb.sum(axis=2)[0]
    assert brightness[0] > brightness[1] > brightness[2]  # magma on inverse depth
    assert (rgb[0, 3] == 0).all()
    assert (colorize_depth(depth, (0.25, 1.0), invalid_black=False)[0, 3] > 0).any()


@pytest.mark.parametrize(
    ("change", "match"),
    [
        ({"pose_snippet": 1}, "pose_snippet"),
        ({"max_depth": {"indoor": 10.0}}, "outdoor"),
        ({"max_depth": {"indoor": 10.0, "outdoor": 1e-4}}, "min_depth"),
        ({"batch_size": 0}, "batch_size"),
        ({"num_figure_frames": 0}, "num_figure_frames"),
    ],
)
def test_eval_params_are_range_checked(change: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        dataclasses.replace(tiny_params().eval, **change)


@pytest.mark.slow
def test_stage_entry_point_reports_one_line(dataset: Path, tmp_path: Path) -> None:
    import subprocess
    import sys

    proc = subprocess.run(
        [
            sys.executable,
            str(ROOT / "pipeline" / "eval_depth.py"),
            str(dataset),
            str(tmp_path / "nockpt"),
            "--scene",
            "indoor",
            "--metrics",
            str(tmp_path / "m.json"),
            "--figure",
            str(tmp_path / "f.png"),
            "--params",
            str(ROOT / "params.yaml"),
        ],
        capture_output=True,
        text=True,
        env={**os.environ, "THERMODEPTH_TRACKING": "off"},
    )
    assert proc.returncode == 1
    assert proc.stderr.strip().splitlines() == [
        f"error: {tmp_path / 'nockpt' / 'best_depth.pt'}: checkpoint not found (run the train "
        "stage first)"
    ]
    assert not (tmp_path / "m.json").exists()


# --- training validation: baselines and the best_pose criterion ---------------------------------


def _validator(dataset: Path) -> validation.Validator:
    return validation.Validator(
        [load_sequence(dataset, n) for n in TEST_NAMES],
        tiny_params(),
        "indoor",
        train_sequences=[load_sequence(dataset, n) for n in TRAIN_NAMES],
    )


def _static_relative(model: object, raws: np.ndarray, *a: object, **k: object) -> np.ndarray:
    return predict.constant_relative_poses(np.eye(4), len(raws))


def test_validator_baselines_match_the_eval_stage(dataset: Path, real_run: Path) -> None:
    val = _validator(dataset)
    np.testing.assert_allclose(val.layout_prior, _independent_layout_prior(dataset), rtol=1e-12)
    depth = json.loads((real_run / "metrics" / "depth_indoor.json").read_text())
    pose = json.loads((real_run / "metrics" / "pose_indoor.json").read_text())
    # the validator pools every frame of its sequences: here those of both Table I groups
    groups = depth["groups"].values()
    n = sum(g["n_images"] for g in groups)
    pooled = sum(g["layout_prior"]["abs_rel"] * g["n_images"] for g in groups) / n
    assert val.layout_baseline["abs_rel"] == pytest.approx(pooled)
    seqs = pose["sequences"].values()
    for name in ("static", "constant_velocity"):
        pooled = np.mean([s["baselines"][name]["ate_mean"] for s in seqs])  # equal snippet counts
        assert val.pose_baselines[name]["ate_mean"] == pytest.approx(pooled)
    flat = val.baseline_metrics()
    assert flat["layout_prior_abs_rel"] == val.layout_baseline["abs_rel"]
    assert flat["static_pose_score"] == pytest.approx(2.0)
    assert set(flat) >= {"baseline_abs_rel", "static_ate", "static_re", "constant_velocity_ate"}


def test_reversed_poses_do_not_win_best_pose(
    dataset: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    val = _validator(dataset)
    oracle = _oracle_relative(dataset, 0.3)
    predictors = {
        "gt": oracle,
        "reversed": lambda *a, **k: np.linalg.inv(oracle(*a, **k)),
        "static": _static_relative,
    }
    monkeypatch.setattr(validation, "predict_depth", _oracle_depth)
    scores = {}
    for name, fn in predictors.items():
        monkeypatch.setattr(validation, "consecutive_relative_poses", fn)
        scores[name] = val.run(torch.nn.Identity())
    gt, rev, static = scores["gt"], scores["reversed"], scores["static"]
    # ATE alone would choose the reversed trajectory over standing still ...
    assert rev["ate"] < 0.5 * static["ate"]
    assert rev["negative_scale_fraction"] == 1.0
    # ... the pose score does not: reversed > static (= 2 by construction) > GT (= 0)
    assert static["pose_score"] == pytest.approx(2.0)
    assert rev["pose_score"] > 2.5
    assert gt["pose_score"] == pytest.approx(0.0, abs=1e-6)
    assert gt["abs_rel"] == pytest.approx(0.0, abs=1e-6)
    verdict = val.verdicts(gt)
    assert verdict["beats_layout_prior"] and verdict["beats_static_pose"]
    assert verdict["beats_constant_velocity_ate"]
    assert not val.verdicts(static)["beats_static_pose"]


def test_pose_selection_score_hand_computed() -> None:
    static = {"ate_mean": 0.02, "re_mean": 0.01, "ate_nonneg_mean": 0.02}
    model = {"ate_mean": 0.001, "re_mean": 0.005, "ate_nonneg_mean": 0.01}
    # ATE⁺ (not the flipped ATE) over static's ATE, plus RE over static's RE
    assert validation.pose_selection_score(model, static) == pytest.approx(0.5 + 0.5)
    assert validation.pose_selection_score(static, static) == pytest.approx(2.0)
    still = {"ate_mean": 0.0, "re_mean": 0.0, "ate_nonneg_mean": 0.0}  # no motion to normalize
    assert validation.pose_selection_score(model, still) == pytest.approx(0.015)


@pytest.mark.slow
def test_training_selects_best_pose_by_pose_score_not_ate(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Epoch 1 predicts the validation motion reversed (smallest ATE), epoch 2 the right
    direction with noise, epoch 3 no motion: best_pose.pt must hold epoch 2."""
    from conftest import make_processed_vivid, tiny_train_params
    from thermodepth.mapcache import write_cache
    from thermodepth.training.loop import TrainPaths, train

    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    monkeypatch.setenv("THERMODEPTH_TRACKING", "on")
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    monkeypatch.setenv("MLFLOW_DISABLE_TELEMETRY", "true")
    torch.set_num_threads(1)
    params = tiny_train_params(batch_size=1, epoch_size=1, num_val_images=0)
    processed = make_processed_vivid(tmp_path / "data", n_frames=8, h=40, w=56)
    write_cache(processed, tmp_path / "mapped", "indoor", params.mapping)
    gt_rel = predict.gt_relative_poses(load_sequence(processed, "indoor_val1").poses)
    noisy = gt_rel.copy()
    noisy[:, :3, 3] += np.random.default_rng(0).normal(0.0, 0.02, size=(len(gt_rel), 3))
    noisy[:, :3, :3] = noisy[:, :3, :3] @ _rot_y(0.004)
    per_epoch = iter([np.linalg.inv(gt_rel), noisy, np.tile(np.eye(4), (len(gt_rel), 1, 1))])
    monkeypatch.setattr(validation, "consecutive_relative_poses", lambda *a, **k: next(per_epoch))
    paths = TrainPaths(
        processed, tmp_path / "mapped", tmp_path / "ckpt", tmp_path / "t.json", tmp_path / "t.png"
    )
    result = train(paths, "indoor", params, project_root=tmp_path, progress=False)
    history = load_checkpoint(paths.checkpoint_dir / "last.pt")["history"]["epochs"]
    ates = [e["ate"] for e in history]
    assert ates[0] < ates[1]  # selection by ATE would have kept the reversed epoch 1
    assert history[0]["negative_scale_fraction"] == 1.0
    assert history[0]["pose_score"] > 2.0 > history[1]["pose_score"]
    assert result["best"]["pose_score_epoch"] == 2
    assert result["best"]["ate"] == pytest.approx(ates[1])
    assert load_checkpoint(paths.checkpoint_dir / "best_pose.pt")["epoch"] == 2
    # the train metrics carry the baselines and their verdicts
    assert result["layout_prior"]["abs_rel"] > 0
    assert result["pose_baselines"]["static"]["pose_score"] == pytest.approx(2.0)
    assert {"beats_layout_prior", "beats_static_pose", "beats_constant_velocity_ate"} <= set(result)
    assert json.loads(paths.metrics_path.read_text())["best"]["pose_score_epoch"] == 2
    # MLflow: the baselines and the pose diagnostics per epoch, the verdicts as tags
    from mlflow.tracking import MlflowClient

    client = MlflowClient(tracking_uri=uri)
    run = client.search_runs([client.get_experiment_by_name("train_indoor").experiment_id])[0]
    for key in ("layout_prior_abs_rel", "static_ate", "static_re", "constant_velocity_re"):
        assert run.data.metrics[f"val/{key}"] == pytest.approx(history[-1][key]), key
    scores = client.get_metric_history(run.info.run_id, "val/pose_score")
    assert [m.value for m in sorted(scores, key=lambda m: m.step)] == pytest.approx(
        [e["pose_score"] for e in history]
    )
    assert "val/negative_scale_fraction" in run.data.metrics
    assert run.data.tags["beats_layout_prior"] == str(result["beats_layout_prior"])


@pytest.mark.slow
def test_evaluation_runs_with_the_training_thread_count(tmp_path: Path) -> None:
    """The eval stages use the checkpoint's train.threads (metrics independent of the cores)."""
    import dataclasses

    from conftest import tiny_train_params
    from thermodepth.checkpoint import save_checkpoint
    from thermodepth.evaluation.common import Evaluated, load_evaluated
    from thermodepth.models import DepthPoseNet

    params = tiny_train_params(batch_size=1, epoch_size=1, num_val_images=0)
    params = dataclasses.replace(params, train=dataclasses.replace(params.train, threads=3))
    save_checkpoint(
        tmp_path / "best_depth.pt", model=DepthPoseNet(params.model), optimizer=None, epoch=1,
        global_step=1, params=params, metrics={}, best={}, extra={"mlflow_run_id": "abc"},
    )  # fmt: skip
    try:
        _, _, epoch, evaluated = load_evaluated(tmp_path, "best_depth", torch.device("cpu"))
        assert torch.get_num_threads() == 3
    finally:
        torch.set_num_threads(1)
    # a checkpoint of an older version still names its run (mlflow_run_id): kept as a fallback
    sha = hashlib.sha256((tmp_path / "best_depth.pt").read_bytes()).hexdigest()
    assert (epoch, evaluated) == (1, Evaluated("best_depth", sha, "abc"))
