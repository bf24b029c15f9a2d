"""End-to-end: the real DVC pipeline on a tiny synthetic profile in a temp copy of the project.

Proves that `dvc repro` runs every stage, that a second repro is a no-op, and that editing a
hyperparameter marks exactly the stages that depend on it as changed (partial recomputation).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from thermodepth.config import apply_overlay

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
pytestmark = pytest.mark.slow


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PATH"] = f"{BIN}{os.pathsep}{env.get('PATH', '')}"
    env["MLFLOW_DISABLE_TELEMETRY"] = "true"
    env["DVC_NO_ANALYTICS"] = "1"
    env.pop("MLFLOW_TRACKING_URI", None)
    return env


def _dvc(project: Path, *args: str, check: bool = True) -> subprocess.CompletedProcess:
    proc = subprocess.run(
        [str(BIN / "dvc"), *args], cwd=project, env=_env(), capture_output=True, text=True
    )
    if check and proc.returncode != 0:
        raise AssertionError(f"dvc {' '.join(args)} failed:\n{proc.stdout}\n{proc.stderr}")
    return proc


def _changed_stages(project: Path) -> set[str]:
    out = _dvc(project, "status", "--json").stdout.strip()
    return set(json.loads(out or "{}"))


@pytest.fixture(scope="module")
def project(tmp_path_factory: pytest.TempPathFactory) -> Path:
    dst = tmp_path_factory.mktemp("project")
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc")
    for folder in ("pipeline", "src", "profiles", "tools", "ablations"):
        shutil.copytree(ROOT / folder, dst / folder, ignore=ignore)
    shutil.copy(ROOT / "dvc.yaml", dst / "dvc.yaml")
    base = yaml.safe_load((ROOT / "params.yaml").read_text())
    tiny = yaml.safe_load((ROOT / "profiles" / "tiny.yaml").read_text())
    (dst / "params.yaml").write_text(yaml.safe_dump(apply_overlay(base, tiny), sort_keys=False))
    _dvc(dst, "init", "--no-scm", "-q")
    _dvc(dst, "config", "core.analytics", "false")
    proc = _dvc(dst, "repro", check=False)
    if proc.returncode != 0:
        raise AssertionError(f"dvc repro failed:\n{proc.stdout[-4000:]}\n{proc.stderr[-4000:]}")
    return dst


def test_repro_produces_metrics_and_tables(project: Path) -> None:
    for scene in ("indoor", "outdoor"):
        for kind in ("train", "depth", "pose"):
            path = project / "metrics" / f"{kind}_{scene}.json"
            assert path.is_file(), f"missing {path.name}"
            assert json.loads(path.read_text()), f"{path.name} is empty"
    assert (project / "docs" / "results.md").is_file()
    for figure in ("synth_overview.png", "mapping_analysis.png"):
        assert (project / "docs" / "figures" / figure).stat().st_size > 0
    assert "| `tctr_lde` | indoor |" in (project / "docs" / "mapping_analysis.md").read_text()
    assert (project / "mlflow.db").is_file()


def test_experiment_metrics_are_the_flat_summary(project: Path) -> None:
    """`dvc metrics show` sees only the summary stage's flat numbers; curves are plot data."""
    shown = json.loads(_dvc(project, "metrics", "show", "--json").stdout)
    files = {f: d["data"] for rev in shown.values() for f, d in rev["data"].items()}
    assert set(files) == {"metrics/summary.json", "metrics/timing.json"}
    summary = files["metrics/summary.json"]
    assert summary and all(type(v) is float for v in summary.values())
    assert {"indoor_lit_abs_rel", "outdoor_night_prior_abs_rel"} <= set(summary)
    assert files["metrics/timing.json"]["indoor_train_minutes"] > 0
    header = (project / "metrics" / "train_indoor.tsv").read_text().splitlines()[0].split("\t")
    assert header[0] == "epoch" and "abs_rel" in header and header[-1] == "seconds"
    plots = json.loads(_dvc(project, "plots", "show", "--json").stdout)
    assert {"val_abs_rel", "val_pose", "train_loss"} <= set(plots["data"])


