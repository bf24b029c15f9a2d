"""Ablation grids (thermodepth.ablation): grid validation, the cells' params, and the gatherer on
a tiny fake set of runs (format, mean ± std arithmetic, verdicts). The grid run itself is tested
end to end in test_pipeline_e2e.py."""

from __future__ import annotations

import json
import signal
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from thermodepth.ablation import (
    PAPER_ABLATION,
    Claim,
    gather,
    judge,
    load_grid,
    mean_std,
    read_gathered,
    render_ablation_report,
    render_mapping_claims,
    write_ablation_report,
    write_gathered,
)
from thermodepth.config import ParamsError
from thermodepth.metric_keys import DEPTH_METRIC_KEYS
from thermodepth.runs import plan, run_commands
from thermodepth.stage import StageError

ROOT = Path(__file__).resolve().parents[1]
BASE_PARAMS = yaml.safe_load((ROOT / "params.yaml").read_text())

GRID = """\
name: fake
scenes: [outdoor]
seeds: [0, 1, 2]
steps: [depth]
overlay: {}
rows:
  - {name: base, label: "Base", paper: base, overlay: {mapping: {method: raw}}}
  - {name: tctr, label: "+ TCTR", paper: tctr, overlay: {mapping: {method: tctr}}}
  - {name: lde, label: "+ LDE", paper: tctr_lde, overlay: {}}
claims:
  - {text: "Base > TCTR", better: tctr, worse: base}
  - {text: "TCTR >= LDE", better: lde, worse: tctr}
  - {text: "LDE > Base (reversed here)", better: base, worse: lde}
"""
# AbsRel of each fake run: (row, seed) -> value; the other metrics derive from it
ABS_REL = {
    ("base", 0): 0.40, ("base", 1): 0.44, ("base", 2): 0.42,
    ("tctr", 0): 0.25, ("tctr", 1): 0.27, ("tctr", 2): 0.26,
    ("lde", 0): 0.23, ("lde", 1): 0.28, ("lde", 2): 0.26,
}  # fmt: skip


def _metrics(abs_rel: float) -> dict[str, float]:
    return {k: abs_rel * (i + 1) for i, k in enumerate(DEPTH_METRIC_KEYS)} | {"n_images": 10}


# the training budget of every fake cell (its params.yaml holds only these keys)
BUDGET = {"train": {"epochs": 5, "epoch_size": 80, "batch_size": 4, "height": 64, "width": 80},
          "model": {"input_normalization": "fixed"}}  # fmt: skip


def _write_budget(seed_dir: Path, epochs: int = 5) -> None:
    budget = {"train": {**BUDGET["train"], "epochs": epochs}, "model": BUDGET["model"]}
    (seed_dir / "params.yaml").write_text(yaml.safe_dump(budget))


def _write_depth(path: Path, abs_rel: float, layout: float = 0.33) -> None:
    """A cell's depth metrics, its training metrics (val AbsRel = test AbsRel + 0.01) and its
    params.yaml (:data:`BUDGET`)."""
    group = {
        "ours": _metrics(abs_rel),
        "layout_prior": _metrics(layout),
        "constant_depth": _metrics(0.83),
        "label": "Outdoor Night",
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"groups": {"outdoor_night": group}, "scene": "outdoor"}))
    train = {"best": {"abs_rel": abs_rel + 0.01}, "layout_prior": {"abs_rel": 0.345},
             "constant_baseline": {"abs_rel": 0.8265}}  # fmt: skip
    path.with_name("train_outdoor.json").write_text(json.dumps(train))
    _write_budget(path.parent.parent)


@pytest.fixture
def grid_file(tmp_path: Path) -> Path:
    path = tmp_path / "fake.yaml"
    path.write_text(GRID)
    return path


@pytest.fixture
def runs(tmp_path: Path) -> Path:
    out = tmp_path / "runs" / "fake"
    for (row, seed), value in ABS_REL.items():
        _write_depth(out / row / f"seed{seed}" / "metrics" / "depth_outdoor.json", value)
    return out


