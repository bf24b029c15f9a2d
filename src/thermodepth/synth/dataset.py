"""Write synthetic sequences in the raw ViViD layout (:mod:`thermodepth.data.layout`).

The whole dataset is written into a temporary folder beside ``out_root`` and renamed onto it at
the end (:func:`thermodepth.fileio.atomic_dir`): an interrupted run leaves the previous dataset
or none. Sequences render in parallel processes; each derives its randomness from
``(synth.seed, name)`` only, so the bytes do not depend on the number of workers or the order.
"""

from __future__ import annotations

import functools
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import yaml

from thermodepth.data import layout
from thermodepth.fileio import atomic_dir
from thermodepth.parallel import run_jobs
from thermodepth.params import SynthParams
from thermodepth.synth.render import iter_frames, plan_sequence
from thermodepth.synth.sequences import default_sequence_names, parse_sequence

WRITER = "synthesize"  # the marker atomic_dir leaves in the raw root (thermodepth.fileio)


@dataclass(frozen=True)
class SequenceReport:
    """What writing one sequence produced (for the stage log)."""

    name: str
    frames: int
    seconds: float
    scene: dict[str, int]


def write_calibration(root: Path, K: np.ndarray) -> None:
    """``calibration/calib_ther_to_rgb.yaml`` with ``K_Thermal`` (3×3 list of lists)."""
    path = root / layout.RAW_CALIB
    path.parent.mkdir(parents=True, exist_ok=True)
    doc = {layout.RAW_CALIB_KEY: [[float(x) for x in row] for row in np.asarray(K)]}
    path.write_text(
        "# Synthetic thermal camera intrinsics at the rendered resolution (thermodepth.synth)\n"
        + yaml.safe_dump(doc, default_flow_style=None, sort_keys=False)
    )


def write_sequence(root: Path, name: str, params: SynthParams) -> SequenceReport:
    """Render sequence ``name`` and write it under ``root/<name>`` (raw ViViD layout)."""
    start = time.perf_counter()
    plan = plan_sequence(name, params)
    seq = root / name
    thermal, depth = seq / layout.RAW_THERMAL_DIR, seq / layout.RAW_DEPTH_DIR
    thermal.mkdir(parents=True)
    depth.mkdir(parents=True)
    for i, (raw, d, _) in enumerate(iter_frames(plan)):
        stem = layout.frame_name(i + 1)
        if not cv2.imwrite(str(thermal / f"{stem}.png"), raw):
            raise OSError(f"{thermal / stem}.png: could not write the PNG")
        np.save(depth / f"{stem}.npy", d)
    np.savetxt(seq / layout.RAW_POSES, plan.poses.reshape(-1, 12), fmt="%.9f")
    np.savetxt(seq / layout.RAW_VELOCITY, plan.speeds, fmt="%.6f")
    return SequenceReport(name, plan.times.size, time.perf_counter() - start, plan.scene.summary())


def write_dataset(
    out_root: str | Path, params: SynthParams, names: list[str] | None = None
) -> list[SequenceReport]:
    """Render the synthetic dataset into ``out_root`` in the raw ViViD layout, atomically.

    Args:
        out_root: the raw root (replaced whole on success).
        params: the ``synth`` section.
        names: sequences to write (default: :func:`default_sequence_names`).

    Returns:
        One :class:`SequenceReport` per sequence, in ``names`` order.

    Raises:
        ValueError: an unknown sequence name (checked before anything is rendered).
    """
    names = default_sequence_names(params.num_val_sequences) if names is None else list(names)
    for name in names:
        parse_sequence(name)  # fail on a bad name before any rendering
    if len(set(names)) != len(names):
        raise ValueError("write_dataset: duplicate sequence names")
    h, w = params.height, params.width
    with atomic_dir(out_root, WRITER) as tmp:
        write_calibration(tmp, plan_sequence(names[0], params, 1).K if names else np.eye(3))
        reports = run_jobs(
            functools.partial(write_sequence, tmp, params=params),
            names,
            params.workers,
            desc=f"synthesize {h}x{w}",
        )
    return reports
