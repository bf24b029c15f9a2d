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

import yaml

from thermodepth.config import ParamsError, from_mapping

SceneType = Literal["indoor", "outdoor"]
SCENE_TYPES: tuple[str, ...] = ("indoor", "outdoor")


def _positive(**values: float) -> None:
    for name, value in values.items():
        if value <= 0:
            raise ValueError(f"{name} must be > 0, got {value}")


@dataclass(frozen=True)
class SynthParams:
    """Synthetic raw-thermal source (stage ``synthesize``, module ``thermodepth.synth``)."""

    seed: int
    height: int
    width: int
    frames_per_sequence: int
    num_val_sequences: int
    workers: int

    def __post_init__(self) -> None:
        _positive(height=self.height, width=self.width, frames_per_sequence=self.frames_per_sequence)


@dataclass(frozen=True)
class ExtractParams:
    """Raw ViViD layout → processed layout (stage ``extract``, module ``thermodepth.data``)."""

    raw_root: str
    height: int
    width: int
    min_speed: float
    protocol: Literal["default", "paper"]
    well_lit_frames: str | None
    workers: int

    def __post_init__(self) -> None:
        _positive(height=self.height, width=self.width)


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
        _positive(n_bins=self.n_bins, tile_grid=self.tile_grid, interval=self.interval)


@dataclass(frozen=True)
class ModelParams:
    """Shared-encoder depth and pose networks (module ``thermodepth.models``)."""

    encoder: Literal["resnet18", "resnet50"]
    pretrained_weights: str | None
    input_mean: float
    input_std: float


@dataclass(frozen=True)
class LossParams:
    """Self-supervised losses, Eq. (3)–(9) (module ``thermodepth.losses``)."""

    ssim_weight: float
    lambda_gc: float
    lambda_sm: float
    with_ssim: bool
    with_mask: bool
    with_auto_mask: bool
    num_scales: int
    padding_mode: Literal["zeros", "border"]
    min_valid_fraction: float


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
    num_workers: int
    num_val_images: int

    def __post_init__(self) -> None:
        _positive(height=self.height, width=self.width, batch_size=self.batch_size,
                  epochs=self.epochs, epoch_size=self.epoch_size, lr=self.lr)


@dataclass(frozen=True)
class EvalParams:
    """Depth and pose evaluation (stages ``eval_depth``, ``eval_pose``; ``thermodepth.metrics``)."""

    min_depth: float
    max_depth: dict[str, float]
    checkpoint: Literal["best_depth", "best_pose", "last"]
    pose_snippet: int
    num_figure_frames: int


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
    try:
        data: Any = yaml.safe_load(path.read_text())
    except FileNotFoundError:
        raise ParamsError(f"{path}: file not found") from None
    except yaml.YAMLError as err:
        raise ParamsError(f"{path}: not valid YAML ({err})") from None
    return from_mapping(Params, data, source=str(path), prefix="")


def params_from_dict(data: Any, source: str = "checkpoint") -> Params:
    """Rebuild :class:`Params` from ``config.to_dict`` output (e.g. stored in a checkpoint)."""
    return from_mapping(Params, data, source=source, prefix="")