def test_second_repro_is_a_noop(project: Path) -> None:
    assert _changed_stages(project) == set()
    out = _dvc(project, "repro").stdout
    assert "Running stage" not in out, out


def _edit(project: Path, dotted: str, value: object) -> object:
    path = project / "params.yaml"
    data = yaml.safe_load(path.read_text())
    node = data
    *parents, last = dotted.split(".")
    for part in parents:
        node = node[part]
    old = node[last]
    node[last] = value
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return old


@pytest.mark.parametrize(
    ("key", "value", "expected"),
    [
        ("train.lr", 3.0e-4, {"train@indoor", "train@outdoor"}),
        ("mapping.n_bins", 20, {"map@indoor", "map@outdoor", "mapping_figure"}),
        ("eval.pose_snippet", 3, {"eval_pose@indoor", "eval_pose@outdoor"}),
        ("synth.seed", 123, {"synthesize", "synth_figure", "mapping_figure"}),
        # result-invariant keys rerun nothing (dvc.yaml lists the result-affecting keys only)
        ("train.num_workers", 1, set()),
        ("train.num_val_images", 2, set()),
        ("train.keep_previous", 5, set()),
        ("synth.workers", 1, set()),
    ],
)
def test_param_edit_changes_only_dependent_stages(
    project: Path, key: str, value: object, expected: set[str]
) -> None:
    old = _edit(project, key, value)
    try:
        assert _changed_stages(project) == expected
    finally:
        _edit(project, key, old)
    assert _changed_stages(project) == set()


def _tool(project: Path, script: str, *args: str) -> subprocess.CompletedProcess:
    """``python tools/<script> ARGS`` in the project copy (its own src on the path)."""
    env = _env() | {"PYTHONPATH": str(project / "src")}
    return subprocess.run(
        [sys.executable, f"tools/{script}", *args],
        cwd=project, env=env, capture_output=True, text=True, check=False,
    )  # fmt: skip


def _run_profile(project: Path, *args: str) -> subprocess.CompletedProcess:
    return _tool(project, "run_profile.py", *args)


