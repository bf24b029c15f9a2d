"""Training samples: 3-frame groups of raw network inputs and mapped loss images, with augmentation.

The network sees the *raw* thermal frames (``raw_to_input``, paper Fig. 4); the losses see the
group-wise mapped frames (TCTR + LDE, :func:`thermodepth.mapping.apply_method`). Both go through
the *same* random flip / scale-crop / resize, and the intrinsics follow every step.

Order of mapping and augmentation (``train.loss_image_order``, see :class:`GroupDataset`):

* ``map_then_augment`` (default): the loss images are the map stage's cache — the full processed
  group mapped once — flipped, cropped and resized like the raw frames. Cheap (no mapping per
  sample), but the histogram, the TCTR bins and the CLAHE tiles belong to the full frame.
* ``augment_then_map`` (upstream ThermalMonoDepth's order, ``train.py``: ``tf_share`` then
  ``tf_loss``): the raw group is flipped, cropped and resized first — exactly the array the
  network input is made of — and then mapped with the map stage's own function and parameters.
  The mapping then sees only what survives the crop, at the training resolution: the loss images
  differ from the cached order by up to ~145 of 255 levels at 64×80 (mean 10–13 levels on the
  synthetic data). Most of it is TCTR's: the resized group has another histogram and range, and
  a non-linear map of averaged counts is not the average of mapped counts (docs/upstream.md).

The network inputs are the same under both orders (bit for bit); with augmentation disabled
(``Augmentation.enabled=False``, validation-style) the order still applies to the resize.

Determinism: each sample is drawn with its own ``numpy.random.Generator`` seeded from
``(seed, epoch, index)`` — the sampler hands the dataset ``(epoch, index)`` keys — so the
augmentation of a sample depends neither on the order of loading nor on which DataLoader worker
loads it, and a resumed run sees exactly the batches of an uninterrupted one. The mapping is a
pure function of the augmented group, so this holds under both orders.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, get_args

import cv2
import numpy as np
import torch

from thermodepth.camera import crop_intrinsics, flip_intrinsics, scale_intrinsics
from thermodepth.data.preprocess import raw_to_input, resize_thermal
from thermodepth.data.processed import ProcessedSequence, load_sequence
from thermodepth.mapcache import MappingCache
from thermodepth.mapping import GroupMapping, Mapper
from thermodepth.params import InputNormalization, InputUnits, LossImageOrder, Params

# Distinct stream tags so the sampler's and the augmentation's generators never coincide.
_STREAM_SAMPLER = 1
_STREAM_AUGMENT = 2

LOSS_IMAGE_ORDERS: tuple[str, ...] = get_args(LossImageOrder)


@dataclass(frozen=True)
class Augmentation:
    """Geometric augmentation and output size (from :class:`~thermodepth.params.TrainParams`).

    ``flip``: random horizontal flip with probability 1/2. ``max_scale_crop``: upstream's
    ``RandomScaleCrop`` — scale up by independent factors ``s_x, s_y ∈ [1, 1 + max_scale_crop]``
    and crop back to the original size at a random offset — realised here as cropping a window of
    ``(H / s_y, W / s_x)`` pixels and resizing it once, straight to ``(height, width)`` (one
    resampling instead of two). ``enabled=False`` only resizes (validation).
    """

    height: int
    width: int
    flip: bool
    max_scale_crop: float
    enabled: bool = True


@dataclass(frozen=True)
class CropWindow:
    """The random part of one sample's augmentation."""

    flip: bool
    x0: int
    y0: int
    crop_w: int
    crop_h: int


def draw_window(rng: np.random.Generator, aug: Augmentation, height: int, width: int) -> CropWindow:
    """Draw flip and scale-crop for an image of ``(height, width)`` (same for all group frames)."""
    if not aug.enabled:
        return CropWindow(False, 0, 0, width, height)
    flip = bool(aug.flip and rng.random() < 0.5)
    scale_x, scale_y = rng.uniform(1.0, 1.0 + aug.max_scale_crop, size=2)
    crop_w = min(width, max(1, round(width / scale_x)))
    crop_h = min(height, max(1, round(height / scale_y)))
    x0 = int(rng.integers(0, width - crop_w + 1))
    y0 = int(rng.integers(0, height - crop_h + 1))
    return CropWindow(flip, x0, y0, crop_w, crop_h)


