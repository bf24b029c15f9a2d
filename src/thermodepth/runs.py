"""Stage scripts run beside the pipeline: the command lines of ``tools/run_profile.py`` and of
the ablation grid (``tools/ablation.py``, :mod:`thermodepth.ablation`).

Each step is one of the pipeline's own stage scripts (``pipeline/<script>``) with a merged params
file and output paths outside the DVC outputs, so that ``dvc status`` of the workspace stays
clean. The scripts write their outputs atomically, so a metrics file that exists is complete.
"""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

from thermodepth.stage import StageError
from thermodepth.tracking import ENV_EXPERIMENT

__all__ = ["ENV_EXPERIMENT", "STEPS", "RunPaths", "map_command", "run_commands", "step_command"]

# stage script and figure name of each step; its metrics and log are <step>_<scene>
STEPS = {"train": ("train.py", "train"), "depth": ("eval_depth.py", "depth"),
         "pose": ("eval_pose.py", "trajectory")}  # fmt: skip


@dataclass(frozen=True)
class RunPaths:
    """Where one side run reads and writes.

    ``processed``: the processed layout (input); ``mapped``: the folder holding one mapping cache
    per scene (``<mapped>/<scene>``); ``out``: the run's folder (``checkpoints/<scene>``,
    ``metrics/<step>_<scene>.json``, ``logs/``); ``figures``: its figures; ``pipeline``: the
    project's ``pipeline/`` folder (the stage scripts).
    """

    pipeline: Path
    processed: Path
    mapped: Path
    out: Path
    figures: Path

    @property
    def params_file(self) -> Path:
        return self.out / "params.yaml"

    def metrics(self, step: str, scene: str) -> Path:
        return self.out / "metrics" / f"{step}_{scene}.json"


def map_command(paths: RunPaths, scene: str) -> list[str]:
    """The map stage writing ``scene``'s mapping cache to ``<paths.mapped>/<scene>``."""
    return [sys.executable, str(paths.pipeline / "map_groups.py"), str(paths.processed),
            str(paths.mapped / scene), "--scene", scene,
            "--params", str(paths.params_file)]  # fmt: skip


def step_command(step: str, scene: str, paths: RunPaths) -> list[str]:
    """The stage script of ``step`` (a key of :data:`STEPS`) for ``scene`` with the run's params."""
    script, figure = STEPS[step]
    inputs = [str(paths.processed)] + ([str(paths.mapped / scene)] if step == "train" else [])
    return [
        sys.executable, str(paths.pipeline / script), *inputs,
        str(paths.out / "checkpoints" / scene),
        "--scene", scene, "--params", str(paths.params_file),
        "--metrics", str(paths.metrics(step, scene)),
        "--figure", str(paths.figures / f"{figure}_{scene}.png"),
    ]  # fmt: skip


def run_commands(
    commands: Mapping[str, list[str]], log_dir: Path, env: Mapping[str, str] | None = None
) -> None:
    """Run the commands (by name) at the same time, each logging to ``<log_dir>/<name>.log``;
    raise once all have ended if any failed.

    One thread each (``OMP_NUM_THREADS`` defaults to 1: the 2-core default); ``env`` adds to the
    environment (e.g. :data:`ENV_EXPERIMENT`).
    """
    full_env = os.environ | {"OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "1")}
    full_env |= dict(env or {})
    log_dir.mkdir(parents=True, exist_ok=True)
    procs = []
    for name, cmd in commands.items():
        log = log_dir / f"{name}.log"
        print(f"$ {' '.join(cmd[1:])}  (log: {log})", flush=True)
        with open(log, "w") as fh:
            procs.append(
                (log, subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT, env=full_env))
            )
    failed = [str(log) for log, proc in procs if proc.wait() != 0]
    if failed:
        raise StageError(f"{len(failed)} step(s) failed; see {', '.join(failed)}")