def test_mean_std_is_the_sample_std() -> None:
    values = [0.25, 0.27, 0.26]
    mean, std = mean_std(values)
    assert mean == pytest.approx(np.mean(values))
    assert std == pytest.approx(np.std(values, ddof=1))  # 0.01, not the population 0.0082
    assert np.isnan(mean_std([0.3])[1])


def test_report_has_table_iii_layout_and_the_seed_statistics(grid_file: Path, runs: Path) -> None:
    grid = load_grid(grid_file)
    text = render_ablation_report(grid, gather(grid, runs), "source line", "fig.png")
    lines = text.splitlines()
    header = next(line for line in lines if line.startswith("| Row |"))
    assert header == "| Row | seeds | AbsRel | SqRel | RMS | RMSlog | δ<1.25 |"
    for row, label in (("base", "Base"), ("tctr", "+ TCTR"), ("lde", "+ LDE")):
        values = [ABS_REL[(row, s)] for s in (0, 1, 2)]
        cells = [f"{np.mean(values) * k:.3f} ± {np.std(values, ddof=1) * k:.3f}" for k in (1, 2)]
        assert f"| {label} | 0, 1, 2 | {cells[0]} | {cells[1]} |" in text, text
    assert "| Layout prior (train GT row median) | – | 0.330 | 0.660 |" in text
    paper = PAPER_ABLATION["tctr"]
    assert f"| *Paper (real ViViD): + TCTR* | – | {paper[0]:.3f} | {paper[1]:.3f} |" in text
    assert "![AbsRel per row](fig.png)" in text
    val = [ABS_REL[("tctr", s)] + 0.01 for s in (0, 1, 2)]
    assert f"| + TCTR | {np.mean(val):.3f} ± {np.std(val, ddof=1):.3f} |" in text
    assert "| Layout prior (train GT row median) | 0.345 |" in text


def test_verdicts_compare_the_margin_with_the_larger_seed_std(grid_file: Path, runs: Path) -> None:
    grid = load_grid(grid_file)
    gathered = gather(grid, runs)
    holds = judge(grid.claims[0], "outdoor_night", gathered)
    assert holds is not None and holds.outcome == "holds"
    assert holds.worse_mean - holds.better_mean == pytest.approx(0.42 - 0.26)
    assert holds.spread == pytest.approx(0.02)  # base's std (0.02) > tctr's (0.01)
    within = judge(grid.claims[1], "outdoor_night", gathered)
    assert (
        within is not None and within.outcome == "within the seed spread"
    )  # 0.2567 vs 0.26: +0.0033 < std 0.025
    reversed_ = judge(grid.claims[2], "outdoor_night", gathered)
    assert reversed_ is not None and reversed_.outcome == "reversed"
    assert judge(Claim("x", "base", "tctr"), "indoor_lit", gathered) is None  # no indoor runs
    text = render_ablation_report(grid, gathered, "src")
    assert "| Base > TCTR | Outdoor Night | 0.2600 (tctr) | 0.4200 (base) | +0.1600 |" in text


def test_missing_cells_are_reported_not_invented(grid_file: Path, runs: Path) -> None:
    (runs / "tctr" / "seed2" / "metrics" / "depth_outdoor.json").unlink()
    for seed in (0, 1, 2):
        (runs / "base" / f"seed{seed}" / "metrics" / "depth_outdoor.json").unlink()
    grid = load_grid(grid_file)
    gathered = gather(grid, runs)
    text = render_ablation_report(grid, gathered, "src")
    assert "| + TCTR | 0, 1 | 0.260 ± 0.014 |" in text  # two seeds: mean 0.26, std 0.0141
    assert "| Base | – | – |" in text
    assert judge(grid.claims[0], "outdoor_night", gathered) is None


def test_one_seed_has_no_spread_and_no_verdict(tmp_path: Path, runs: Path) -> None:
    path = tmp_path / "one.yaml"
    path.write_text(GRID.replace("seeds: [0, 1, 2]", "seeds: [0]"))
    grid = load_grid(path)
    gathered = gather(grid, runs)
    assert "| Base | 0 | 0.400 | 0.800 |" in render_ablation_report(grid, gathered, "src")
    verdict = judge(grid.claims[0], "outdoor_night", gathered)
    assert verdict is not None and verdict.outcome == "too few seeds"


