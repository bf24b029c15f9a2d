"""Train and evaluate a params profile beside the pipeline: ``python tools/run_profile.py PROFILE``.

For profiles that change only what the train and eval stages read (``model``, ``loss``,
``train``, ``eval``; e.g. ``profiles/cpu-long.yaml``), on the workspace's own ``data/processed``
and ``data/mapped/<scene>`` (produced by ``make repro``). It runs the stage scripts with the
merged params into ``--out`` (default ``runs/<profile name>``): ``params.yaml``,
``checkpoints/<scene>``, ``metrics/{train,depth,pose}_<scene>.json``, ``logs/``, the figures
(``--figures``, default ``<out>/figures``), and writes the results tables (the ``report``
stage's layout) to ``--results`` (default ``<out>/results.md``). The DVC outputs of the
workspace are not touched, so ``dvc status`` stays clean. Training resumes from
``<out>/checkpoints`` like the train stage, and a *finished* training of the same params and
data is kept (``pipeline/train.py --keep-complete``: its outputs are written again, the
evaluations rerun) unless ``--retrain``. ``--parallel`` trains the scenes at the same time
(one thread each: the 2-core default). MLflow logs to the project's store as usual.

A profile that changes ``mapping`` (e.g. the mapping ablation, ``mapping.method: raw``) gets its
own mapping caches: ``pipeline/map_groups.py`` writes them to ``<out>/mapped/<scene>`` from the
workspace's ``data/processed`` and the merged params, and training reads those. A profile that
changes ``synth`` or ``extract`` needs other processed data: it is refused (run it as a DVC
experiment, ``dvc exp run $(python tools/apply_profile.py PROFILE --exp-args)``).

    python tools/run_profile.py profiles/cpu-long.yaml --parallel --results docs/results_cpu_long.md

(figures stay in ``<out>/figures``: ``docs/figures`` holds the pipeline stages' outputs only).
"""

from __future__ import annotations

import argparse
import os
import shlex
from pathlib import Path

import yaml

from thermodepth.config import apply_overlay, load_yaml_file
from thermodepth.fileio import write_text
from thermodepth.params import SCENE_TYPES, params_from_dict
from thermodepth.report import write_report
from thermodepth.runs import (
    DATA_SECTIONS,
    ENV_EXPERIMENT,
    RunPaths,
    map_command,
    run_commands,
    step_command,
)
from thermodepth.stage import StageError, run_stage

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("profile", type=Path, help="overlay YAML (e.g. profiles/cpu-long.yaml)")
    parser.add_argument("--params", type=Path, default=Path("params.yaml"))
    parser.add_argument("--data", type=Path, default=Path("data"), help="holds processed/, mapped/")
    parser.add_argument("--out", type=Path, default=None, help="default: runs/<profile name>")
    parser.add_argument("--results", type=Path, default=None, help="default: <out>/results.md")
    parser.add_argument("--figures", type=Path, default=None, help="default: <out>/figures")
    parser.add_argument("--scenes", nargs="+", choices=SCENE_TYPES, default=list(SCENE_TYPES))
    parser.add_argument("--parallel", action="store_true", help="train the scenes concurrently")
    parser.add_argument(
        "--retrain", action="store_true", help="retrain a finished run of the same params"
    )
    args = parser.parse_args()

    overlay = load_yaml_file(args.profile, "profile") or {}
    changed = sorted(set(overlay) & set(DATA_SECTIONS))
    if changed:
        raise StageError(
            f"{args.profile}: changes {', '.join(changed)} (the data itself); run it as a DVC "
            "experiment: dvc exp run $(python tools/apply_profile.py "
            f"{args.profile} --exp-args)"
        )
    merged = apply_overlay(load_yaml_file(args.params, "params file"), overlay)
    params_from_dict(merged, source=str(args.profile))  # validate before anything runs
    processed = args.data / "processed"
    out = args.out or Path("runs") / args.profile.stem
    own_maps = "mapping" in overlay  # the profile's own mapping caches, under <out>/mapped
    mapped = out / "mapped" if own_maps else args.data / "mapped"
    needed = [processed] + ([] if own_maps else [mapped / s for s in args.scenes])
    for path in needed:
        if not path.is_dir():
            raise StageError(f"{path}: missing; run `make repro` first (it builds the data)")

    (out / "metrics").mkdir(parents=True, exist_ok=True)
    figures = args.figures or out / "figures"
    figures.mkdir(parents=True, exist_ok=True)
    (out / "logs").mkdir(exist_ok=True)
    params_file = out / "params.yaml"
    write_text(params_file, yaml.safe_dump(merged, sort_keys=False))

    paths = RunPaths(ROOT / "pipeline", processed, mapped, out, figures)
    env = {ENV_EXPERIMENT: args.profile.stem}  # MLflow tag of every run

    def stage(step: str, scene: str) -> dict[str, list[str]]:
        """``{"<step>_<scene>": command line}`` of one step."""
        cmd = map_command(paths, scene) if step == "map" else step_command(step, scene, paths)
        if step == "train" and not args.retrain:
            cmd.append("--keep-complete")  # the train step decides, by params and data
        return {f"{step}_{scene}": cmd}

    if own_maps:
        for s in args.scenes:
            run_commands(stage("map", s), out / "logs", env)
    trains = [stage("train", s) for s in args.scenes]
    for batch in [dict(kv for t in trains for kv in t.items())] if args.parallel else trains:
        run_commands(batch, out / "logs", env)
    for s in args.scenes:
        run_commands(stage("depth", s), out / "logs", env)
        run_commands(stage("pose", s), out / "logs", env)
    results = args.results or out / "results.md"
    # The tables link the figures when both lie in the run folder, or when the figures are
    # written elsewhere (then presumably kept); tables outside the run folder of figures inside
    # it (a committed docs/results_cpu_long.md, figures in runs/) name them instead: runs/ is
    # not committed, so links would be broken in every clone until the command is run there.
    inside = [path.resolve().is_relative_to(out.resolve()) for path in (results, figures)]
    beside = inside[0] or not inside[1]
    write_report(
        out / "metrics",
        results,
        title=f"Results: `{args.profile}`",
        source=(
            f"Written by `{_command_line(args)}` from `{out}/metrics/*.json` "
            f"(params: `{params_file}`); do not edit by hand."
        ),
        figures_dir=os.path.relpath(figures, results.parent) if beside else str(figures),
        embed_figures=beside,
    )
    print(f"{results}: written")


def _command_line(args: argparse.Namespace) -> str:
    """The command that wrote the tables, with the options that were given (for their header)."""
    parts = ["python", "tools/run_profile.py", str(args.profile)]
    for flag, value, default in (
        ("--params", args.params, Path("params.yaml")),
        ("--data", args.data, Path("data")),
        ("--out", args.out, None),
        ("--results", args.results, None),
        ("--figures", args.figures, None),
    ):
        if value != default:
            parts += [flag, str(value)]
    if args.scenes != list(SCENE_TYPES):
        parts += ["--scenes", *args.scenes]
    parts += [
        flag for flag, on in (("--parallel", args.parallel), ("--retrain", args.retrain)) if on
    ]
    return shlex.join(parts)


if __name__ == "__main__":
    run_stage(main)