def apply_window(
    frames: np.ndarray, window: CropWindow, height: int, width: int, nearest: bool = False
) -> np.ndarray:
    """Flip, crop and resize ``frames [L, H, W]`` to ``[L, height, width]``, keeping the dtype.

    Resizing is :func:`~thermodepth.data.preprocess.resize_thermal` (the one used at inference,
    so un-augmented training inputs equal ``predict``'s); ``nearest=True`` is for GT depth
    (0 = no measurement must not be averaged into valid depth).
    """
    if frames.ndim != 3:
        raise ValueError(f"apply_window: expected [L, H, W], got shape {frames.shape}")
    if window.flip:
        frames = frames[:, :, ::-1]
    frames = frames[:, window.y0 : window.y0 + window.crop_h, window.x0 : window.x0 + window.crop_w]
    out = np.empty((frames.shape[0], height, width), dtype=frames.dtype)
    for i, frame in enumerate(frames):
        frame = np.ascontiguousarray(frame)
        if nearest:
            out[i] = cv2.resize(frame, (width, height), interpolation=cv2.INTER_NEAREST)
        else:
            out[i] = resize_thermal(frame, height, width)
    return out


def window_intrinsics(
    K: np.ndarray, window: CropWindow, src_w: int, height: int, width: int
) -> np.ndarray:
    """The intrinsics matching :func:`apply_window`: flip, crop, then resize the crop to
    ``(height, width)`` (:mod:`thermodepth.camera`); float64 ``[3, 3]``."""
    if window.flip:
        K = flip_intrinsics(K, src_w)
    K = crop_intrinsics(K, window.x0, window.y0)
    return scale_intrinsics(K, (window.crop_h, window.crop_w), (height, width))