def test_run_profile_trains_and_reports_beside_the_pipeline(project: Path) -> None:
    """tools/run_profile.py: its own params, mapping caches (the profile changes the mapping),
    checkpoints, metrics and tables; DVC untouched."""
    (project / "seed1.yaml").write_text("train:\n  seed: 1\nmapping:\n  n_bins: 20\n")
    results = project / "docs" / "results_seed1.md"
    proc = _run_profile(
        project, "seed1.yaml", "--out", "runs/seed1", "--results", str(results), "--parallel"
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    run = project / "runs" / "seed1"
    stored = yaml.safe_load((run / "params.yaml").read_text())
    assert stored["train"]["seed"] == 1 and stored["mapping"]["n_bins"] == 20
    for scene in ("indoor", "outdoor"):
        manifest = json.loads((run / "mapped" / scene / "manifest.json").read_text())
        assert manifest["n_bins"] == 20, manifest  # its own cache, not data/mapped
        assert (run / "checkpoints" / scene / "last.pt").is_file()
        depth = json.loads((run / "metrics" / f"depth_{scene}.json").read_text())
        assert depth["groups"], depth
        assert (run / "figures" / f"trajectory_{scene}.png").stat().st_size > 0
    text = results.read_text()
    assert text.startswith("# Results: `seed1.yaml`")
    # the exact command in the header; tables outside the run name its (uncommitted) figures
    assert (
        f"Written by `python tools/run_profile.py seed1.yaml --out runs/seed1 --results {results}"
        " --parallel` from `runs/seed1/metrics/*.json`"
    ) in text
    assert "- `runs/seed1/figures/depth_indoor.png`" in text and "](../runs" not in text
    assert "## Pose (Table II layout)" in text
    assert _changed_stages(project) == set()  # the workspace's DVC outputs are untouched
    # the same command again: the finished trainings are kept (nothing moved aside or
    # retrained), the evaluations rerun and give the same tables
    last = (run / "checkpoints" / "indoor" / "last.pt").read_bytes()
    proc = _run_profile(
        project, "seed1.yaml", "--out", "runs/seed1", "--results", str(results), "--parallel"
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    for scene in ("indoor", "outdoor"):
        log = (run / "logs" / f"train_{scene}.log").read_text()
        assert "kept, not retrained" in log, log
    assert (run / "checkpoints" / "indoor" / "last.pt").read_bytes() == last
    assert not list((run / "checkpoints").glob("*.previous"))
    assert results.read_text() == text
    # another profile in the same folder retrains, and keeps the earlier run aside
    (project / "seed1.yaml").write_text("train:\n  seed: 2\nmapping:\n  n_bins: 20\n")
    proc = _run_profile(project, "seed1.yaml", "--out", "runs/seed1", "--scenes", "indoor")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "params changed" in (run / "logs" / "train_indoor.log").read_text()
    assert (run / "checkpoints" / "indoor.previous").is_dir()  # the seed-1 run, kept


def test_run_profile_refuses_a_profile_that_changes_the_data(project: Path) -> None:
    (project / "size.yaml").write_text("extract:\n  height: 128\n")
    proc = _run_profile(project, "size.yaml", "--out", "runs/size")
    assert proc.returncode != 0
    assert "changes extract (the data itself)" in proc.stderr
    assert not (project / "runs" / "size").exists()


MINI_GRID = """\
name: mini
scenes: [indoor]
seeds: [0, 1]
steps: [depth]
overlay: {}
rows:
  - {name: raw, label: "Base", paper: base, overlay: {mapping: {method: raw}}}
  - {name: default, label: "Default", paper: "", overlay: {}}
claims:
  - {text: "Base > default", better: default, worse: raw}
"""


def _ablation(project: Path, *args: str) -> subprocess.CompletedProcess:
    return _tool(project, "ablation.py", *args)


def test_ablation_grid_runs_every_cell_tags_mlflow_resumes_and_reports(project: Path) -> None:
    """tools/ablation.py: one mapping cache per row that changes the mapping, every (row, seed)
    trained and evaluated, each MLflow run tagged with its cell, a rerun skips what exists, and
    the report's mean ± std is that of the cells' own metrics files; DVC untouched."""
    import mlflow

    (project / "mini.yaml").write_text(MINI_GRID)
    proc = _ablation(project, "mini.yaml", "--jobs", "2")
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    runs = project / "runs" / "mini"
    manifest = json.loads((runs / "raw" / "mapped" / "indoor" / "manifest.json").read_text())
    assert manifest["method"] == "raw", manifest
    assert not (runs / "default" / "mapped").exists()  # the workspace's data/mapped
    abs_rel = {}
    for row in ("raw", "default"):
        for seed in (0, 1):
            cell = runs / row / f"seed{seed}"
            assert yaml.safe_load((cell / "params.yaml").read_text())["train"]["seed"] == seed
            depth = json.loads((cell / "metrics" / "depth_indoor.json").read_text())
            abs_rel[row, seed] = [depth["groups"][g]["ours"]["abs_rel"] for g in depth["groups"]]
    gathered = json.loads((project / "mini.runs.json").read_text())
    assert gathered["seeds"]["raw"]["indoor_lit"] == [0, 1]
    text = (project / "docs" / "results_mini.md").read_text()
    assert "### Sec. III claims" in text  # the tiny repro's metrics/mapping_analysis.json
    for row, label in (("raw", "Base"), ("default", "Default")):
        first = [abs_rel[row, s][0] for s in (0, 1)]  # indoor_lit, the first group
        mean, std = sum(first) / 2, abs(first[0] - first[1]) / 2**0.5
        assert f"| {label} | 0, 1 | {mean:.3f} ± {std:.3f} |" in text, text
    assert "| Base > default | Indoor Well-lit |" in text
    assert (project / "docs" / "figures" / "ablation_mini.png").stat().st_size > 0

    client = mlflow.MlflowClient(f"sqlite:///{project / 'mlflow.db'}")
    experiment = client.get_experiment_by_name("train_indoor")
    assert experiment is not None
    tags = [r.data.tags.get("thermodepth.experiment") for r in client.search_runs(
        [experiment.experiment_id], max_results=500)]  # fmt: skip
    for cell in ("mini/raw/seed0", "mini/raw/seed1", "mini/default/seed0", "mini/default/seed1"):
        assert tags.count(cell) == 2, (cell, tags)  # the training run and the eval_depth run

    metrics = runs / "raw" / "seed1" / "metrics" / "depth_indoor.json"
    before = metrics.stat().st_mtime_ns
    again = _ablation(project, "mini.yaml", "--jobs", "2")
    assert again.returncode == 0, again.stderr[-3000:]
    assert metrics.stat().st_mtime_ns == before  # finished cells are not rerun
    assert "train.py" not in again.stdout
    assert _changed_stages(project) == set()

    (project / "mini.yaml").write_text(MINI_GRID.replace("method: raw", "method: per_frame"))
    changed = _ablation(project, "mini.yaml")
    assert changed.returncode != 0
    assert "this cell was run with other params" in changed.stderr


def test_gpu_curve_dry_run_trains_evaluates_and_bundles(project: Path) -> None:
    """tools/gpu_curve.py on the CPU with the tiny overlay (the device run's dry run): the
    paper profile plus a variant on the project's data, its curve from last.pt, the test
    tables, and a bundle a device call can return (at most 8 files, one folder)."""
    out, bundle = project / "runs" / "gpu", project / "bundle"
    proc = _tool(
        project, "gpu_curve.py", "--out", str(out), "--data", str(project / "data"),
        "--params", str(project / "params.yaml"), "--overlay", "profiles/tiny.yaml",
        "--runs", "none:indoor", "--minutes", "4", "--eval-minutes", "2",
        "--bundle", str(bundle),
    )  # fmt: skip
    assert proc.returncode == 0, proc.stdout + proc.stderr
    params = yaml.safe_load((out / "none_indoor" / "params.yaml").read_text())
    assert params["model"]["pose_prior"] == "none"  # the variant
    assert params["loss"]["lambda_sm"] == 0.1  # the paper profile under it
    assert params["train"]["height"] == 48  # the overlay last
    files = sorted(p.name for p in bundle.iterdir())
    assert files == sorted(["summary.md", "results.md", "curves.tsv", "env.json", "logs.txt",
                            "curves_none_indoor.png"]), files  # fmt: skip
    summary = (bundle / "summary.md").read_text()
    assert "| none_indoor | finished | 2 | 4 |" in summary, summary
    rows = (bundle / "curves.tsv").read_text().splitlines()
    assert rows[0].startswith("run\tepoch\t") and len(rows) == 3, rows
    assert [r.split("\t")[:2] for r in rows[1:]] == [["none_indoor", "1"], ["none_indoor", "2"]]
    assert "## Pose (Table II layout)" in (bundle / "results.md").read_text()
    codes = json.loads((bundle / "env.json").read_text())["exit_codes"]
    assert codes["pose_none_indoor"] == 0 and codes["infer"] == 0, codes
    # the inference smoke runs depth and ego-motion (--trajectory) on a validation sequence
    assert "Inference smoke (`thermodepth infer`, device auto): exit 0;" in summary, summary
    assert "steps (trajectory.txt)" in summary, summary
    assert _changed_stages(project) == set()  # the workspace's DVC outputs are untouched
    bad = _tool(project, "gpu_curve.py", "--out", str(out), "--runs", "paper:attic")
    assert bad.returncode == 1 and "expected VARIANT:SCENE" in bad.stderr, bad.stderr
