"""Typed schema of ``params.yaml``: one frozen dataclass per section (one section per stage).

Every key is required (no constructor defaults that could contradict the file); unknown keys are
errors. ``params.yaml`` documents each key; keep the two in step. The resolved :class:`Params` is
what stages use, what MLflow logs (``config.flatten(config.to_dict(p))``) and what checkpoints
store (``config.to_dict(p)``).

Each section is owned by the module of the same concept; validation of value ranges lives in
``__post_init__`` and raises ``ValueError`` (reported as ``params.yaml: <section>: <problem>``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from thermodepth.config import from_mapping, load_yaml_file

SceneType = Literal["indoor", "outdoor"]
SCENE_TYPES: tuple[str, ...] = ("indoor", "outdoor")
# train.loss_image_order (thermodepth.training.dataset): whether the loss images are mapped before
# or after the shared flip / scale-crop / resize.
CpuKernels = Literal["portable", "native"]
LossImageOrder = Literal["map_then_augment", "augment_then_map"]
# synth.sensor (thermodepth.synth.radiometry.RESPONSES): the synthetic camera's response.
SensorResponseName = Literal["flir14", "lepton14", "tlinear16"]
# model.input_units (thermodepth.data.units): what the raw uint16 values of the training data
# are — 14-bit counts (ViViD's FLIR, the default), 16-bit counts, radiometric TLinear 0.01 K.
InputUnits = Literal["counts14", "counts16", "centikelvin"]


# Seeds go to numpy/torch/python generators; numpy's legacy seeding takes [0, 2^32).
MAX_SEED = 2**32 - 1
# The smallest training frame the network runs at: the encoder's stride-32 map must be at least
# 2 px wide for the decoder's reflection padding, so 33 px, rounded up to a multiple of 8.
MIN_NETWORK_SIZE = 40
# CLAHE tiles (mapping.tile_grid per side) must hold pixels; OpenCV pads the image up to the
# grid, so a grid of 1000 on 256x320 takes minutes. Upstream and paper: 8.
MAX_TILE_GRID = 64
# TCTR histogram bins: more bins than 16-bit raw levels add time and nothing else.
MAX_N_BINS = 2**16
# extract.raw_root goes into a shell command (dvc.yaml cmd, single-quoted there): characters
# that would end the quoting or the line are refused.
_SHELL_UNSAFE = ("'", "\n", "\r", "\x00")


def _seed(name: str, value: int) -> None:
    if not 0 <= value <= MAX_SEED:
        raise ValueError(f"{name} must be in [0, 2^32 - 1], got {value}")


def _positive(**values: float) -> None:
    for name, value in values.items():
        if value <= 0:
            raise ValueError(f"{name} must be > 0, got {value}")


def _scene_table(key: str, table: dict[str, Any], positive: bool = True) -> None:
    """A per-scene-type table (``{indoor: .., outdoor: ..}``) has exactly the known scene types."""
    unknown = sorted(set(table) - set(SCENE_TYPES))
    if unknown:
        raise ValueError(
            f"{key}: unknown scene type {unknown[0]!r} (known: {', '.join(SCENE_TYPES)})"
        )
    missing = [s for s in SCENE_TYPES if s not in table]
    if missing:
        raise ValueError(f"{key}: missing scene type {missing[0]!r}")
    if positive:
        _positive(**{f"{key}.{k}": v for k, v in table.items()})


@dataclass(frozen=True)
class SynthParams:
    """Synthetic raw-thermal source (stage ``synthesize``, module ``thermodepth.synth``)."""

    seed: int
    # shared_space: one indoor space and one street per dataset (ViViD's protocol: every
    # sequence, validation and test included, moves through them); unseen_rooms: one random
    # room or street per sequence (the former default; a harder generalization test).
    layout: Literal["shared_space", "unseen_rooms"]
    # The shared street (shared_space only): straight (one straight street; every result before
    # session 17) | crossing (a crossroads every drive turns at, as real routes do).
    street: Literal["straight", "crossing"]
    height: int
    width: int
    frames_per_sequence: dict[str, int]
    fps: float
    num_val_sequences: int
    netd: float
    blur_sigma: float
    # The camera response (temperature -> raw values, bit depth): flir14 (default, ViViD-like
    # 14-bit counts) | lepton14 (another gain/offset) | tlinear16 (16-bit centi-kelvin).
    sensor: SensorResponseName
    depth_range: dict[str, float]
    workers: int

    def __post_init__(self) -> None:
        # Checked here, before any rendering: a bad value fails in one line naming the key.
        _seed("seed", self.seed)
        if self.height < 16 or self.width < 16:
            raise ValueError(f"height and width must be >= 16 px, got {self.height}x{self.width}")
        if self.street == "crossing" and self.layout != "shared_space":
            raise ValueError(
                "street: crossing needs layout: shared_space (unseen_rooms builds a straight "
                "street around each drive)"
            )
        _scene_table("frames_per_sequence", self.frames_per_sequence)
        _scene_table("depth_range", self.depth_range)
        _positive(fps=self.fps, workers=self.workers)
        if self.num_val_sequences < 0:
            raise ValueError(f"num_val_sequences must be >= 0, got {self.num_val_sequences}")
        if self.netd < 0 or self.blur_sigma < 0:
            raise ValueError(
                f"netd and blur_sigma must be >= 0, got netd={self.netd}, "
                f"blur_sigma={self.blur_sigma}"
            )


@dataclass(frozen=True)
class ExtractParams:
    """Raw ViViD layout → processed layout (stage ``extract``, module ``thermodepth.data``)."""

    raw_root: str
    # Layout of raw_root (thermodepth.data.sources, docs/datasets.md): vivid = raw ViViD or an
    # already-processed root (upstream's only input), vividpp / ms2 = those datasets' published
    # layouts, folder = any camera's 16-bit PNG folders without GT (self-supervised only).
    format: Literal["vivid", "vividpp", "ms2", "folder"]
    height: int
    width: int
    min_speed: float
    protocol: Literal["default", "paper"]
    well_lit_frames: str | None
    workers: int

    def __post_init__(self) -> None:
        _positive(height=self.height, width=self.width, workers=self.workers)
        if self.min_speed < 0:
            raise ValueError(f"min_speed must be >= 0, got {self.min_speed}")
        if not self.raw_root:
            raise ValueError("raw_root must name a directory")
        bad = [c for c in _SHELL_UNSAFE if c in self.raw_root]
        if bad:
            raise ValueError(
                f"raw_root must not contain {bad[0]!r} (it is quoted into dvc.yaml's shell command)"
            )


@dataclass(frozen=True)
class MappingParams:
    """Group-wise thermal mapping and its cache (stage ``map``, module ``thermodepth.mapping``)."""

    method: Literal["tctr_lde", "tctr", "raw", "local_window", "per_frame"]
    n_bins: int
    clip_limit: dict[str, float]
    tile_grid: int
    sequence_length: int
    interval: int
    workers: int

    def __post_init__(self) -> None:
        _positive(
            n_bins=self.n_bins,
            tile_grid=self.tile_grid,
            interval=self.interval,
            workers=self.workers,
        )
        if self.tile_grid > MAX_TILE_GRID:
            raise ValueError(f"tile_grid must be <= {MAX_TILE_GRID}, got {self.tile_grid}")
        if self.n_bins > MAX_N_BINS:
            raise ValueError(f"n_bins must be <= {MAX_N_BINS} (16-bit levels), got {self.n_bins}")
        # Groups are t + interval·j, j in [-m, m]: an odd length with the target in the middle.
        if self.sequence_length < 3 or self.sequence_length % 2 == 0:
            raise ValueError(f"sequence_length must be odd and >= 3, got {self.sequence_length}")
        _scene_table("clip_limit", self.clip_limit)

    def clip_for(self, scene: str) -> float:
        """CLAHE clip limit ε of a scene type (paper: indoor 3, outdoor 2)."""
        if scene not in self.clip_limit:
            raise ValueError(f"unknown scene type {scene!r} (known: {', '.join(SCENE_TYPES)})")
        return self.clip_limit[scene]


# Network input from raw counts: fixed (raw/2^14 - mean)/std, paper + official | robust per frame.
InputNormalization = Literal["fixed", "robust"]
# Frame order the pose network sees: both orders, 2 calls per pair (official) | earlier frame first.
PoseInputs = Literal["both_orders", "time_ordered"]
# What the pose vector is composed with: nothing (official) | a rotation by direct image alignment
# (after the network's pose | instead of its rotation | instead of its rotation, the network seeing
# the reference derotated onto the target).
PosePrior = Literal["none", "rotation_alignment", "rotation_from_alignment", "derotated_pair"]


@dataclass(frozen=True)
class ModelParams:
    """Depth and pose networks (module ``thermodepth.models``)."""

    encoder: Literal["resnet18", "resnet50"]
    pretrained_weights: str | None
    # What the training data's raw values are (thermodepth.data.units): the full scale of the
    # fixed normalization (2^14 for counts14, 2^16 otherwise) and what infer checks input against.
    input_units: InputUnits
    input_normalization: InputNormalization
    input_mean: float
    input_std: float
    pose_net: Literal["squeeze_each", "concat_squeeze", "separate_encoder"]
    pose_scale: float
    pose_inputs: PoseInputs
    pose_prior: PosePrior
    encoder_bn_updates: Literal["once", "upstream"]
    # The pose network's input resolution, in multiples of train.height × width (1: the depth
    # network's; >1 needs pose_net separate_encoder: the frames are read at the finer size).
    pose_input_scale: int
    # Pyramid levels of the rotation alignment (any pose_prior but none; rotation_alignment's
    # ALIGN_LEVELS doc): a count, or auto (as deep as the frame allows; measured better at 256×320).
    alignment_levels: int | Literal["auto"]

    def __post_init__(self) -> None:
        _positive(input_std=self.input_std, pose_scale=self.pose_scale)
        levels = self.alignment_levels
        if levels != "auto" and (
            isinstance(levels, bool) or not isinstance(levels, int) or levels < 1
        ):
            raise ValueError(
                "model.alignment_levels must be an integer >= 1 or auto, "
                f"got {self.alignment_levels}"
            )
        if self.pose_input_scale not in (1, 2, 4):
            raise ValueError(
                f"model.pose_input_scale must be 1, 2 or 4, got {self.pose_input_scale}"
            )


# Loss-side switches between the paper/our choice and the official code (docs/upstream.md).
ImageNormalization = Literal["unit", "upstream"]  # loss image: mapped/255 | Normalize(.45, .225)
OutOfView = Literal["blend", "zero"]  # warp samples of invalid points (geometry module doc)
SmoothnessTarget = Literal["target_disparity", "all_depth"]  # Eq. (5) | official code
StaticMaskSsim = Literal["as_pe", "always"]  # M_sp's unwarped error: as L_pe | always SSIM


@dataclass(frozen=True)
class LossParams:
    """Self-supervised losses, Eq. (3)–(9) (module ``thermodepth.losses``).

    ``image_normalization``, ``out_of_view``, ``smoothness``, ``static_mask_ssim`` and
    ``mean_over`` select between the paper's (our) version of a term and the official
    ThermalMonoDepth code's.
    """

    ssim_weight: float
    lambda_gc: float
    lambda_sm: float
    with_ssim: bool
    with_mask: bool
    with_auto_mask: bool
    num_scales: int
    padding_mode: Literal["zeros", "border"]
    mean_over: Literal["valid_points", "masked_points"]
    image_normalization: ImageNormalization
    out_of_view: OutOfView
    smoothness: SmoothnessTarget
    static_mask_ssim: StaticMaskSsim
    min_valid_fraction: float
    silog_lambda: float

    def __post_init__(self) -> None:
        if not 0.0 <= self.ssim_weight <= 1.0:
            raise ValueError(f"ssim_weight must be in [0, 1], got {self.ssim_weight}")
        if self.lambda_gc < 0 or self.lambda_sm < 0:
            raise ValueError(
                f"lambda_gc, lambda_sm must be >= 0, got {self.lambda_gc}, {self.lambda_sm}"
            )
        if not 1 <= self.num_scales <= 4:
            raise ValueError(f"num_scales must be in 1..4 (decoder scales), got {self.num_scales}")
        if not 0.0 <= self.min_valid_fraction < 1.0:
            raise ValueError(f"min_valid_fraction must be in [0, 1), got {self.min_valid_fraction}")
        if not 0.0 <= self.silog_lambda <= 1.0:
            raise ValueError(f"silog_lambda must be in [0, 1], got {self.silog_lambda}")
        if self.out_of_view == "zero" and self.padding_mode != "zeros":
            # upstream zeroes out-of-view samples only with zeros padding; border would be moot
            raise ValueError("out_of_view: zero needs padding_mode: zeros")


@dataclass(frozen=True)
class DistributedParams:
    """Data-parallel training (``train.distributed``; :mod:`thermodepth.training.distributed`).

    ``world_size`` processes (torchrun's ``nnodes × nproc-per-node``) share each global batch of
    ``train.batch_size`` samples, ``batch_size / world_size`` each; DistributedDataParallel
    averages their gradients. ``world_size`` and ``batch_norm`` change the weights (DVC params);
    ``backend`` is transport only (the same sums), so it is neither a DVC nor a resume key.
    Upstream trains in one process (``world_size: 1``).
    """

    world_size: int
    # sync: torch.nn.SyncBatchNorm, statistics over the global batch (the single-process math;
    # CUDA only in PyTorch); local: each process normalizes with its own shard's statistics
    # (runs anywhere, results depend on world_size; the checkpoint keeps rank 0's running stats).
    batch_norm: Literal["sync", "local"]
    backend: Literal["auto", "gloo", "nccl"]

    def __post_init__(self) -> None:
        _positive(world_size=self.world_size)


@dataclass(frozen=True)
class TrainParams:
    """Training loop (stage ``train``, module ``thermodepth.training``)."""

    mode: Literal["self_supervised", "supervised"]
    seed: int
    device: Literal["auto", "cpu", "cuda"]
    height: int
    width: int
    batch_size: int
    epochs: int
    epoch_size: int
    lr: float
    betas: tuple[float, float]
    weight_decay: float
    flip: bool
    max_scale_crop: float
    loss_image_order: LossImageOrder
    num_workers: int
    num_val_images: int
    pose_lr_scale: float
    # Intra-op threads of the training process (torch.set_num_threads). Part of what determines
    # the result: float reductions split over threads sum in another order, so one fixed count
    # gives the same weights on any machine (upstream: PyTorch's default, one per core).
    threads: int
    # CPU vector kernels (thermodepth.cpu_kernels): "portable" pins ATen, oneDNN and MKL to
    # kernels every x86 CPU with AVX2 runs alike; "native" lets them pick per CPU (upstream).
    cpu_kernels: CpuKernels
    # Set-aside runs kept in checkpoints/<scene>.previous/ (each a full last/best_* set, ~325 MB
    # at the paper's size); the oldest beyond this are deleted when a new run sets one aside.
    keep_previous: int
    distributed: DistributedParams

    def __post_init__(self) -> None:
        _positive(
            threads=self.threads,
            height=self.height,
            width=self.width,
            batch_size=self.batch_size,
            epochs=self.epochs,
            lr=self.lr,
            pose_lr_scale=self.pose_lr_scale,
        )
        if self.epoch_size < 0:  # 0 = one pass over the training groups (upstream's default)
            raise ValueError(f"epoch_size must be >= 0, got {self.epoch_size}")
        # The encoder needs sizes divisible by 8 (models.SIZE_MULTIPLE; checked there too).
        if self.height % 8 or self.width % 8:
            raise ValueError(
                f"height and width must be multiples of 8, got {self.height}x{self.width}"
            )
        if min(self.height, self.width) < MIN_NETWORK_SIZE:
            raise ValueError(
                f"height and width must be >= {MIN_NETWORK_SIZE} (the smallest frame the "
                f"network runs at), got {self.height}x{self.width}"
            )
        _seed("seed", self.seed)
        if not all(0.0 <= b < 1.0 for b in self.betas):
            raise ValueError(f"betas must be in [0, 1), got {list(self.betas)}")
        if self.weight_decay < 0 or self.max_scale_crop < 0:
            raise ValueError(
                f"weight_decay and max_scale_crop must be >= 0, got {self.weight_decay}, "
                f"{self.max_scale_crop}"
            )
        if self.keep_previous < 0:
            raise ValueError(f"keep_previous must be >= 0, got {self.keep_previous}")
        world = self.distributed.world_size
        if world > self.batch_size or self.batch_size % world:
            # the global batch is split evenly: every process needs the same number of samples
            raise ValueError(
                f"train.distributed.world_size {world} must divide train.batch_size "
                f"{self.batch_size} (each process takes batch_size / world_size samples per step)"
            )
        if self.num_workers < 0 or self.num_val_images < 0:
            raise ValueError(
                f"num_workers and num_val_images must be >= 0, got {self.num_workers}, "
                f"{self.num_val_images}"
            )


@dataclass(frozen=True)
class EvalParams:
    """Depth and pose evaluation (stages ``eval_depth``, ``eval_pose``; ``thermodepth.metrics``)."""

    min_depth: float
    max_depth: dict[str, float]
    checkpoint: Literal["best_depth", "best_pose", "last"]
    pose_checkpoint: Literal["best_depth", "best_pose", "last"]
    pose_snippet: int
    num_figure_frames: int
    batch_size: int
    device: Literal["auto", "cpu", "cuda"]

    def __post_init__(self) -> None:
        _positive(batch_size=self.batch_size)
        if self.min_depth < 0:
            raise ValueError(f"min_depth must be >= 0, got {self.min_depth}")
        _scene_table("max_depth", self.max_depth, positive=False)  # bound by min_depth below
        for scene, cap in self.max_depth.items():
            if cap <= self.min_depth:
                raise ValueError(
                    f"max_depth.{scene} ({cap}) must be > min_depth ({self.min_depth})"
                )
        if self.pose_snippet < 2:
            raise ValueError(f"pose_snippet must be >= 2, got {self.pose_snippet}")
        if self.num_figure_frames < 1:
            raise ValueError(f"num_figure_frames must be >= 1, got {self.num_figure_frames}")


@dataclass(frozen=True)
class Params:
    """The whole ``params.yaml``."""

    synth: SynthParams
    extract: ExtractParams
    mapping: MappingParams
    model: ModelParams
    loss: LossParams
    train: TrainParams
    eval: EvalParams


def load_params(path: str | Path = "params.yaml") -> Params:
    """Read and validate ``params.yaml``; any schema problem is one ``ParamsError`` line."""
    path = Path(path)
    data: Any = load_yaml_file(path, "params file")
    return from_mapping(Params, data, source=str(path), prefix="")


def params_from_dict(data: Any, source: str = "checkpoint") -> Params:
    """Rebuild :class:`Params` from ``config.to_dict`` output (e.g. stored in a checkpoint)."""
    return from_mapping(Params, data, source=source, prefix="")