def test_the_report_states_the_cells_budget(grid_file: Path, runs: Path) -> None:
    grid = load_grid(grid_file)
    gathered = gather(grid, runs)
    assert gathered.budget["tctr"] == {"train.epochs": 5, "train.epoch_size": 80,
        "train.batch_size": 4, "train.height": 64, "train.width": 80,
        "model.input_normalization": "fixed"}  # fmt: skip
    text = render_ablation_report(grid, gathered, "src")
    assert "5 epochs × 80 (400 iterations), batch 4, 64×80, input `fixed`, every row." in text
    # a row trained longer: one line per row, each with its own budget
    for seed in (0, 1, 2):
        _write_budget(runs / "lde" / f"seed{seed}", epochs=8)
    text = render_ablation_report(grid, gather(grid, runs), "src")
    assert "every row" not in text
    assert "- + LDE: 8 epochs × 80 (640 iterations), batch 4, 64×80, input `fixed`" in text
    assert "- Base: 5 epochs × 80 (400 iterations)" in text


def test_cells_of_one_row_with_other_budgets_or_no_params_are_refused(
    grid_file: Path, runs: Path
) -> None:
    grid = load_grid(grid_file)
    _write_budget(runs / "lde" / "seed1", epochs=8)
    with pytest.raises(StageError, match=r"lde/seed1/params.yaml: its budget .* differs"):
        gather(grid, runs)
    (runs / "lde" / "seed1" / "params.yaml").unlink()
    with pytest.raises(StageError, match=r"lde/seed1/params.yaml: file not found"):
        gather(grid, runs)
    (runs / "lde" / "seed1" / "params.yaml").write_text("train: {epochs: 5}\n")
    with pytest.raises(StageError, match=r"seed1/params.yaml: not a cell's params file"):
        gather(grid, runs)


def test_baselines_from_other_frames_are_refused(grid_file: Path, runs: Path) -> None:
    path = runs / "lde" / "seed1" / "metrics" / "depth_outdoor.json"
    _write_depth(path, 0.28, layout=0.35)
    with pytest.raises(StageError, match="baselines differ"):
        gather(load_grid(grid_file), runs)


def test_a_broken_metrics_file_is_named(grid_file: Path, runs: Path) -> None:
    path = runs / "lde" / "seed1" / "metrics" / "depth_outdoor.json"
    path.with_name("train_outdoor.json").write_text("{}")
    with pytest.raises(StageError, match=r"train_outdoor.json: not a training metrics file"):
        gather(load_grid(grid_file), runs)
    path.write_text('{"groups": {}}')
    with pytest.raises(StageError, match=r"depth_outdoor.json: not a depth metrics file"):
        gather(load_grid(grid_file), runs)


def test_write_report_writes_markdown_and_figure(grid_file: Path, runs: Path, tmp_path: Path):
    results, figure = tmp_path / "docs" / "results_fake.md", tmp_path / "docs" / "fig" / "a.png"
    grid = load_grid(grid_file)
    mapping = {m: {"outdoor": {"warped_change_mean": v}} for m, v in (("per_frame", 0.004),
                                                                      ("raw", 0.002))}  # fmt: skip
    write_ablation_report(grid, gather(grid, runs), results, figure, "src", mapping)
    assert figure.read_bytes()[:4] == b"\x89PNG"
    text = results.read_text()
    assert "![AbsRel per row](fig/a.png)" in text
    assert "| 0.40 (`per_frame`) | 0.20 (`raw`) | 2.00× |" in text  # % of range, ratio
    empty = gather(grid, tmp_path / "empty")
    with pytest.raises(StageError, match="no depth metrics"):
        write_ablation_report(grid, empty, results, None, "src")


