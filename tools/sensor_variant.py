"""The test sequences of a processed synthetic dataset, re-rendered with another camera response.

``python tools/sensor_variant.py PROCESSED_ROOT OUT_ROOT --sensor lepton14|tlinear16|flir14``

Writes ``OUT_ROOT``: a processed-layout root in which the thermal frames of the test sequences
(``test_<group>.txt`` of every test group, e.g. ``indoor_robust_dark``) are rendered again with
``synth.sensor`` = ``--sensor`` — same scene, trajectory, frames kept by extract and random draws
(fixed pattern, drift and noise, scaled by the response's slope), only the response differs —
while everything else (GT depth, poses, intrinsics, the training and validation sequences, the
split lists) is hard-linked from ``PROCESSED_ROOT`` (copied across file systems). The eval
stages then run on it unchanged (``pipeline/eval_depth.py OUT_ROOT CHECKPOINT_DIR ...``): the
measurement of docs/inference.md "Sensor value conventions".

The synth and extract params come from ``--params`` (default params.yaml) and must be the ones
``PROCESSED_ROOT`` was made with: each sequence's poses are compared with the processed
``poses_T.txt`` (any other trajectory is refused), and ``--sensor flir14`` (the default
response) reproduces ``PROCESSED_ROOT``'s frames bit for bit (printed: frames equal).
Renders only the test sequences (~1 min of CPU at the default size); ``OUT_ROOT`` is written
atomically.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import shutil
from pathlib import Path

import cv2
import numpy as np

from thermodepth.data import layout
from thermodepth.data.preprocess import resize_thermal
from thermodepth.data.processed import ProcessedSequence, load_sequence
from thermodepth.fileio import atomic_dir, check_disjoint, write_json
from thermodepth.params import Params, load_params
from thermodepth.stage import StageError, run_stage
from thermodepth.synth import plan_sequence
from thermodepth.synth.radiometry import RESPONSES
from thermodepth.synth.render import iter_frames
from thermodepth.vivid import TEST_GROUPS

WRITER = "sensor_variant"  # the marker atomic_dir leaves in OUT_ROOT
# poses_T.txt is written with %.9e from the raw layout's %.9f: equal trajectories agree to ~1e-9
POSE_TOLERANCE = 1e-6


def _link_tree(src: Path, dst: Path, skip: set[str]) -> None:
    """Hard-link every file under ``src`` into ``dst`` (copy across file systems), except the
    top-level entries named in ``skip``."""
    for entry in sorted(src.iterdir()):
        if entry.name in skip or entry.name == ".thermodepth-output":
            continue
        target = dst / entry.name
        if entry.is_dir():
            target.mkdir()
            _link_tree(entry, target, set())
        else:
            try:
                os.link(entry, target)
            except OSError:
                shutil.copy2(entry, target)


def test_sequences(root: Path) -> list[str]:
    """Source sequences of every test group listed in ``root`` (``test_<group>.txt``)."""
    names: list[str] = []
    for group in TEST_GROUPS:
        if layout.split_file(root, "test", group).is_file():
            names += [n for n in layout.read_split(root, "test", group) if n not in names]
    if not names:
        raise StageError(f"{root}: no test_<group>.txt split lists (not a processed root?)")
    return names


def render_sequence_variant(seq: ProcessedSequence, params: Params, out: Path) -> tuple[int, int]:
    """Write ``seq``'s thermal frames rendered with ``params.synth.sensor`` into
    ``out/<seq>/Thermal`` and link the rest of the sequence; returns ``(frames, equal)``:
    frames written and how many equal ``seq``'s own frames."""
    plan = plan_sequence(seq.name, params.synth)
    stems = seq.stems
    keep = [int(s) - 1 for s in stems]  # ViViD stems are 1-based frame numbers
    if max(keep) >= len(plan.poses) or not np.allclose(
        plan.poses[keep], seq.poses, atol=POSE_TOLERANCE
    ):
        raise StageError(
            f"{seq.path}: the trajectory rendered from these params differs from the processed "
            "poses_T.txt (other synth or extract params than the ones this root was made with?)"
        )
    target = out / seq.name
    target.mkdir()
    _link_tree(seq.path, target, {layout.PROC_THERMAL_DIR})
    (target / layout.PROC_THERMAL_DIR).mkdir()
    position = {frame: j for j, frame in enumerate(keep)}  # raw frame -> processed frame
    height, width = params.extract.height, params.extract.width
    equal = 0
    for i, (raw, _, _) in enumerate(iter_frames(plan)):
        if i not in position:
            continue
        # extract's own steps: the raw frame resized to the processed size, one PNG per frame
        frame = resize_thermal(raw, height, width)
        path = target / layout.PROC_THERMAL_DIR / f"{stems[position[i]]}.png"
        if not cv2.imwrite(str(path), frame):
            raise OSError(f"{path}: cannot write PNG")
        equal += int(np.array_equal(frame, seq.read_thermal(position[i])))
    return len(position), equal


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("processed_root", type=Path, help="processed root of the synthetic data")
    parser.add_argument("out_root", type=Path, help="the variant's processed root (replaced)")
    parser.add_argument("--sensor", required=True, choices=sorted(RESPONSES))
    parser.add_argument("--params", type=Path, default=Path("params.yaml"))
    args = parser.parse_args()
    check_disjoint([args.out_root], [args.processed_root, args.params])
    base = load_params(args.params)
    params = dataclasses.replace(base, synth=dataclasses.replace(base.synth, sensor=args.sensor))
    names = test_sequences(args.processed_root)
    sequences = [load_sequence(args.processed_root, n) for n in names]
    with atomic_dir(args.out_root, WRITER) as tmp:
        _link_tree(args.processed_root, tmp, set(names))
        report = {}
        for seq in sequences:
            frames, equal = render_sequence_variant(seq, params, tmp)
            report[seq.name] = {"frames": frames, "equal_to_source": equal}
            print(f"{seq.name}: {frames} frames ({args.sensor}), {equal} equal to the source's")
        write_json(
            tmp / "sensor_variant.json",
            {"source": str(args.processed_root), "sensor": args.sensor, "sequences": report},
        )
    print(f"{args.out_root}: {len(names)} test sequences rendered with synth.sensor {args.sensor}")


if __name__ == "__main__":
    run_stage(main)
