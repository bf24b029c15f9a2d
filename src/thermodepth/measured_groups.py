"""The groups a loss diagnostic measures, with their ground truth at the training resolution.

Shared by :mod:`thermodepth.loss_signal` and :mod:`thermodepth.pose_optimum` (and their tools in
``tools/``): both walk every ``stride``-th group of the map stage's cache of a split, crop and
resize the GT like the training's validation-style samples (augmentation off), and compare the
training loss against the GT depth and poses.
"""

from __future__ import annotations

import argparse
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from thermodepth.data.processed import ProcessedSequence, load_split
from thermodepth.geometry import relative_pose
from thermodepth.mapcache import MappingCache, open_cache
from thermodepth.metrics import layout_prior
from thermodepth.params import SCENE_TYPES, Params, load_params
from thermodepth.stage import StageError
from thermodepth.training.dataset import Augmentation, apply_window, draw_window


@dataclass(frozen=True)
class MeasuredGroup:
    """One group of a split at the training resolution.

    Attributes:
        sequence: the group's sequence.
        group: its number in the cache's index of the sequence (the key of
            :class:`~thermodepth.training.dataset.GroupDataset` samples ``(epoch, group)``).
        positions: the ``L`` frame numbers, time order, the target in the middle.
        gt: ``[L, h, w]`` GT depth of every frame (0: no measurement), nearest-neighbour resized.
        prior: ``[h, w]`` the layout prior at this size, not yet median-scaled.
        ref_T_tgt: ``[L, 4, 4]`` float64 GT transforms from the target to each frame (the
            target's own entry is the identity).
    """

    sequence: ProcessedSequence
    group: int
    positions: list[int]
    gt: np.ndarray
    prior: np.ndarray
    ref_T_tgt: np.ndarray


def median_scaled(depth: np.ndarray, gt: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """``depth [h, w]`` scaled so that its median over ``valid`` equals the GT's (the depth
    evaluation's per-image median scaling)."""
    return depth * (np.median(gt[valid]) / np.median(depth[valid]))


def median_scaled_frames(depth: np.ndarray, gt: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """:func:`median_scaled` per frame of ``[L, h, w]`` arrays (float64); a frame without valid
    GT is left as it is."""
    return np.stack(
        [
            median_scaled(d, g, v) if v.any() else d.astype(np.float64)
            for d, g, v in zip(depth, gt, valid, strict=True)
        ]
    )


def measured_groups(
    sequences: Sequence[ProcessedSequence],
    cache: MappingCache,
    prior: np.ndarray,
    params: Params,
    stride: int,
    desc: str,
) -> Iterator[MeasuredGroup]:
    """Every ``stride``-th group of each sequence in ``cache`` (a tqdm bar ``desc`` over them).

    Args:
        sequences: the sequences (GT depth and poses needed), each in ``cache``.
        cache: the map stage's cache of the scene (its group index).
        prior: the layout prior ``[H, W]`` at the processed size.
        params: ``train.height``/``width`` are the size.
        stride: every ``stride``-th group, ``>= 1``.
        desc: the progress bar's label.

    Raises:
        ValueError: ``stride < 1``, a sequence without GT depth or poses, or a prior of another
            size than a sequence's frames (each names the sequence).
    """
    if stride < 1:
        raise ValueError(f"need stride >= 1, got {stride}")
    for seq in sequences:
        if not (seq.has_depth() and seq.has_poses):
            raise ValueError(f"{seq.path}: the measurement needs GT depth and poses")
        if prior.shape != seq.shape:
            raise ValueError(
                f"{seq.path}: frames {seq.shape} but the layout prior is {prior.shape}"
            )
    tp = params.train
    no_augmentation = Augmentation(tp.height, tp.width, False, 0.0, enabled=False)
    total = sum(len(range(0, len(cache.index(s.name)), stride)) for s in sequences)
    with tqdm(total=total, desc=desc, unit="group") as bar:
        for seq in sequences:
            window = draw_window(np.random.default_rng(0), no_augmentation, *seq.shape)
            small_prior = apply_window(prior[None], window, tp.height, tp.width, nearest=True)[0]
            world_T_cam = torch.from_numpy(seq.poses)  # float64 [N, 3, 4]
            index = cache.index(seq.name)
            for g in range(0, len(index), stride):
                positions = [int(p) for p in index[g]]
                gt = np.stack([seq.read_depth(p) for p in positions])
                mid = positions[len(positions) // 2]
                yield MeasuredGroup(
                    sequence=seq,
                    group=g,
                    positions=positions,
                    gt=apply_window(gt, window, tp.height, tp.width, nearest=True),
                    prior=small_prior,
                    ref_T_tgt=relative_pose(
                        world_T_cam[[mid] * len(positions)], world_T_cam[positions]
                    ).numpy(),
                )
                bar.update()


def add_split_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of a diagnostic tool that choose what it measures (see :func:`open_split`)."""
    parser.add_argument("--scene", required=True, choices=SCENE_TYPES)
    parser.add_argument("--split", default="val", choices=("train", "val"))
    parser.add_argument("--stride", type=int, default=4, help="every n-th group (default 4)")
    parser.add_argument("--processed", type=Path, default=Path("data/processed"))
    parser.add_argument("--cache", type=Path, help="default: data/mapped/<scene>")
    parser.add_argument("--params", type=Path, default=Path("params.yaml"))
    parser.add_argument("--out", type=Path, help="JSON file for the result")


@dataclass(frozen=True)
class OpenedSplit:
    """What :func:`open_split` read: the params, the checked cache, both splits, the prior."""

    params: Params
    cache: MappingCache
    train: list[ProcessedSequence]
    measured: list[ProcessedSequence]
    prior: np.ndarray


def open_split(args: argparse.Namespace) -> OpenedSplit:
    """Read what :func:`add_split_arguments`' options name.

    The cache must have been built with the params' ``mapping`` section (else a
    :class:`~thermodepth.stage.StageError` naming its manifest); the layout prior is the
    training split's (:func:`~thermodepth.metrics.layout_prior`, ``eval`` caps of the scene).
    """
    params = load_params(args.params)
    cache = open_cache(args.cache or Path("data/mapped") / args.scene)
    cache.check_params(params.mapping, args.scene)
    train = load_split(args.processed, "train", args.scene)
    measured = load_split(args.processed, args.split, args.scene)
    if not measured:
        raise StageError(f"{args.processed}: no {args.split} sequences of scene {args.scene}")
    prior = layout_prior(train, params.eval.min_depth, params.eval.max_depth[args.scene])
    return OpenedSplit(params, cache, list(train), list(measured), prior)