def test_mapping_claims_skip_what_was_not_measured() -> None:
    mapping = {"tctr": {"indoor": {"near_ambient_gradient": 12.0}},
               "raw": {"indoor": {"near_ambient_gradient": 4.0}}}  # fmt: skip
    lines = render_mapping_claims(mapping, ["indoor", "outdoor"])
    assert len(lines) == 3, lines  # header, rule, the one measured claim
    assert lines[0] == "| Claim | Scene | measure | A | B | A / B |"
    assert lines[2].endswith("| 12.00 (`tctr`) | 4.00 (`raw`) | 3.00× |")


def test_gathered_file_round_trips_and_refuses_stale_content(
    grid_file: Path, runs: Path, tmp_path: Path
) -> None:
    grid = load_grid(grid_file)
    gathered = gather(grid, runs)
    path = tmp_path / "fake.runs.json"
    write_gathered(path, gathered)
    assert read_gathered(path, grid) == gathered
    assert render_ablation_report(grid, read_gathered(path, grid), "s") == render_ablation_report(
        grid, gathered, "s"
    )
    data = json.loads(path.read_text())
    data["cells"]["old_row"] = {}
    path.write_text(json.dumps(data))
    with pytest.raises(StageError, match="row old_row is not in grid fake"):
        read_gathered(path, grid)
    path.write_text(json.dumps({**data, "grid": "other"}))
    with pytest.raises(StageError, match="results of grid 'other'"):
        read_gathered(path, grid)
    path.write_text("[1, 2]")
    with pytest.raises(StageError, match="not a gathered ablation file"):
        read_gathered(path, grid)
    with pytest.raises(StageError, match="missing; run"):
        read_gathered(tmp_path / "nope.json", grid)


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (("steps: [depth]", "steps: [depth]\nextra: 1"), "extra: unknown key"),
        (
            ("tctr_lde, overlay: {}", "tctr_lde, overlay: {synth: {seed: 3}}"),
            "row lde: changes synth",
        ),
        (
            ("tctr_lde, overlay: {}", "tctr_lde, overlay: {train: {seed: 3}}"),
            "train.seed is the grid's",
        ),
        (("\noverlay: {}", "\noverlay: {extract: {min_speed: 1}}"), "grid fake: changes extract"),
        (("\noverlay: {}", "\noverlay: {train: {seed: 3}}"), "grid fake: train.seed"),
        (("name: tctr,", "name: base,"), "listed twice"),
        (("better: lde", "better: nope"), "no row nope"),
        (("paper: tctr_lde", "paper: tctr_ld"), "not in"),
        (("steps: [depth]", "steps: [pose]"), "must include depth"),
        (("seeds: [0, 1, 2]", "seeds: []"), "must not be empty"),
    ],
)
def test_bad_grid_files_fail_with_the_key(tmp_path: Path, edit: tuple[str, str], message: str):
    path = tmp_path / "bad.yaml"
    assert edit[0] in GRID
    path.write_text(GRID.replace(edit[0], edit[1], 1))
    with pytest.raises(ParamsError, match=message):
        load_grid(path)


def test_plan_writes_each_cells_params_and_refuses_a_changed_grid(
    grid_file: Path, tmp_path: Path
) -> None:
    out = tmp_path / "runs"
    cells = plan(load_grid(grid_file), BASE_PARAMS, tmp_path / "data", out, ROOT / "pipeline")
    assert len(cells) == 9
    stored = yaml.safe_load((out / "base" / "seed2" / "params.yaml").read_text())
    assert stored["train"]["seed"] == 2 and stored["mapping"]["method"] == "raw"
    base = next(c for c in cells if c.row.name == "base")
    lde = next(c for c in cells if c.row.name == "lde")
    assert base.paths.mapped == out / "base" / "mapped"  # the row's own caches, shared by seeds
    assert lde.paths.mapped == tmp_path / "data" / "mapped"  # the workspace's
    assert (out / "base" / "params.yaml").is_file() and not (out / "lde" / "params.yaml").exists()
    assert base.tag == "fake/base/seed0"
    plan(load_grid(grid_file), BASE_PARAMS, tmp_path / "data", out, ROOT / "pipeline")  # same: ok
    grid_file.write_text(GRID.replace("method: raw", "method: per_frame"))
    with pytest.raises(StageError, match="run with other params"):
        plan(load_grid(grid_file), BASE_PARAMS, tmp_path / "data", out, ROOT / "pipeline")


