"""Shared test fixtures: tiny datasets in the raw ViViD and the processed layouts.

Import the builders directly (``from conftest import make_raw_vivid``) or use the fixtures.
Everything is deterministic and small (default 6 frames of 24×32 per sequence).
"""

from __future__ import annotations

import dataclasses
import os
import shutil
import sys
from collections.abc import Callable, Generator, Iterator, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np
import pytest

from thermodepth.cpu_kernels import PORTABLE_ENV
from thermodepth.data import layout
from thermodepth.params import Params, load_params

# The test processes compute with the default kernels of training (train.cpu_kernels:
# portable), fixed before any test computes: in-process training then writes the bytes the stage
# scripts write, and applying the default in-process is allowed.
os.environ.update(PORTABLE_ENV)

if TYPE_CHECKING:
    from thermodepth.training.loop import TrainPaths

# A minimal complete dataset: per scene type one training, one test, one validation-only sequence.
SMALL_SEQUENCES: tuple[str, ...] = (
    "indoor_robust_global",
    "indoor_robust_dark",
    "indoor_val1",
    "outdoor_robust_day1",
    "outdoor_robust_night1",
    "outdoor_val1",
)

# Test files with a failed or erroring test (set by pytest_runtest_makereport).
_FAILED_FILES = pytest.StashKey[set[str]]()


@pytest.hookimpl(wrapper=True)
def pytest_runtest_makereport(
    item: pytest.Item,
) -> Generator[None, pytest.TestReport, pytest.TestReport]:
    report = yield
    if report.failed:
        item.config.stash.setdefault(_FAILED_FILES, set()).add(str(item.path))
    return report


