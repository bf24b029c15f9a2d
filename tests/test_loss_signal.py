"""thermodepth.loss_signal and tools/loss_signal.py: what the photometric loss tells the nets."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from diagnostics_helpers import H, K, W, plane_group, tiny_measured_data
from hardening_helpers import run_tool
from thermodepth.config import to_dict
from thermodepth.loss_signal import (
    ALPHAS,
    blend_depth,
    direction_cosine,
    gradient_agreement,
    measure_group,
    rotation_about,
)
from thermodepth.measured_groups import median_scaled, median_scaled_frames
from thermodepth.params import load_params

ROOT = Path(__file__).resolve().parents[1]
PARAMS = load_params(ROOT / "params.yaml")


def test_rotation_about_is_rodrigues() -> None:
    R = rotation_about((0.0, 0.0, 2.0), math.pi / 2)  # the axis need not be unit
    np.testing.assert_allclose(R @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-12)
    R = rotation_about((1.0, 1.0, 0.0), 0.3)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(R @ [1.0, 1.0, 0.0], [1.0, 1.0, 0.0], atol=1e-12)


def test_direction_cosine_judges_the_direction_only() -> None:
    t_gt = np.array([0.0, 0.0, 1.0])
    t = rotation_about((0.0, 1.0, 0.0), 0.1) @ t_gt
    back = -(t_gt - t)  # a gradient whose descent is the way back
    assert direction_cosine(back, t, t_gt) == pytest.approx(1.0)
    assert direction_cosine(-back, t, t_gt) == pytest.approx(-1.0)
    # a gradient along t changes the length only: no information on the direction
    assert direction_cosine(t * 3.0, t, t_gt) == pytest.approx(0.0, abs=1e-12)
    # the length part of a gradient does not count
    assert direction_cosine(back + 5.0 * t, t, t_gt) == pytest.approx(1.0)


def test_gradient_agreement_is_the_weighted_share_pointing_towards_gt() -> None:
    grad = np.array([[-1.0, -3.0], [2.0, 0.0]])
    log_error = np.array([[0.5, -0.5], [-0.5, 0.5]])  # pixel 0 right, 1 wrong, 2 right
    mask = np.array([[True, True], [True, False]])
    assert gradient_agreement(grad, log_error, mask) == pytest.approx((1.0 + 2.0) / 6.0)
    assert gradient_agreement(np.zeros((2, 2)), log_error, mask) is None


def test_blend_and_median_scaling() -> None:
    prior = np.array([[1.0, 4.0], [2.0, 8.0]])
    gt = np.array([[4.0, 1.0], [0.0, 2.0]])
    valid = gt > 0
    np.testing.assert_allclose(blend_depth(prior, gt, valid, 0.0), prior)
    np.testing.assert_allclose(blend_depth(prior, gt, valid, 1.0), [[4.0, 1.0], [2.0, 2.0]])
    np.testing.assert_allclose(blend_depth(prior, gt, valid, 0.5), [[2.0, 2.0], [2.0, 4.0]])
    scaled = median_scaled(prior, gt, valid)
    assert np.median(scaled[valid]) == pytest.approx(np.median(gt[valid]))
    frames = median_scaled_frames(
        np.stack([prior, prior]), np.stack([gt, gt]), np.stack([valid, np.zeros_like(valid)])
    )
    np.testing.assert_allclose(frames[0], scaled)
    np.testing.assert_allclose(frames[1], prior)  # no valid GT: left as it is


def _measure(textured: bool) -> tuple[dict, dict, float]:
    images, gt, poses = plane_group(textured)
    prior = np.ones((H, W))  # a constant prior: after median scaling, the plane's median depth
    return measure_group(
        images, gt, prior, poses, torch.tensor(K, dtype=torch.float32), PARAMS, (0.01, 100.0), 5.0
    )


def test_the_loss_of_a_textured_plane_points_back_to_the_truth() -> None:
    """An analytic scene (a slanted textured plane, rendered by ray casting): at the GT depth
    the loss turns a 5°-off translation back towards GT, and it finds the flat prior worse than
    the truth; the depth gradient from the prior pulls the depth the right way."""
    cosine, agreement, ratio = _measure(textured=True)
    assert set(cosine) == set(ALPHAS) and set(agreement) == set(ALPHAS[:-1])
    # measured 0.997, 4.7 and 0.99; with the references' poses inverted 0.04, 0.99 and 0.45
    assert cosine[1.0] > 0.9
    assert ratio > 2.0
    assert agreement[0.0] is not None and agreement[0.0] > 0.8


def test_a_textureless_image_carries_no_signal() -> None:
    cosine, agreement, ratio = _measure(textured=False)
    assert all(c == 0.0 for c in cosine.values())
    assert all(a is None for a in agreement.values())
    assert ratio == 1.0


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, Path]:
    """(processed root, indoor cache, params file) of tiny random sequences, interval 1."""
    return tiny_measured_data(tmp_path_factory.mktemp("signal"))


def test_tool_measures_every_method_on_the_val_split(
    data: tuple[Path, Path, Path], tmp_path: Path
) -> None:
    processed, cache, params_file = data
    out = tmp_path / "signal.json"
    code, stdout, err = run_tool(
        "loss_signal.py", "--scene", "indoor", "--processed", processed, "--cache", cache,
        "--params", params_file, "--stride", "2", "--methods", "raw", "tctr_lde", "--out", out,
    )  # fmt: skip
    assert code == 0, err
    result = json.loads(out.read_text())
    assert result["sequences"] == ["indoor_val1"] and result["stride"] == 2
    # 8 frames, groups t-1, t, t+1: 6 groups, every 2nd of them measured
    assert {m: r["groups"] for m, r in result["methods"].items()} == {"raw": 3, "tctr_lde": 3}
    for r in result["methods"].values():
        assert set(r["translation_cosine"]) == {"0", "0.5", "1"}
        assert all(-1.0 <= c <= 1.0 for c in r["translation_cosine"].values())
        assert all(0.0 <= a <= 1.0 for a in r["depth_agreement"].values())
        assert r["prior_over_gt"] > 0
    assert "| indoor | `raw` | 3 |" in stdout and "| indoor | `tctr_lde` | 3 |" in stdout


def test_tool_refuses_a_cache_of_other_params(
    data: tuple[Path, Path, Path], tmp_path: Path
) -> None:
    processed, cache, params_file = data
    other = load_params(params_file)
    other_file = tmp_path / "other.yaml"
    other = dataclasses.replace(other, mapping=dataclasses.replace(other.mapping, interval=2))
    other_file.write_text(yaml.safe_dump(to_dict(other)))
    code, _, err = run_tool(
        "loss_signal.py", "--scene", "indoor", "--processed", processed, "--cache", cache,
        "--params", other_file, "--out", tmp_path / "x.json",
    )  # fmt: skip
    assert code == 1
    assert "manifest.json" in err and "interval=1 (params: 2)" in err
    assert not (tmp_path / "x.json").exists()