def test_plan_refuses_an_overlay_params_rejects(grid_file: Path, tmp_path: Path) -> None:
    grid_file.write_text(
        GRID.replace("lde, overlay: {}", "lde, overlay: {mapping: {method: nope}}")
    )
    with pytest.raises(StageError, match=r"mapping\.method"):
        plan(load_grid(grid_file), BASE_PARAMS, tmp_path, tmp_path / "runs", ROOT / "pipeline")
    assert not (tmp_path / "runs").exists()


def test_the_grid_overlay_lies_under_every_row(grid_file: Path, tmp_path: Path) -> None:
    """The grid's overlay reaches every cell, a row's own overlay wins where both set a key, and
    a grid overlay that changes the mapping gives every row its own cache."""
    grid_file.write_text(
        GRID.replace(
            "\noverlay: {}", "\noverlay: {mapping: {n_bins: 20}, train: {epochs: 2}}", 1
        ).replace("overlay: {mapping: {method: raw}}", "overlay: {train: {epochs: 3}}")
    )
    out = tmp_path / "runs"
    cells = plan(load_grid(grid_file), BASE_PARAMS, tmp_path / "data", out, ROOT / "pipeline")
    for cell in cells:
        params = yaml.safe_load(cell.paths.params_file.read_text())
        assert params["mapping"]["n_bins"] == 20
        assert params["train"]["epochs"] == (3 if cell.row.name == "base" else 2)
        assert cell.paths.mapped == out / cell.row.name / "mapped"


def test_the_committed_table3_grid_is_valid_for_params_yaml(tmp_path: Path) -> None:
    grid = load_grid(ROOT / "ablations" / "table3.yaml")
    cells = plan(grid, BASE_PARAMS, tmp_path, tmp_path / "runs", ROOT / "pipeline")
    assert len(cells) == len(grid.rows) * len(grid.seeds) * len(grid.scenes)
    methods = {c.row.name: yaml.safe_load(c.paths.params_file.read_text()) for c in cells}
    assert methods["base"]["mapping"]["method"] == "raw"
    # the default row is params.yaml but for the seed and the session-9 settings the grid ran
    # with, which every row pins (5 epochs, the fixed input)
    default = methods["tctr_lde"]
    pinned = {
        "train": {**BASE_PARAMS["train"], "epochs": 5, "seed": default["train"]["seed"]},
        "model": {**BASE_PARAMS["model"], "input_normalization": "fixed"},
    }
    assert default == {**BASE_PARAMS, **pinned}
    assert all(p["train"]["epochs"] == 5 for p in methods.values())
    assert all(p["model"]["input_normalization"] == "fixed" for p in methods.values())
    assert methods["supervised"]["train"]["mode"] == "supervised"


def test_run_commands_accept_given_codes_and_kill_at_the_timeout(tmp_path: Path) -> None:
    """Exit 75 passes where it is an ok code and fails where not; a command past the timeout is
    killed (its code -SIGKILL) and fails, and ``check=False`` returns the codes instead."""
    py = sys.executable
    quick = {"ok": [py, "-c", "pass"], "stopped": [py, "-c", "raise SystemExit(75)"]}
    assert run_commands(quick, tmp_path, ok_codes=(0, 75)) == {"ok": 0, "stopped": 75}
    with pytest.raises(StageError, match=r"1 step\(s\) failed; see .*stopped\.log"):
        run_commands(quick, tmp_path)
    slow = {"ok": [py, "-c", "print(1)"], "slow": [py, "-c", "import time; time.sleep(30)"]}
    started = time.monotonic()
    with pytest.raises(StageError, match="slow killed at the 2 s limit"):
        run_commands(slow, tmp_path, timeout_s=2.0)
    assert time.monotonic() - started < 20
    codes = run_commands(slow, tmp_path, timeout_s=2.0, check=False)
    assert codes == {"ok": 0, "slow": -signal.SIGKILL}
    assert (tmp_path / "ok.log").read_text() == "1\n"
