"""train.cpu_kernels: the portable setting reaches ATen and MKL, is refused where it comes too late,
and native releases it (thermodepth.cpu_kernels). Each case runs in a fresh interpreter: the
libraries read their setting once per process, and the test processes pin it themselves
(tests/conftest.py)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from thermodepth.cpu_kernels import PORTABLE_ENV, apply_cpu_kernels, mkl_branch

HAS_AVX2 = "avx2" in (Path("/proc/cpuinfo").read_text() if Path("/proc/cpuinfo").exists() else "")
needs_avx2 = pytest.mark.skipif(not HAS_AVX2, reason="the portable kernels need AVX2")


def _fresh(code: str, **env: str) -> subprocess.CompletedProcess[str]:
    """``code`` in a new interpreter whose environment has none of the pinned variables but
    ``env``."""
    clean = {k: v for k, v in os.environ.items() if k not in PORTABLE_ENV}
    return subprocess.run(
        [sys.executable, "-c", code], env={**clean, **env}, capture_output=True, text=True
    )


PROBE = """
import json, os, torch
from thermodepth.cpu_kernels import apply_cpu_kernels, cpu_kind, mkl_branch, PORTABLE_ENV
{before}
apply_cpu_kernels({setting!r})
print(json.dumps({{"capability": torch.backends.cpu.get_cpu_capability(), "mkl": mkl_branch(),
    "kind": cpu_kind(), "env": {{k: os.environ.get(k) for k in PORTABLE_ENV}}}}))
"""


@needs_avx2
def test_portable_pins_aten_and_mkl_before_the_first_computation() -> None:
    """Applied first, after torch and thermodepth are imported (as in a stage): ATen runs its
    AVX2 kernels and MKL its COMPATIBLE branch, whatever the CPU offers beyond AVX2, and the
    environment carries the setting to the processes the stage starts."""
    done = _fresh(PROBE.format(before="", setting="portable"))
    assert done.returncode == 0, done.stderr
    found = json.loads(done.stdout)
    assert found["capability"] == "AVX2"
    assert found["mkl"] in (None, 3)  # None: a torch build without MKL
    assert found["env"] == dict(PORTABLE_ENV)
    assert found["kind"] == "portable"


def test_native_leaves_the_libraries_their_choice_and_releases_the_environment() -> None:
    """native on a process started with the pinned variables: the children it starts from now
    on get none of them (this process keeps what it started with), and its kind is the
    instruction set, not "portable"."""
    done = _fresh(PROBE.format(before="", setting="native"), **PORTABLE_ENV)
    assert done.returncode == 0, done.stderr
    found = json.loads(done.stdout)
    assert found["env"] == {k: None for k in PORTABLE_ENV}
    assert found["kind"] == found["capability"]


def test_portable_after_aten_chose_other_kernels_is_refused() -> None:
    """A process whose ATen kernels are already fixed at another level (here: its start-up
    environment asked for the scalar ones, and a tensor was computed) cannot become portable;
    the error says so instead of training with kernels the record would misname."""
    before = "x = torch.randn(64) * 2 + 1"
    done = _fresh(PROBE.format(before=before, setting="portable"), ATEN_CPU_CAPABILITY="default")
    assert done.returncode != 0
    assert "PyTorch runs DEFAULT kernels, not AVX2" in done.stderr


@needs_avx2
@pytest.mark.skipif(mkl_branch() is None, reason="this torch build has no MKL")
def test_portable_after_mkl_was_used_is_refused() -> None:
    """MKL fixes its branch at its first call (a matrix product): portable after it would leave
    MKL on its automatic branch, so it is refused."""
    before = "y = torch.randn(64, 64) @ torch.randn(64, 64)"
    done = _fresh(PROBE.format(before=before, setting="portable"))
    assert done.returncode != 0
    assert "MKL was used before apply_cpu_kernels was called" in done.stderr


def test_an_unknown_setting_is_an_error() -> None:
    with pytest.raises(ValueError, match="expected 'portable' or 'native'"):
        apply_cpu_kernels("fast")  # type: ignore[arg-type]
