"""How `make test` runs the suite: two pytest-xdist workers, each test file whole on one worker,
the longest files first (tests/conftest.py)."""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path
from types import SimpleNamespace

import pytest

from conftest import LONGEST_FILES_FIRST, pytest_collection_modifyitems

ROOT = Path(__file__).resolve().parents[1]


def test_longest_files_are_test_files_of_this_suite() -> None:
    """A renamed or removed file would silently drop out of the ordering."""
    assert len(set(LONGEST_FILES_FIRST)) == len(LONGEST_FILES_FIRST)
    for name in LONGEST_FILES_FIRST:
        assert (ROOT / "tests" / name).is_file(), name


def test_longest_files_move_to_the_front_and_each_file_keeps_its_order() -> None:
    names = ["a.py::1", "test_training.py::1", "b.py::1", "test_pipeline_e2e.py::1",
             "test_training.py::2", "a.py::2", "test_pipeline_e2e.py::2"]  # fmt: skip
    items = [SimpleNamespace(path=Path("tests") / n.split("::")[0], name=n) for n in names]
    pytest_collection_modifyitems(items)  # type: ignore[arg-type]
    order = [i.name for i in items]
    first = [n for n in LONGEST_FILES_FIRST if n in {"test_pipeline_e2e.py", "test_training.py"}]
    expected = [n for f in first for n in names if n.startswith(f + "::")]
    expected += [n for n in names if n not in expected]
    assert order == expected, order


def _pytest_line(*overrides: str) -> str:
    make = shutil.which("make")
    if make is None:
        pytest.skip("make not installed")
    # without the calling make's settings: under `make test TEST_WORKERS=0` the override is in
    # this process's environment and MAKEFLAGS, and would reach this make too
    calling = {"MAKEFLAGS", "MFLAGS", "MAKELEVEL", "TEST_WORKERS"}
    env = {k: v for k, v in os.environ.items() if k not in calling}
    out = subprocess.run(
        [make, "-n", "-s", "test", *overrides],
        cwd=ROOT, env=env, capture_output=True, text=True, check=True,
    ).stdout  # fmt: skip
    return next(ln for ln in out.splitlines() if " -m pytest" in ln)


def test_make_test_runs_whole_files_on_two_workers() -> None:
    line = _pytest_line()
    # loadfile: a file's module fixtures (trained runs, a repro'd project) are built once;
    # no reorder: the workers take the files in conftest's order, the longest first
    assert line.endswith("-m pytest -q -n 2 --dist loadfile --no-loadscope-reorder"), line
    assert _pytest_line("TEST_WORKERS=4").endswith("-n 4 --dist loadfile --no-loadscope-reorder")
    assert _pytest_line("TEST_WORKERS=0").rstrip().endswith("-m pytest -q")
