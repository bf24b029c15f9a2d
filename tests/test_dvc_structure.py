"""dvc.yaml is complete: every stage depends on its own script and on every library module that
script imports (transitively), metrics are uncached, and DVC analytics are off."""

from __future__ import annotations

import ast
import configparser
import re
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]
SRC = ROOT / "src"


def _stages() -> dict[str, dict]:
    """Stage name → stage dict with ``${item}`` expanded for foreach stages."""
    spec = yaml.safe_load((ROOT / "dvc.yaml").read_text())["stages"]
    out: dict[str, dict] = {}
    for name, stage in spec.items():
        if "foreach" in stage:
            for item in stage["foreach"]:
                text = yaml.safe_dump(stage["do"]).replace("${item}", str(item))
                out[f"{name}@{item}"] = yaml.safe_load(text)
        else:
            out[name] = stage
    return out


def _module_file(module: str) -> Path | None:
    parts = module.split(".")
    base = SRC.joinpath(*parts)
    if (base / "__init__.py").is_file():
        return base / "__init__.py"
    if base.with_suffix(".py").is_file():
        return base.with_suffix(".py")
    return None


def _imports(path: Path) -> set[str]:
    """thermodepth modules imported by ``path`` (absolute imports only; the project uses them)."""
    tree = ast.parse(path.read_text())
    found: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
        else:
            continue
        found.update(n for n in names if n.split(".")[0] == "thermodepth")
    return found


def _closure(script: Path) -> set[Path]:
    """Library files reachable from ``script`` through thermodepth imports (incl. packages)."""
    seen: set[Path] = set()
    todo = [script]
    while todo:
        current = todo.pop()
        for module in _imports(current):
            parts = module.split(".")
            # a module and every package above it run on import
            for i in range(1, len(parts) + 1):
                file = _module_file(".".join(parts[:i]))
                if file is not None and file not in seen:
                    seen.add(file)
                    todo.append(file)
    return seen


def _dep_paths(stage: dict) -> list[Path]:
    params = yaml.safe_load((ROOT / "params.yaml").read_text())
    deps = []
    for dep in stage.get("deps", []):
        # resolve ${section.key} templating from params.yaml
        def sub(m: re.Match) -> str:
            value = params
            for part in m.group(1).split("."):
                value = value[part]
            return str(value)

        deps.append(ROOT / re.sub(r"\$\{([\w.]+)\}", sub, dep))
    return deps


STAGES = _stages()


def test_analytics_off() -> None:
    config = configparser.ConfigParser()
    config.read(ROOT / ".dvc" / "config")
    assert config.get("core", "analytics", fallback="true").strip().lower() == "false"


@pytest.mark.parametrize("name", sorted(STAGES))
def test_stage_lists_script_and_library_modules(name: str) -> None:
    stage = STAGES[name]
    script_match = re.search(r"python\s+(\S+\.py)", stage["cmd"])
    assert script_match, f"{name}: cmd does not run a pipeline/ script: {stage['cmd']}"
    script = ROOT / script_match.group(1)
    assert script.is_file(), f"{name}: {script} does not exist"
    deps = _dep_paths(stage)
    assert script in deps, f"{name}: its own script {script.relative_to(ROOT)} is not a dep"

    def covered(file: Path) -> bool:
        return any(file == d or d in file.parents for d in deps)

    # the top-level package __init__ only holds the version string; every other imported
    # library file must be covered by a dep (a file or a folder above it)
    top_init = SRC / "thermodepth" / "__init__.py"
    missing = sorted(
        str(f.relative_to(ROOT)) for f in _closure(script) if f != top_init and not covered(f)
    )
    assert not missing, f"{name}: imports library modules that are not deps: {missing}"


@pytest.mark.parametrize("name", sorted(STAGES))
def test_metrics_are_uncached_json_under_metrics(name: str) -> None:
    for entry in STAGES[name].get("metrics", []):
        path, opts = next(iter(entry.items())) if isinstance(entry, dict) else (entry, {})
        assert path.startswith("metrics/") and path.endswith(".json"), f"{name}: {path}"
        assert opts.get("cache") is False, f"{name}: metrics {path} must have cache: false"


def _entries(stage: dict, kind: str) -> list[tuple[str, dict]]:
    """``(path, options)`` of a stage's ``outs`` / ``metrics`` / ``plots`` entries."""
    out = []
    for entry in stage.get(kind, []):
        path, opts = next(iter(entry.items())) if isinstance(entry, dict) else (entry, {})
        out.append((path, opts or {}))
    return out