# The longest test files, longest first (seconds measured on a 2-core AVX2 machine, one process:
# 698, 207, 142 of the suite's 1575). `make test` runs the files on two pytest-xdist workers
# (`--dist loadfile --no-loadscope-reorder`: one file, one worker, in collection order), so these
# start first and the other worker runs the rest beside them, instead of test_pipeline_e2e.py
# starting halfway and running alone at the end.
LONGEST_FILES_FIRST: tuple[str, ...] = (
    "test_pipeline_e2e.py",
    "test_distributed.py",
    "test_training.py",
)


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Move the tests of :data:`LONGEST_FILES_FIRST` to the front, in that order; every file's
    own test order is kept."""

    def rank(item: pytest.Item) -> int:
        name = item.path.name
        return (
            LONGEST_FILES_FIRST.index(name)
            if name in LONGEST_FILES_FIRST
            else len(LONGEST_FILES_FIRST)
        )

    items.sort(key=rank)  # stable


@pytest.fixture(scope="module", autouse=True)
def _free_module_tmp(
    request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[None]:
    """Remove the folders a test file made with ``tmp_path_factory`` once the file has passed.

    Its module fixtures hold trained checkpoints and whole projects (several GB over the suite);
    pytest alone keeps them to the session's end. A file with a failure keeps them all.
    """
    base = tmp_path_factory.getbasetemp()
    before = set(base.iterdir())
    yield
    if str(request.path) in request.config.stash.get(_FAILED_FILES, set()):
        return
    for folder in set(base.iterdir()) - before:
        shutil.rmtree(folder, ignore_errors=True)


def default_K(h: int, w: int) -> np.ndarray:
    """Intrinsics used by the fixtures: focal = width, principal point at the image centre."""
    return np.array([[float(w), 0.0, (w - 1) / 2], [0.0, float(w), (h - 1) / 2], [0.0, 0.0, 1.0]])


def fixture_poses(n: int, seed: int = 0) -> np.ndarray:
    """``[n, 3, 4]`` camera-to-world poses: a slow yaw and forward motion (0.1 m per frame)."""
    rng = np.random.default_rng(seed)
    yaw0 = rng.uniform(-1.0, 1.0)
    poses = np.zeros((n, 3, 4))
    for i in range(n):
        a = yaw0 + 0.02 * i
        c, s = np.cos(a), np.sin(a)
        poses[i, :, :3] = [[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]]
        poses[i, :, 3] = [0.01 * i, 0.0, 0.1 * i]
    return poses


def fixture_thermal(h: int, w: int, rng: np.random.Generator) -> np.ndarray:
    """uint16 ``[h, w]`` raw-looking counts: a smooth gradient plus noise around 8000 (14-bit)."""
    yy, xx = np.mgrid[0:h, 0:w]
    base = 8000 + 400 * np.sin(xx / 3.0) + 30 * yy + rng.normal(0, 20, (h, w))
    return np.clip(np.rint(base), 0, layout.RAW_MAX - 1).astype(np.uint16)


def fixture_depth(h: int, w: int, rng: np.random.Generator) -> np.ndarray:
    """float32 ``[h, w]`` depth in [1, 10] m with ~15% invalid (0) pixels."""
    depth = rng.uniform(1.0, 10.0, (h, w)).astype(np.float32)
    depth[rng.random((h, w)) < 0.15] = 0.0
    return depth


def write_calibration(root: Path, K: np.ndarray) -> Path:
    """ViViD-style ``calib_ther_to_rgb.yaml``: ``K_Thermal: k11 k12 ... k33`` (pykitti form)."""
    path = root / layout.RAW_CALIB
    path.parent.mkdir(parents=True, exist_ok=True)
    values = " ".join(f"{v:.9e}" for v in np.asarray(K, dtype=np.float64).reshape(-1))
    path.write_text(f"{layout.RAW_CALIB_KEY}: {values}\nR: 1 0 0 0 1 0 0 0 1\nT: 0 0 0\n")
    return path


def make_raw_vivid(
    root: str | Path,
    sequences: Sequence[str] = SMALL_SEQUENCES,
    n_frames: int = 6,
    h: int = 24,
    w: int = 32,
    speeds: Sequence[float] | Mapping[str, Sequence[float]] | None = None,
    K: np.ndarray | None = None,
    seed: int = 0,
) -> Path:
    """Write a tiny dataset in the raw ViViD layout under ``root``; returns ``root``.

    Args:
        sequences: sequence names (ViViD names, ``<scene>_val<k>``, or anything else).
        n_frames: frames per sequence (stems ``000001`` ... ``n_frames``).
        h, w: raw thermal size.
        speeds: per-frame speeds (one list for all sequences, or per sequence name); default 0.2
            for every frame, so that every frame passes the default ``min_speed`` 0.15.
        K: 3×3 raw intrinsics (default :func:`default_K`).
    """
    root = Path(root)
    write_calibration(root, default_K(h, w) if K is None else K)
    for k, name in enumerate(sequences):
        rng = np.random.default_rng(seed * 1000 + k)
        seq = root / name
        (seq / layout.RAW_THERMAL_DIR).mkdir(parents=True)
        (seq / layout.RAW_DEPTH_DIR).mkdir(parents=True)
        for i in range(1, n_frames + 1):
            stem = layout.frame_name(i)
            cv2.imwrite(
                str(seq / layout.RAW_THERMAL_DIR / f"{stem}.png"), fixture_thermal(h, w, rng)
            )
            np.save(seq / layout.RAW_DEPTH_DIR / f"{stem}.npy", fixture_depth(h, w, rng))
        np.savetxt(seq / layout.RAW_POSES, fixture_poses(n_frames, seed + k).reshape(-1, 12))
        if speeds is None:
            v = [0.2] * n_frames
        elif isinstance(speeds, Mapping):
            v = list(speeds.get(name, [0.2] * n_frames))
        else:
            v = list(speeds)
        np.savetxt(seq / layout.RAW_VELOCITY, np.asarray(v, dtype=np.float64))
    return root


def make_processed_vivid(
    root: str | Path,
    sequences: Sequence[str] = SMALL_SEQUENCES,
    n_frames: int = 6,
    h: int = 24,
    w: int = 32,
    out_hw: tuple[int, int] | None = None,
    protocol: str = "default",
) -> Path:
    """A tiny processed root made the real way: :func:`make_raw_vivid` + the extract stage.

    Writes ``<root>/raw`` and ``<root>/processed``; returns the processed root. Every frame is
    kept (speed 0.2 > 0.15); ``out_hw`` defaults to the raw size.
    """
    from thermodepth.data.extract import extract
    from thermodepth.params import ExtractParams

    root = Path(root)
    raw_root = make_raw_vivid(root / "raw", sequences=sequences, n_frames=n_frames, h=h, w=w)
    oh, ow = out_hw or (h, w)
    params = ExtractParams(
        raw_root=str(raw_root),
        format="vivid",
        height=oh,
        width=ow,
        min_speed=0.15,
        protocol=protocol,  # type: ignore[arg-type]
        well_lit_frames=None,
        workers=1,
    )
    extract(raw_root, root / "processed", params)
    return root / "processed"


@pytest.fixture
def raw_vivid(tmp_path: Path) -> Callable[..., Path]:
    """Factory: ``raw_vivid(**kw)`` → :func:`make_raw_vivid` under a fresh ``tmp_path`` folder."""
    counter = iter(range(1_000_000))

    def build(**kwargs: object) -> Path:
        return make_raw_vivid(tmp_path / f"raw{next(counter)}", **kwargs)  # type: ignore[arg-type]

    return build


@pytest.fixture
def processed_vivid(tmp_path: Path) -> Callable[..., Path]:
    """Factory: ``processed_vivid(**kw)`` → :func:`make_processed_vivid` under ``tmp_path``."""
    counter = iter(range(1_000_000))

    def build(**kwargs: object) -> Path:
        return make_processed_vivid(tmp_path / f"vivid{next(counter)}", **kwargs)  # type: ignore[arg-type]

    return build


def tiny_train_params(batch_size: int, epoch_size: int, num_val_images: int) -> Params:
    """The project's params.yaml with a training run small enough for a test: 48×64, 3 epochs,
    interval-1 groups (fixture sequences are short), CPU, in-process loading."""
    base = load_params(Path(__file__).resolve().parents[1] / "params.yaml")
    return dataclasses.replace(
        base,
        mapping=dataclasses.replace(base.mapping, interval=1, workers=1),
        train=dataclasses.replace(
            base.train,
            height=48,
            width=64,
            batch_size=batch_size,
            epochs=3,
            epoch_size=epoch_size,
            device="cpu",
            num_workers=0,
            num_val_images=num_val_images,
        ),
    )


def train_paths(data: tuple[Path, Path], out: Path) -> TrainPaths:
    """The train stage's outputs under ``out``; ``data``: (processed root, mapping cache)."""
    from thermodepth.training.loop import TrainPaths

    return TrainPaths(data[0], data[1], out / "checkpoints", out / "train.json", out / "train.png")


