"""Test data of the loss diagnostics (test_loss_signal, test_pose_optimum): an analytic scene (a
slanted textured plane, rendered by ray casting, no warp of ours) and a tiny processed split with
its mapping cache for the tools' end-to-end runs.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import torch
import yaml

from conftest import make_processed_vivid
from thermodepth.config import to_dict
from thermodepth.mapcache import write_cache
from thermodepth.params import load_params

ROOT = Path(__file__).resolve().parents[1]

H, W, F = 48, 64, 40.0
K = np.array([[F, 0.0, (W - 1) / 2], [0.0, F, (H - 1) / 2], [0.0, 0.0, 1.0]])
Z0, SLANT = 4.0, 0.6  # the plane Z = Z0 + SLANT * Y (a floor-like slant: nearer at the bottom)
# camera centres of the group (reference, target, reference): forward and to the right
CENTERS = (np.array([-0.06, 0.0, -0.25]), np.zeros(3), np.array([0.06, 0.0, 0.25]))


def texture(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """A smooth texture on the plane, in [0, 1] (plane coordinates in metres)."""
    v = np.sin(2.1 * x) + np.cos(2.7 * y + 0.4) + 0.7 * np.sin(1.3 * (x + 1.6 * y))
    return (v + 2.7) / 5.4


def render(center: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Image and z-depth ``[H, W]`` of the textured plane from a camera at ``center`` (the
    target's orientation): ray-plane intersection, no warp of ours involved."""
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    dx, dy = (u - K[0, 2]) / F, (v - K[1, 2]) / F
    lam = (Z0 + SLANT * center[1] - center[2]) / (1.0 - SLANT * dy)
    return texture(center[0] + lam * dx, center[1] + lam * dy), lam


def plane_group(textured: bool = True) -> tuple[torch.Tensor, np.ndarray, list[np.ndarray]]:
    """Loss images ``[3, 1, H, W]``, GT depth ``[3, H, W]`` and ``ref_T_tgt`` ``[4, 4]`` of a
    camera moving forward and to the right along the group (reference, target, reference)."""
    images, depths, poses = [], [], []
    for c in CENTERS:
        img, depth = render(c)
        images.append(img if textured else np.full_like(img, 0.5))
        depths.append(depth)
        T = np.eye(4)
        T[:3, 3] = -c  # ref_T_tgt: target points into the reference frame (no rotation)
        poses.append(T)
    return torch.tensor(np.stack(images), dtype=torch.float32)[:, None], np.stack(depths), poses


def tiny_measured_data(base: Path) -> tuple[Path, Path, Path]:
    """(processed root, indoor cache, params file) of tiny random sequences under ``base``: 8
    frames of 48×64, groups t−1, t, t+1 (interval 1), training size 40×48."""
    processed = make_processed_vivid(base, n_frames=8, h=48, w=64)
    defaults = load_params(ROOT / "params.yaml")
    params = dataclasses.replace(
        defaults,
        mapping=dataclasses.replace(defaults.mapping, interval=1, workers=1),
        train=dataclasses.replace(defaults.train, height=40, width=48),
        model=dataclasses.replace(defaults.model, pretrained_weights=None),
    )
    params_file = base / "params.yaml"
    params_file.write_text(yaml.safe_dump(to_dict(params)))
    cache = base / "mapped" / "indoor"
    write_cache(processed, cache, "indoor", params.mapping)
    return processed, cache, params_file
