"""Depth and pose prediction from raw thermal frames with a DepthPoseNet.

The one prediction path shared by training validation, the eval stages and ``thermodepth infer``:
raw uint16 counts → :func:`thermodepth.data.preprocess.resize_thermal` to the model's resolution
(``train.height × train.width``) → :func:`~thermodepth.data.preprocess.raw_to_input` → network.

Pose conventions (docs/architecture.md): ``model.pose(tgt_img, ref_img)`` is the 6-vector
of ``ref_T_tgt``. For consecutive frames ``i, i+1`` we ask ``pose(i, i+1)`` = ``(i+1)_T_i`` and
chain its inverse, as SC-SfMLearner's ``test_pose.py`` does
(``global_pose = global_pose @ inv(pose_mat)``), so that a snippet's poses are
``first_T_i`` — the same frame convention as the GT from :func:`poses_relative_to_first`.

Pose baselines use the same contract: :func:`pose_baseline_steps` gives the one ``(i+1)_T_i`` a
static camera (identity) and a constant-velocity model (the mean GT step of the training split)
predict for every pair, :func:`constant_relative_poses` repeats it along a sequence, and
:func:`snippet_pairs` cuts any relative poses into the scored snippets.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import TYPE_CHECKING

import numpy as np
import torch
from tqdm import tqdm

from thermodepth.camera import scale_intrinsics
from thermodepth.data.preprocess import raw_to_input, resize_thermal
from thermodepth.geometry import pose_vec2mat
from thermodepth.metric_keys import CONSTANT_VELOCITY, STATIC
from thermodepth.metrics import mean_rigid_motion
from thermodepth.params import InputNormalization, InputUnits, Params

if TYPE_CHECKING:  # annotations only: predict does not need the model code to run
    from thermodepth.models import DepthPoseNet


def resolve_device(name: str) -> torch.device:
    """``"auto"`` → CUDA when available, else CPU; ``"cpu"``/``"cuda"`` as given.

    Raises:
        ValueError: ``"cuda"`` requested on a machine without a usable GPU.
    """
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise ValueError("device 'cuda' requested but no CUDA GPU is available (use auto or cpu)")
    if name not in ("cpu", "cuda"):
        raise ValueError(f"device must be auto, cpu or cuda, got {name!r}")
    return torch.device(name)


def _model_device(model: torch.nn.Module) -> torch.device:
    return next(model.parameters()).device


def prepare_inputs(
    raws: np.ndarray,
    height: int,
    width: int,
    mean: float,
    std: float,
    normalization: InputNormalization,
    units: InputUnits,
) -> np.ndarray:
    """Network inputs from raw frames.

    Args:
        raws: ``[N, H, W]`` raw values (uint16).
        height, width: the model's resolution.
        mean, std, normalization, units: ``model.input_mean``/``input_std``/
            ``input_normalization``/``input_units``.

    Returns:
        float32 ``[N, 1, height, width]``.
    """
    raws = np.asarray(raws)
    if raws.ndim != 3:
        raise ValueError(f"prepare_inputs: expected raw frames [N, H, W], got shape {raws.shape}")
    if raws.dtype != np.uint16:
        raise ValueError(f"prepare_inputs: expected uint16 raw counts, got {raws.dtype}")
    resized = np.stack([resize_thermal(r, height, width) for r in raws])
    return raw_to_input(resized, mean, std, normalization, units)[:, None]


@torch.no_grad()
def depth_from_inputs(model: DepthPoseNet, inputs: torch.Tensor) -> torch.Tensor:
    """Depth ``[B, 1, H, W]`` (= 1 / finest disparity) from network inputs ``[B, 1, H, W]``."""
    if inputs.ndim != 4 or inputs.shape[1] != 1:
        raise ValueError(f"depth_from_inputs: expected [B, 1, H, W], got {tuple(inputs.shape)}")
    disparities = model(inputs)
    return 1.0 / disparities[0]


@torch.no_grad()
def predict_depth(
    model: DepthPoseNet,
    raws: np.ndarray,
    params: Params,
    batch_size: int = 8,
    progress: bool = False,
) -> np.ndarray:
    """Predicted depth of raw frames at the model's resolution.

    Args:
        model: a DepthPoseNet in eval mode.
        raws: ``[N, H, W]`` uint16 raw counts (any size; resized to the model's resolution).
        params: the model's :class:`~thermodepth.params.Params` (``train.height/width``,
            ``model.input_mean/std``), e.g. from ``checkpoint.load_model``.

    Returns:
        float32 ``[N, train.height, train.width]`` depth (arbitrary monocular scale).
    """
    if batch_size < 1:
        raise ValueError(f"predict_depth: batch_size must be >= 1, got {batch_size}")
    height, width = params.train.height, params.train.width
    device = _model_device(model)
    out = []
    starts = range(0, len(raws), batch_size)
    for start in tqdm(starts, desc="depth", unit="batch", disable=not progress, leave=False):
        chunk = prepare_inputs(
            raws[start : start + batch_size],
            height,
            width,
            params.model.input_mean,
            params.model.input_std,
            params.model.input_normalization,
            params.model.input_units,
        )
        depth = depth_from_inputs(model, torch.from_numpy(chunk).to(device))
        out.append(depth[:, 0].float().cpu().numpy())
    if not out:
        return np.zeros((0, height, width), dtype=np.float32)
    return np.concatenate(out)


def _to_homogeneous(poses: np.ndarray) -> np.ndarray:
    """``[N, 3, 4]`` → ``[N, 4, 4]``."""
    out = np.zeros((poses.shape[0], 4, 4), dtype=np.float64)
    out[:, :3, :] = poses
    out[:, 3, 3] = 1.0
    return out


def consecutive_input_chunks(
    raws: np.ndarray, params: Params, batch_size: int, progress: bool = False, scale: int = 1
) -> Iterator[np.ndarray]:
    """Network inputs of a sequence's frames in overlapping chunks for consecutive pairs.

    Chunk ``k`` holds frames ``k·batch_size … (k+1)·batch_size`` (``batch_size + 1`` frames, the
    last chunk fewer), so its pairs ``(chunk[:-1], chunk[1:])`` are ``batch_size`` consecutive
    pairs and the chunks together give every pair ``(i, i+1)`` once, in order.

    Args:
        raws: ``[N, H, W]`` uint16 raw frames in time order.
        params: the model's params (``train.height/width``, ``model.input_*``).

        scale: the inputs at ``scale ×`` the model's resolution (``model.pose_input_scale``).

    Yields:
        float32 ``[n, 1, scale · train.height, scale · train.width]`` (:func:`prepare_inputs`).
    """
    starts = range(0, len(raws) - 1, batch_size)
    for start in tqdm(starts, desc="pose", unit="batch", disable=not progress, leave=False):
        yield prepare_inputs(
            raws[start : start + batch_size + 1],
            scale * params.train.height,
            scale * params.train.width,
            params.model.input_mean,
            params.model.input_std,
            params.model.input_normalization,
            params.model.input_units,
        )


@torch.no_grad()
def consecutive_relative_poses(
    model: DepthPoseNet,
    raws: np.ndarray,
    params: Params,
    batch_size: int = 8,
    progress: bool = False,
    K: np.ndarray | None = None,
) -> np.ndarray:
    """Pose network output between consecutive frames, ``(i+1)_T_i`` for ``i = 0..N−2``.

    With a shared-encoder pose head each frame is encoded once and its features reused for the
    pairs it belongs to (the encoder is per-frame, so this equals encoding every pair
    separately; eval mode, no batch-norm update). A separate pose encoder sees each pair stacked.

    Args:
        raws: ``[N, H, W]`` uint16 raw counts of a sequence in time order, ``N >= 2``.
        K: float ``[3, 3]`` intrinsics at the raws' ``H × W`` (scaled here to the pose
            network's resolution, ``model.pose_input_scale`` × the model's); required by any
            ``model.pose_prior`` but ``none``.

    Returns:
        float64 ``[N − 1, 4, 4]``.
    """
    if len(raws) < 2:
        raise ValueError(f"consecutive_relative_poses: need >= 2 frames, got {len(raws)}")
    if batch_size < 1:
        raise ValueError(f"consecutive_relative_poses: batch_size must be >= 1, got {batch_size}")
    device = _model_device(model)
    scale = model.pose_input_scale  # the pose network's resolution
    K_model = None
    if K is not None:
        size = (scale * params.train.height, scale * params.train.width)
        K_model = torch.from_numpy(scale_intrinsics(K, raws.shape[1:], size)).float().to(device)
    mats = []
    for chunk in consecutive_input_chunks(raws, params, batch_size, progress, scale):
        imgs = torch.from_numpy(chunk).to(device)
        features = model.encode(imgs) if model.shares_encoder else None
        mats.append(consecutive_pair_poses(model, imgs, features, K_model))  # [B, 4, 4]
    return np.concatenate(mats)


def consecutive_pair_poses(
    model: DepthPoseNet,
    imgs: torch.Tensor,
    features: list[torch.Tensor] | None,
    K: torch.Tensor | None,
) -> np.ndarray:
    """``(i+1)_T_i`` of the consecutive pairs of pose-network inputs ``imgs [n + 1, 1, h, w]``.

    Args:
        features: ``model.encode(imgs)`` for a shared-encoder pose head (reused, not encoded
            again), else None.
        K: float ``[3, 3]`` intrinsics at ``h × w``, or None (``model.pose_prior: none``).

    Returns:
        float64 ``[n, 4, 4]``.
    """
    tgt_feats = ref_feats = None
    if features is not None:
        tgt_feats, ref_feats = [f[:-1] for f in features], [f[1:] for f in features]
    pairs_K = None if K is None else K.expand(len(imgs) - 1, 3, 3)
    vec = model.pose(imgs[:-1], imgs[1:], tgt_feats, ref_feats, pairs_K)  # [n, 6], (i+1)_T_i
    return pose_vec2mat(vec).double().cpu().numpy()


def chain_relative_poses(relative: np.ndarray) -> np.ndarray:
    """Poses relative to the first frame from consecutive ``(i+1)_T_i`` matrices.

    ``first_T_(i+1) = first_T_i @ inv((i+1)_T_i)`` (SC-SfMLearner ``test_pose.py``).

    Args:
        relative: ``[M, 4, 4]`` (or ``[M, 3, 4]``) consecutive relative poses.

    Returns:
        float64 ``[M + 1, 4, 4]``, the first one the identity.
    """
    relative = np.asarray(relative, dtype=np.float64)
    if relative.ndim != 3 or relative.shape[1:] not in ((3, 4), (4, 4)):
        raise ValueError(
            f"chain_relative_poses: expected [M, 4, 4] or [M, 3, 4], got {relative.shape}"
        )
    if relative.shape[1] == 3:
        relative = _to_homogeneous(relative)
    out = np.empty((relative.shape[0] + 1, 4, 4), dtype=np.float64)
    out[0] = np.eye(4)
    for i, rel in enumerate(relative):
        out[i + 1] = out[i] @ np.linalg.inv(rel)
    return out


def poses_relative_to_first(world_T_cam: np.ndarray) -> np.ndarray:
    """GT snippet poses ``first_T_i = inv(world_T_first) @ world_T_i``.

    Args:
        world_T_cam: ``[L, 3, 4]`` camera-to-world poses (rows of ``poses_T.txt``).

    Returns:
        float64 ``[L, 3, 4]``; equals SfMLearner's ``inv(R_0) @ [R_i | t_i − t_0]``.
    """
    poses = np.asarray(world_T_cam, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (3, 4):
        raise ValueError(f"poses_relative_to_first: expected [L, 3, 4], got {poses.shape}")
    homo = _to_homogeneous(poses)
    return (np.linalg.inv(homo[0]) @ homo)[:, :3, :]


def snippet_windows(num_frames: int, length: int) -> list[range]:
    """All windows of ``length`` consecutive frames (stride 1), as SfMLearner's test snippets."""
    if length < 2:
        raise ValueError(f"snippet length must be >= 2, got {length}")
    return [range(s, s + length) for s in range(num_frames - length + 1)]