class GroupDataset(torch.utils.data.Dataset):
    """3-frame (``sequence_length``) groups of one split, from processed data + mapping cache.

    Keys are ``(epoch, index)`` tuples (see :class:`EpochSampler`); ``index`` runs over all
    groups of the split's sequences in the cache, in sequence order.

    **Batch schema** (one sample; the default collate adds a leading batch dimension ``B``):

    ``"inputs"``  float32 ``[L, 1, h, w]`` — network inputs, ``raw_to_input(raw, model.input_mean,
                  model.input_std, model.input_normalization, model.input_units)`` of the
                  augmented raw frames,
                  time order (target in the middle); the same under both
                  ``loss_image_order`` values.
    ``"images"``  float32 ``[L, 1, h, w]`` — loss images, mapped group / 255 in [0, 1]:
                  ``map_then_augment``: augment(cache group / 255);
                  ``augment_then_map``: mapper(augment(raw)) / 255 (upstream's order).
    ``"K"``       float32 ``[3, 3]`` — intrinsics of the augmented ``h × w`` images.
    ``"depth"``   float32 ``[1, h, w]`` — GT z-depth of the target in metres, 0 = no measurement
                  (only when ``with_depth``; nearest-neighbour resized).
    ``"pose_inputs"`` float32 ``[L, 1, s·h, s·w]`` — the network inputs at the pose network's
                  size, ``s`` = ``model.pose_input_scale`` (only when ``s > 1``; the same window).
    ``"pose_K"``  float32 ``[3, 3]`` — their intrinsics (only when ``s > 1``).
    ``"sequence"``int — position of the sample's sequence in :attr:`sequences`.
    ``"group"``   int — group number inside that sequence.

    ``h, w`` = ``train.height, train.width``; ``L`` = ``mapping.sequence_length``;
    augment = :func:`apply_window` with the sample's :class:`CropWindow`.

    Args:
        loss_image_order: ``train.loss_image_order`` (module docstring). Why it matters: the
            TCTR histogram and the CLAHE tiles are computed over the pixels the mapping sees, so
            mapping the full frame and then cropping is not the same image as cropping and then
            mapping; upstream does the latter (its ``tf_loss`` runs after ``tf_share``).
        mapper: the mapping applied on the fly, normally :meth:`GroupMapping.from_params` of
            the cache's ``mapping`` params and scene. Required under ``augment_then_map`` (applied
            to the augmented raw group); under ``map_then_augment`` optional: given, it maps the
            full raw group per sample instead of reading the cache (benchmarks, tests).
    """

    def __init__(
        self,
        sequences: Sequence[ProcessedSequence],
        cache: MappingCache,
        augmentation: Augmentation,
        input_mean: float,
        input_std: float,
        input_normalization: InputNormalization,
        input_units: InputUnits,
        seed: int,
        with_depth: bool = False,
        loss_image_order: LossImageOrder = "map_then_augment",
        mapper: Mapper | None = None,
        pose_input_scale: int = 1,
    ) -> None:
        if loss_image_order not in LOSS_IMAGE_ORDERS:
            raise ValueError(
                f"unknown loss_image_order {loss_image_order!r} (known: "
                f"{', '.join(LOSS_IMAGE_ORDERS)})"
            )
        if loss_image_order == "augment_then_map" and mapper is None:
            raise ValueError("loss_image_order augment_then_map needs a mapper (GroupMapping)")
        self.sequences = list(sequences)
        self.cache = cache
        self.augmentation = augmentation
        self.input_mean = input_mean
        self.input_std = input_std
        self.input_normalization = input_normalization
        self.input_units = input_units
        self.seed = seed
        self.with_depth = with_depth
        self.loss_image_order = loss_image_order
        self.mapper = mapper
        self.pose_input_scale = pose_input_scale
        self._groups = [cache.groups(s.name) for s in self.sequences]
        self._index = [np.asarray(cache.index(s.name), dtype=np.int64) for s in self.sequences]
        self._items: list[tuple[int, int]] = []
        for si, (groups, index) in enumerate(zip(self._groups, self._index, strict=True)):
            if groups.shape[0] != index.shape[0]:
                raise ValueError(
                    f"mapping cache: {self.sequences[si].name}: {groups.shape[0]} groups but"
                    f" {index.shape[0]} index rows"
                )
            if index.size and index.max() >= len(self.sequences[si]):
                raise ValueError(
                    f"mapping cache: {self.sequences[si].name}: frame position {index.max()}"
                    f" beyond the {len(self.sequences[si])} processed frames (stale cache?)"
                )
            self._items.extend((si, g) for g in range(groups.shape[0]))

    def __getstate__(self) -> dict[str, Any]:
        # A spawned DataLoader worker gets the dataset pickled: memory-mapped groups would go as
        # their data (356 MB indoors at 256x320, per worker and epoch); the cache pickles as
        # its paths (MappingCache.__getstate__), and each process maps the groups itself.
        state = self.__dict__.copy()
        state["_groups"] = None
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._groups = [self.cache.groups(s.name) for s in self.sequences]

    @classmethod
    def from_params(
        cls,
        sequences: Sequence[ProcessedSequence],
        cache: MappingCache,
        params: Params,
        scene: str,
        augment: bool = True,
        mapper: Mapper | None = None,
    ) -> GroupDataset:
        """The training's dataset of ``sequences`` from a run's params (``train``, ``model``).

        ``augment=False`` only resizes (validation-style). ``mapper`` defaults to the map stage's
        mapping of ``scene`` under ``augment_then_map`` and to the cache under
        ``map_then_augment``; given, it maps every sample on the fly (another method, tests).
        GT depth is included in supervised mode.
        """
        tp = params.train
        if mapper is None and tp.loss_image_order == "augment_then_map":
            # each augmented group is mapped with the map stage's function and params
            mapper = GroupMapping.from_params(params.mapping, scene)
        return cls(
            sequences,
            cache,
            Augmentation(tp.height, tp.width, tp.flip, tp.max_scale_crop, enabled=augment),
            params.model.input_mean,
            params.model.input_std,
            params.model.input_normalization,
            params.model.input_units,
            seed=tp.seed,
            with_depth=tp.mode == "supervised",
            loss_image_order=tp.loss_image_order,
            mapper=mapper,
            pose_input_scale=params.model.pose_input_scale,
        )

    def __len__(self) -> int:
        return len(self._items)

    def rng(self, epoch: int, index: int) -> np.random.Generator:
        """The generator of one sample's augmentation."""
        return np.random.default_rng([self.seed, _STREAM_AUGMENT, epoch, index])

    def _full_frame_mapping(self, si: int, g: int, raw: np.ndarray) -> np.ndarray:
        """uint8 ``[L, H, W]``: the mapped full processed group (cache, or mapper on the fly)."""
        mapped = self.mapper(raw) if self.mapper is not None else np.asarray(self._groups[si][g])
        if mapped.shape != raw.shape:
            raise ValueError(
                f"mapping cache: {self.sequences[si].name} group {g}: mapped {mapped.shape} vs"
                f" raw {raw.shape} (cache written at another processed size?)"
            )
        return mapped

    def __getitem__(self, key: tuple[int, int]) -> dict[str, torch.Tensor | int]:
        epoch, index = key
        si, g = self._items[index]
        seq = self.sequences[si]
        positions = self._index[si][g]
        raw = np.stack([seq.read_thermal(int(p)) for p in positions])  # uint16 [L, H, W]
        src_h, src_w = raw.shape[1:]
        aug = self.augmentation
        window = draw_window(self.rng(epoch, index), aug, src_h, src_w)
        raw_aug, inputs = self._network_inputs(raw, window, aug.height, aug.width)
        if self.loss_image_order == "augment_then_map":
            assert self.mapper is not None  # checked in __init__
            images = self.mapper(raw_aug).astype(np.float32) / np.float32(255.0)
        else:
            mapped = self._full_frame_mapping(si, g, raw)
            images = apply_window(mapped.astype(np.float32) / 255.0, window, aug.height, aug.width)
        K = window_intrinsics(seq.K, window, src_w, aug.height, aug.width)
        sample: dict[str, torch.Tensor | int] = {
            "inputs": torch.from_numpy(inputs[:, None]),
            "images": torch.from_numpy(images[:, None]),
            "K": torch.from_numpy(K.astype(np.float32)),
            "sequence": si,
            "group": g,
        }
        if self.pose_input_scale > 1:  # the same window, read at the pose network's size
            ph, pw = self.pose_input_scale * aug.height, self.pose_input_scale * aug.width
            _, pose_inputs = self._network_inputs(raw, window, ph, pw)
            pose_K = window_intrinsics(seq.K, window, src_w, ph, pw)
            sample["pose_inputs"] = torch.from_numpy(pose_inputs[:, None])
            sample["pose_K"] = torch.from_numpy(pose_K.astype(np.float32))
        if self.with_depth:
            target = int(positions[len(positions) // 2])
            depth = apply_window(
                seq.read_depth(target)[None], window, aug.height, aug.width, nearest=True
            )
            sample["depth"] = torch.from_numpy(depth)
        return sample

    def _network_inputs(
        self, raw: np.ndarray, window: CropWindow, height: int, width: int
    ) -> tuple[np.ndarray, np.ndarray]:
        """``raw`` ``[L, H, W]`` cut to ``window`` at ``height × width`` (uint16) and its network
        inputs (float32): resize the raw counts, then normalize, the order of
        ``predict.prepare_inputs``."""
        raw_aug = apply_window(raw, window, height, width)
        inputs = raw_to_input(
            raw_aug, self.input_mean, self.input_std, self.input_normalization, self.input_units
        )
        return raw_aug, inputs


class EpochSampler(torch.utils.data.Sampler[tuple[int, int]]):
    """``samples_per_epoch`` keys ``(epoch, index)``: shuffled passes over the dataset,
    concatenated as needed, drawn from a generator seeded by ``(seed, epoch)``.

    With ``world_size > 1`` (data-parallel training) this process takes every
    ``world_size``-th key of that one order, starting at ``rank`` (DistributedSampler's strided
    split of a shared order): the ranks' shards are disjoint, and per-rank batches of
    ``batch_size / world_size`` consecutive shard keys together hold exactly the keys of the
    one-process batch of the same step. The order depends on the seed and epoch only, and the
    keys seed the augmentation, so every world size sees the same samples, augmented the same.
    """

    def __init__(
        self,
        dataset_size: int,
        samples_per_epoch: int,
        seed: int,
        epoch: int,
        rank: int = 0,
        world_size: int = 1,
    ) -> None:
        if dataset_size <= 0:
            raise ValueError("EpochSampler: the dataset is empty")
        if not 0 <= rank < world_size or samples_per_epoch % world_size:
            raise ValueError(
                f"EpochSampler: rank {rank} of {world_size} processes, {samples_per_epoch} "
                "samples per epoch (must split evenly)"
            )
        self.dataset_size = dataset_size
        self.samples_per_epoch = samples_per_epoch
        self.seed = seed
        self.epoch = epoch
        self.rank = rank
        self.world_size = world_size

    def __len__(self) -> int:
        return self.samples_per_epoch // self.world_size

    def __iter__(self) -> Iterator[tuple[int, int]]:
        rng = np.random.default_rng([self.seed, _STREAM_SAMPLER, self.epoch])
        passes = -(-self.samples_per_epoch // self.dataset_size)
        order = np.concatenate([rng.permutation(self.dataset_size) for _ in range(passes)])
        shard = order[: self.samples_per_epoch][self.rank :: self.world_size]
        return iter((self.epoch, int(i)) for i in shard)


def worker_init(worker_id: int) -> None:
    """DataLoader ``worker_init_fn``: seed numpy/python in workers from torch's per-worker seed.

    Sample augmentation does not use these (it has its own per-sample generator); this only
    keeps any other library randomness in workers reproducible.
    """
    import random

    seed = torch.initial_seed() % 2**32
    np.random.seed(seed)  # noqa: NPY002 (the legacy global stream of third-party code)
    random.seed(seed)


def make_loader(
    dataset: GroupDataset,
    batch_size: int,
    samples_per_epoch: int,
    seed: int,
    epoch: int,
    num_workers: int,
    rank: int = 0,
    world_size: int = 1,
) -> torch.utils.data.DataLoader:
    """The DataLoader of epoch ``epoch`` (``samples_per_epoch`` samples, last partial batch kept
    off), and of any later one: set ``loader.sampler.epoch`` before a pass (:func:`set_epoch`).

    ``batch_size`` is the global batch; with ``world_size`` processes this one loads its shard
    (:class:`EpochSampler`) in batches of ``batch_size / world_size``. Worker processes are
    spawned, never forked, as :func:`thermodepth.parallel.run_jobs`' are: a forked worker of a
    process that has run OpenCV's threads can deadlock on a lock held at the fork (seen in the
    test suite: a worker stuck in CLAHE's mutex after a training in the same process). They
    persist across epochs: a spawned worker takes seconds to start (it imports torch).
    """
    sampler = EpochSampler(len(dataset), samples_per_epoch, seed, epoch, rank, world_size)
    return torch.utils.data.DataLoader(
        dataset,
        batch_size=batch_size // world_size,
        sampler=sampler,
        num_workers=num_workers,
        worker_init_fn=worker_init if num_workers > 0 else None,
        multiprocessing_context="spawn" if num_workers > 0 else None,
        persistent_workers=num_workers > 0,
        drop_last=True,
    )


def set_epoch(loader: torch.utils.data.DataLoader, epoch: int) -> torch.utils.data.DataLoader:
    """Point a :func:`make_loader` loader at ``epoch`` (its keys and order); returns it."""
    sampler = loader.sampler
    if not isinstance(sampler, EpochSampler):
        raise TypeError(f"set_epoch: a make_loader loader, got a {type(sampler).__name__} sampler")
    sampler.epoch = epoch
    return loader


def processed_sequences(root: str | Path, names: Sequence[str]) -> list[ProcessedSequence]:
    """Open the named processed sequences (validated by :mod:`thermodepth.data.processed`)."""
    return [load_sequence(root, n) for n in names]
