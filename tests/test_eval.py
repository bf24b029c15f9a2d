"""Tests for thermodepth.predict and thermodepth.evaluation on a tiny processed dataset.

The dataset is written by hand in the processed layout; its thermal frames encode the GT depth
(raw = 1000 + 1000·depth), so an "oracle" depth predictor can be patched in to check that the
stage pairs every prediction with its own GT frame (errors exactly 0), and an oracle pose
predictor returning the contract's ``(i+1)_T_i`` checks the chaining conventions end to end.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from thermodepth import evaluation, predict
from thermodepth.checkpoint import save_checkpoint
from thermodepth.models import DepthPoseNet
from thermodepth.params import Params, load_params

ROOT = Path(__file__).resolve().parents[1]
H, W = 64, 96  # processed size = model resolution (deepest map 2x3: reflection pad needs >1)
N_FRAMES = 7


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


def _write_sequence(root: Path, name: str, seed: int) -> None:
    rng = np.random.default_rng(seed)
    seq = root / name
    (seq / "Thermal").mkdir(parents=True)
    (seq / "Depth_T").mkdir()
    poses = []
    for i in range(N_FRAMES):
        # millimetre steps, so that the raw encoding below is exact
        depth = np.round(rng.uniform(1.0, 8.0, size=(H, W)), 3).astype(np.float32)
        depth[:2] = 0.0  # rows without a measurement
        if i == 3 and name == "indoor_robust_dark":
            depth[:] = 0.0  # a frame with no valid GT at all: skipped, counted
        raw = np.rint(1000 + 1000 * depth.astype(np.float64)).astype(np.uint16)
        stem = f"{i + 1:06d}"
        cv2.imwrite(str(seq / "Thermal" / f"{stem}.png"), raw)
        np.save(seq / "Depth_T" / f"{stem}.npy", depth)
        pose = np.hstack([_rot_y(0.05 * i), [[0.3 * i], [0.02 * i * i], [0.5 * i]]])
        poses.append(pose.reshape(-1))
    np.savetxt(seq / "poses_T.txt", np.array(poses))
    np.savetxt(seq / "cam_T.txt", np.array([[50.0, 0, W / 2], [0, 50.0, H / 2], [0, 0, 1]]))


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("processed")
    names = ["indoor_robust_dark", "indoor_aggresive_local", "indoor_robust_varying"]
    for k, name in enumerate(names):
        _write_sequence(root, name, k)
    (root / "test_indoor.txt").write_text("\n".join(names) + "\n")
    (root / "test_indoor_lit.txt").write_text("indoor_aggresive_local\nindoor_robust_varying\n")
    (root / "test_indoor_dark.txt").write_text("indoor_robust_dark\n")
    return root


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


def test_evaluate_depth_oracle_gives_zero_errors(
    dataset: Path, checkpoints: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(evaluation, "predict_depth", _oracle_depth)
    out = evaluation.evaluate_depth(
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
        evaluation.evaluate_depth(
            dataset,
            checkpoints,
            "indoor",
            params,
            out / "metrics" / "depth_indoor.json",
            out / "depth_indoor.png",
        )
        evaluation.evaluate_pose(
            dataset,
            checkpoints,
            "indoor",
            params,
            out / "metrics" / "pose_indoor.json",
            out / "trajectory_indoor.png",
        )
    return out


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


def test_evaluate_pose_oracle_gives_zero_errors(
    dataset: Path, checkpoints: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(evaluation, "consecutive_relative_poses", _oracle_relative(dataset, 0.3))
    out = evaluation.evaluate_pose(
        dataset, checkpoints, "indoor", tiny_params(), tmp_path / "p.json", tmp_path / "p.png"
    )
    assert list(out["sequences"]) == list(evaluation.POSE_SEQUENCES["indoor"])
    for res in out["sequences"].values():
        assert res["n_snippets"] == N_FRAMES - 5 + 1
        assert res["ate_mean"] == pytest.approx(0.0, abs=1e-9)
        assert res["re_mean"] == pytest.approx(0.0, abs=1e-7)
        assert res["trajectory_rmse_scale"] == pytest.approx(0.0, abs=1e-9)
        assert res["trajectory_rmse_sim3"] == pytest.approx(0.0, abs=1e-9)
    assert cv2.imread(str(tmp_path / "p.png")) is not None


def test_evaluate_pose_detects_reversed_convention(
    dataset: Path, checkpoints: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # a pose predictor returning i_T_(i+1) instead of (i+1)_T_i must show errors
    oracle = _oracle_relative(dataset, 1.0)
    monkeypatch.setattr(
        evaluation,
        "consecutive_relative_poses",
        lambda *a, **k: np.linalg.inv(oracle(*a, **k)),
    )
    out = evaluation.evaluate_pose(
        dataset, checkpoints, "indoor", tiny_params(), tmp_path / "p.json", tmp_path / "p.png"
    )
    assert all(r["re_mean"] > 0.01 for r in out["sequences"].values())


def test_real_network_pose_and_report(real_run: Path) -> None:
    metrics = real_run / "metrics"
    pose = json.loads((metrics / "pose_indoor.json").read_text())
    for res in pose["sequences"].values():
        assert math.isfinite(res["ate_mean"]) and res["ate_std"] >= 0
    report = evaluation.render_report(metrics)
    depth = json.loads((metrics / "depth_indoor.json").read_text())
    dark = depth["groups"]["indoor_dark"]["ours"]
    assert "| Indoor Dark | Ours (" in report
    assert f"| {dark['abs_rel']:.3f} | {dark['sq_rel']:.3f} |" in report
    assert "Constant depth" in report
    first = pose["sequences"]["indoor_robust_dark"]
    assert f"{first['ate_mean']:.4f}±{first['ate_std']:.4f}" in report
    assert "M_slow + I_dark ATE" in report
    assert "![trajectory_indoor.png](figures/trajectory_indoor.png)" in report


def test_report_without_metrics_is_an_error(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="no depth"):
        evaluation.render_report(tmp_path)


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
    x = raw_to_input(resize_thermal(raws[1], H, W), params.model.input_mean, params.model.input_std)
    with torch.no_grad():
        direct = 1.0 / model(torch.from_numpy(x)[None, None])[0][0, 0].numpy()
    np.testing.assert_allclose(depth[1], direct, rtol=1e-5)
    with pytest.raises(ValueError, match="uint16"):
        predict.prepare_inputs(raws.astype(np.uint8), H, W, 0.45, 0.225)


def test_consecutive_relative_poses_uses_pose_tgt_ref_order(checkpoints: Path) -> None:
    from thermodepth.checkpoint import load_model
    from thermodepth.geometry import pose_vec2mat

    model, params = load_model(checkpoints / "best_pose.pt", torch.device("cpu"))
    raws = np.random.default_rng(2).integers(7000, 9000, size=(4, H, W), dtype=np.uint16)
    rel = predict.consecutive_relative_poses(model, raws, params, batch_size=2)
    assert rel.shape == (3, 4, 4)
    x = torch.from_numpy(
        predict.prepare_inputs(raws, H, W, params.model.input_mean, params.model.input_std)
    )
    with torch.no_grad():
        expected = pose_vec2mat(model.pose(x[1:2], x[2:3]))[0].double().numpy()  # tgt 1, ref 2
    np.testing.assert_allclose(rel[1], expected, rtol=1e-4, atol=1e-6)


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