def gt_relative_poses(world_T_cam: np.ndarray) -> np.ndarray:
    """GT consecutive relative poses ``(i+1)_T_i = inv(world_T_(i+1)) @ world_T_i``.

    The convention of :func:`consecutive_relative_poses` (what the network predicts), so that
    ``chain_relative_poses(gt_relative_poses(p))`` equals ``poses_relative_to_first(p)``.

    Args:
        world_T_cam: ``[N, 3, 4]`` camera-to-world poses, ``N >= 2``.

    Returns:
        float64 ``[N − 1, 4, 4]``.
    """
    poses = np.asarray(world_T_cam, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (3, 4) or len(poses) < 2:
        raise ValueError(f"gt_relative_poses: expected [N >= 2, 3, 4], got {poses.shape}")
    homo = _to_homogeneous(poses)
    return np.linalg.inv(homo[1:]) @ homo[:-1]


def pose_baseline_steps(train_poses: list[np.ndarray]) -> dict[str, np.ndarray]:
    """The relative pose ``(i+1)_T_i`` ``[4, 4]`` each pose baseline predicts for every pair.

    * ``static``: the identity (a camera that never moves);
    * ``constant_velocity``: the mean consecutive-frame GT motion of the training split, pooled
      over the consecutive pairs of every training sequence, averaged by
      :func:`~thermodepth.metrics.mean_rigid_motion` (chordal mean rotation, mean translation).
      Gap 1 in the processed frames, the gap of the scored snippets (both splits are subsampled
      by the same speed rule at extract).

    Args:
        train_poses: the ``[N_k, 3, 4]`` camera-to-world poses of each training sequence.
    """
    steps = [gt_relative_poses(p) for p in train_poses if len(p) >= 2]
    if not steps:
        raise ValueError("pose baselines: no training sequence with >= 2 frames")
    return {STATIC: np.eye(4), CONSTANT_VELOCITY: mean_rigid_motion(np.concatenate(steps))}


def constant_relative_poses(step: np.ndarray, num_frames: int) -> np.ndarray:
    """The same relative pose ``step [4, 4]`` for each of the ``num_frames − 1`` pairs."""
    step = np.asarray(step, dtype=np.float64)
    if step.shape != (4, 4):
        raise ValueError(f"constant_relative_poses: expected [4, 4], got {step.shape}")
    return np.tile(step, (max(num_frames - 1, 0), 1, 1))


def snippet_pairs(
    world_T_cam: np.ndarray, relative: np.ndarray, length: int
) -> list[tuple[np.ndarray, np.ndarray]]:
    """The scored snippets of a sequence: ``(gt [L, 3, 4], pred [L, 3, 4])`` per window.

    Args:
        world_T_cam: ``[N, 3, 4]`` GT camera-to-world poses.
        relative: ``[N − 1, 4, 4]`` predicted ``(i+1)_T_i`` (network or baseline).
        length: snippet length L (all windows of L consecutive frames, stride 1).
    """
    if len(relative) != len(world_T_cam) - 1:
        raise ValueError(
            f"snippet_pairs: {len(relative)} relative poses for {len(world_T_cam)} frames"
        )
    return [
        (
            poses_relative_to_first(world_T_cam[w.start : w.stop]),
            chain_relative_poses(relative[w.start : w.stop - 1])[:, :3, :],
        )
        for w in snippet_windows(len(world_T_cam), length)
    ]
