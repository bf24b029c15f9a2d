"""thermodepth.pose_optimum and tools/pose_optimum.py: where the loss puts the translation."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from diagnostics_helpers import K, plane_group, tiny_measured_data
from hardening_helpers import run_tool, save_test_checkpoint
from thermodepth.geometry import euler2mat
from thermodepth.loss_signal import rotation_about
from thermodepth.losses import loss_image
from thermodepth.metrics import mean_rigid_motion
from thermodepth.params import load_params
from thermodepth.pose_optimum import (
    ANGLES,
    ROTATION_ERRORS,
    alignment_rotation,
    mean_steps,
    measure_pair,
    rotation_angle,
    summarize,
    translation_angle,
)
from thermodepth.predict import pose_baseline_steps

ROOT = Path(__file__).resolve().parents[1]
PARAMS = load_params(ROOT / "params.yaml")


def test_translation_and_rotation_angles() -> None:
    assert translation_angle(np.array([1.0, 0, 0]), np.array([0, 2.0, 0])) == pytest.approx(90.0)
    assert translation_angle(np.array([1.0, 1, 0]), np.array([3.0, 3, 0])) == pytest.approx(0.0)
    assert translation_angle(np.array([1.0, 0, 0]), np.array([-1.0, 0, 0])) == pytest.approx(180)
    assert np.isnan(translation_angle(np.zeros(3), np.ones(3)))
    R = rotation_about((0.3, -1.0, 0.2), 0.25)
    assert rotation_angle(R, np.eye(3)) == pytest.approx(0.25)
    assert rotation_angle(R, R) == pytest.approx(0.0, abs=1e-7)


def test_mean_steps_of_a_constant_velocity_trajectory() -> None:
    """A camera that yaws by the same angle and moves the same step in its own frame each frame:
    the mean ``ref_T_tgt`` at offset ``k`` is the ``k``-th power of the one-frame transform."""
    step = np.eye(4)
    step[:3, :3] = euler2mat(torch.tensor([[0.0, 0.02, 0.0]], dtype=torch.float64))[0].numpy()
    step[:3, 3] = [0.01, 0.0, 0.2]
    world = [np.eye(4)]
    for _ in range(11):
        world.append(world[-1] @ step)  # world_T_(i+1) = world_T_i @ i_T_(i+1)
    poses = np.stack(world)[:, :3, :]
    means = mean_steps([poses, poses[:7]], (2, -3))
    inv = np.linalg.inv(step)  # (i+1)_T_i: target points into the next frame
    np.testing.assert_allclose(means[2], inv @ inv, atol=1e-9)
    np.testing.assert_allclose(means[-3], step @ step @ step, atol=1e-9)
    with pytest.raises(ValueError, match="offset 0"):
        mean_steps([poses], (0,))
    with pytest.raises(ValueError, match="no training pair at offset 20"):
        mean_steps([poses], (20,))


def test_mean_steps_pool_every_pair_and_match_the_constant_velocity_baseline() -> None:
    """On a wandering trajectory: offset 1 is exactly the eval stages' constant-velocity step,
    and offset ±k the chordal/arithmetic mean of every ``(i, i ± k)`` pair, recomputed by a
    plain loop over ``inv(world_ref) @ world_tgt``."""
    rng = np.random.default_rng(3)
    seqs = []
    for n in (13, 9, 4):
        world = [np.eye(4)]
        for _ in range(n - 1):
            step = np.eye(4)
            angles = torch.from_numpy(rng.normal(0, 0.05, (1, 3)))
            step[:3, :3] = euler2mat(angles)[0].numpy()
            step[:3, 3] = rng.normal([0.0, 0.0, 0.3], 0.1)
            world.append(world[-1] @ step)
        seqs.append(np.stack(world)[:, :3, :])
    means = mean_steps(seqs, (1, 4, -4))
    np.testing.assert_array_equal(means[1], pose_baseline_steps(seqs)["constant_velocity"])
    for offset in (4, -4):
        pairs = []
        for poses in seqs:
            hom = np.concatenate([poses, np.tile([[[0, 0, 0, 1.0]]], (len(poses), 1, 1))], 1)
            for tgt in range(len(poses)):
                if 0 <= tgt + offset < len(poses):
                    pairs.append(np.linalg.inv(hom[tgt + offset]) @ hom[tgt])
        assert len(pairs) == 9 + 5  # the 4-frame sequence has no pair at gap 4
        np.testing.assert_allclose(means[offset], mean_rigid_motion(np.stack(pairs)), atol=1e-9)


def _plane_pair(ref: int) -> dict[str, float]:
    """:func:`measure_pair` on the ray-cast plane (GT depth), from a mean step 10° off GT."""
    images, gt, poses = plane_group()
    mean = np.eye(4)
    mean[:3, 3] = rotation_about((0.0, 1.0, 0.0), np.radians(10.0)) @ poses[ref][:3, 3]
    K_t = torch.tensor(K, dtype=torch.float32)
    return measure_pair(
        loss_image(images, PARAMS.loss.image_normalization),
        alignment_rotation(images, ref, K_t),
        torch.tensor(gt, dtype=torch.float32)[:, None],
        ref,
        K_t,
        poses[ref],
        mean,
        PARAMS.loss,
    )


@pytest.mark.parametrize("ref", [0, 2])
def test_with_the_gt_rotation_the_loss_finds_the_translation(ref: int) -> None:
    """The analytic scene: with the true rotation fixed, the loss's minimum puts the translation
    within a degree of GT from a start 10° off (measured 0.05° and 0.75°)."""
    measured = _plane_pair(ref)
    assert set(measured) == {f"angle_{a}" for a in ANGLES} | {
        f"rotation_error_{r}" for r in ROTATION_ERRORS
    }
    assert measured["angle_mean_step"] == pytest.approx(10.0)
    assert measured["angle_gt_rotation"] < 2.0


@pytest.mark.parametrize("ref", [0, 2])
def test_a_rotation_that_absorbs_the_lateral_step_misleads_the_translation(ref: int) -> None:
    """The camera only translates (forward and to the right). The pure-rotation alignment
    explains part of the lateral flow as a turn (measured 0.019 rad, GT 0), and with that
    rotation fixed the loss's best translation is further from GT than the 10° start (measured
    19.6° / 18.9°); fitting the rotation too undoes part of it (measured 9.0° / 0.9°)."""
    measured = _plane_pair(ref)
    assert measured["rotation_error_alignment"] > 0.01
    assert measured["angle_alignment"] > measured["angle_mean_step"]
    assert measured["angle_free"] < measured["angle_alignment"]
    assert measured["rotation_error_free"] < measured["rotation_error_alignment"]


def test_summarize_skips_undefined_angles() -> None:
    keys = [f"angle_{a}" for a in ANGLES] + [f"rotation_error_{r}" for r in ROTATION_ERRORS]
    rows = [dict.fromkeys(keys, 1.0), dict.fromkeys(keys, 3.0), dict.fromkeys(keys, 8.0)]
    rows[2]["angle_free"] = float("nan")
    s = summarize(rows)
    assert s["pairs"] == 3
    assert s["angle_mean_step"] == {"median": 3.0, "mean": 4.0}
    assert s["angle_free"] == {"median": 2.0, "mean": 2.0}
    assert summarize([])["angle_free"] == {"median": None, "mean": None}


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, Path]:
    """(processed root, indoor cache, params file) of tiny random sequences, interval 1."""
    return tiny_measured_data(tmp_path_factory.mktemp("optimum"))


def test_tool_measures_gt_and_model_depth(data: tuple[Path, Path, Path], tmp_path: Path) -> None:
    processed, cache, params_file = data
    checkpoint = save_test_checkpoint(tmp_path / "model.pt", load_params(params_file))
    out = tmp_path / "optimum.json"
    code, stdout, err = run_tool(
        "pose_optimum.py", "--scene", "indoor", "--processed", processed, "--cache", cache,
        "--params", params_file, "--stride", "3", "--checkpoint", checkpoint, "--out", out,
        "--figure", tmp_path / "optimum.png",
    )  # fmt: skip
    assert code == 0, err
    result = json.loads(out.read_text())
    assert result["split"] == "val" and result["stride"] == 3
    assert set(result["depth"]) == {"gt", "model"}
    for per_seq in result["depth"].values():
        assert set(per_seq) == {"indoor_val1", "all"}
        # 8 frames, groups t-1, t, t+1: 6 groups, every 3rd measured, 2 references each
        assert per_seq["all"]["pairs"] == 4
        for a in ANGLES:
            median = per_seq["all"][f"angle_{a}"]["median"]
            assert median is not None and 0.0 <= median <= 180.0
    # the mean step is the same in both rows (it does not depend on the depth)
    assert result["depth"]["gt"]["all"]["angle_mean_step"] == pytest.approx(
        result["depth"]["model"]["all"]["angle_mean_step"]
    )
    assert (tmp_path / "optimum.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "| indoor | gt | all | 4 |" in stdout and "| indoor | model | all | 4 |" in stdout


def test_tool_refuses_a_checkpoint_of_other_inputs(
    data: tuple[Path, Path, Path], tmp_path: Path
) -> None:
    processed, cache, params_file = data
    params = load_params(params_file)
    other = dataclasses.replace(params, train=dataclasses.replace(params.train, height=48))
    checkpoint = save_test_checkpoint(tmp_path / "other.pt", other)
    code, _, err = run_tool(
        "pose_optimum.py", "--scene", "indoor", "--processed", processed, "--cache", cache,
        "--params", params_file, "--checkpoint", checkpoint, "--out", tmp_path / "x.json",
    )  # fmt: skip
    assert code == 1
    assert "other.pt" in err and "train.height=48" in err
    assert not (tmp_path / "x.json").exists()
    assert list(tmp_path.iterdir()) == [checkpoint]