def train_stage_call(
    data: tuple[Path, Path], out: Path, params: Params, scene: str
) -> tuple[TrainPaths, list[str], dict[str, str]]:
    """The train stage's command on ``data`` with ``params`` (written to ``out/params.yaml``)
    and its outputs under ``out``, and an environment without tracking, one thread, this
    checkout's ``src`` first."""
    import yaml

    from thermodepth import config

    out.mkdir(parents=True, exist_ok=True)
    params_file = out / "params.yaml"
    params_file.write_text(yaml.safe_dump(config.to_dict(params)))
    paths = train_paths(data, out)
    cmd = train_stage_command(
        paths.processed_root, paths.cache_dir, paths.checkpoint_dir, paths.metrics_path,
        paths.figure_path, scene, params_file,
    )  # fmt: skip
    env = {
        **os.environ,
        "THERMODEPTH_TRACKING": "off",
        "OMP_NUM_THREADS": "1",
        "PYTHONPATH": str(Path(__file__).resolve().parents[1] / "src"),
    }
    return paths, cmd, env


def train_stage_command(
    processed_root: Path,
    cache_dir: Path,
    checkpoint_dir: Path,
    metrics: Path,
    figure: Path,
    scene: str,
    params_file: Path,
) -> list[str]:
    """``pipeline/train.py`` with the arguments of the train stage's cmd (dvc.yaml), run by
    this interpreter."""
    script = Path(__file__).resolve().parents[1] / "pipeline" / "train.py"
    return [
        sys.executable, str(script), str(processed_root), str(cache_dir), str(checkpoint_dir),
        "--scene", scene, "--metrics", str(metrics), "--figure", str(figure),
        "--params", str(params_file),
    ]  # fmt: skip