@pytest.mark.parametrize("name", sorted(STAGES))
def test_figures_are_uncached_plots(name: str) -> None:
    """One rule for figures (docs/architecture.md): every PNG a stage writes is a ``plots:``
    entry, never an ``outs:`` one, and everything a stage writes under docs/ is uncached (git
    keeps it, so the docs render where the repository is read)."""
    stage = STAGES[name]
    pngs_in_outs = [p for p, _ in _entries(stage, "outs") if p.endswith(".png")]
    assert not pngs_in_outs, f"{name}: figures declared as outs, not plots: {pngs_in_outs}"
    written = [e for kind in ("outs", "metrics", "plots") for e in _entries(stage, kind)]
    cached = [p for p, o in written if p.startswith("docs/") and o.get("cache", True)]
    assert not cached, f"{name}: docs outputs must have cache: false: {cached}"


def test_pipeline_holds_stage_entry_points_only() -> None:
    """Every ``pipeline/*.py`` is the script of a stage (tools live in ``tools/``)."""
    scripts = {re.search(r"python\s+(\S+\.py)", s["cmd"]).group(1) for s in STAGES.values()}
    present = {f"pipeline/{f.name}" for f in (ROOT / "pipeline").glob("*.py")}
    assert present <= scripts, sorted(present - scripts)


def test_every_docs_figure_is_written_by_a_stage() -> None:
    """No figure under docs/figures/ goes stale outside the pipeline."""
    written = {p for stage in STAGES.values() for p, _ in _entries(stage, "plots")}
    committed = {f"docs/figures/{f.name}" for f in (ROOT / "docs" / "figures").glob("*.png")}
    assert committed <= written, sorted(committed - written)


@pytest.mark.parametrize("name", sorted(STAGES))
def test_params_keys_exist(name: str) -> None:
    """Every params dependency names a real section or dotted key of params.yaml."""
    params = yaml.safe_load((ROOT / "params.yaml").read_text())
    for key in STAGES[name].get("params", []):
        assert isinstance(key, str), f"{name}: only params.yaml keys are used, got {key!r}"
        value = params
        for part in key.split("."):
            assert isinstance(value, dict) and part in value, f"{name}: params key {key} missing"
            value = value[part]


# Keys that cannot change a stage's outputs: process counts, the device choice, the size of the
# MLflow validation panel and how many set-aside checkpoint runs are kept. As params deps they
# would rerun minutes of work for nothing.
RESULT_INVARIANT = {
    "synth.workers",
    "extract.workers",
    "mapping.workers",
    "train.num_workers",
    "train.device",
    "train.num_val_images",
    "train.keep_previous",
    "train.distributed.backend",  # transport only: gloo and nccl sum the same gradients
}
# The params.yaml sections whose every other key changes the stage's outputs (per-scene tables:
# only the stage's own scene type).
RESULT_SECTIONS = {
    "synthesize": ("synth",),
    "extract": ("extract",),
    "map@indoor": ("mapping",),
    "map@outdoor": ("mapping",),
    "train@indoor": ("model", "loss", "train"),
    "train@outdoor": ("model", "loss", "train"),
    "synth_figure": ("synth",),
    "mapping_figure": ("synth",),
}


def _leaf_keys(section: str, value: object) -> list[str]:
    if isinstance(value, dict):
        return [k for key, v in value.items() for k in _leaf_keys(f"{section}.{key}", v)]
    return [section]


def _covered(key: str, deps: list[str]) -> bool:
    return any(key == d or key.startswith(d + ".") for d in deps)


@pytest.mark.parametrize("name", sorted(STAGES))
def test_params_deps_leave_out_result_invariant_keys(name: str) -> None:
    deps = STAGES[name].get("params", [])
    included = sorted(k for k in RESULT_INVARIANT if _covered(k, deps))
    assert not included, f"{name}: result-invariant params are deps: {included}"


@pytest.mark.parametrize("name", sorted(RESULT_SECTIONS))
def test_params_deps_list_every_result_affecting_key(name: str) -> None:
    params = yaml.safe_load((ROOT / "params.yaml").read_text())
    scene = name.partition("@")[2]
    other = {"indoor": "outdoor", "outdoor": "indoor"}.get(scene)
    deps = STAGES[name].get("params", [])
    missing = []
    for section in RESULT_SECTIONS[name]:
        for key in _leaf_keys(section, params[section]):
            if key in RESULT_INVARIANT or (other and key.endswith(f".{other}")):
                continue  # the other scene's entry of a per-scene table
            if not _covered(key, deps):
                missing.append(key)
    assert not missing, f"{name}: result-affecting params are not deps: {missing}"


def test_result_invariant_keys_exist() -> None:
    """The list above names real keys (a renamed key would make the checks vacuous)."""
    params = yaml.safe_load((ROOT / "params.yaml").read_text())
    known = {k for s, v in params.items() for k in _leaf_keys(s, v)}
    assert known >= RESULT_INVARIANT, sorted(RESULT_INVARIANT - known)
