"""tools/: helper scripts that are no pipeline stage (``tools/apply_profile.py``)."""

from __future__ import annotations

import os
import shlex
import subprocess
import sys
from pathlib import Path

import yaml

from thermodepth.config import apply_overlay, load_yaml_file
from thermodepth.params import load_params

ROOT = Path(__file__).resolve().parents[1]


def _apply_profile(*args: str) -> subprocess.CompletedProcess:
    env = os.environ | {"PYTHONPATH": str(ROOT / "src")}
    return subprocess.run(
        [sys.executable, str(ROOT / "tools" / "apply_profile.py"), *args],
        cwd=ROOT, env=env, capture_output=True, text=True, check=False,
    )  # fmt: skip


def test_apply_profile_writes_the_validated_merge(tmp_path: Path) -> None:
    out = tmp_path / "params.tiny.yaml"
    proc = _apply_profile("profiles/tiny.yaml", "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    base = load_yaml_file(ROOT / "params.yaml", "params file")
    tiny = load_yaml_file(ROOT / "profiles" / "tiny.yaml", "profile")
    assert yaml.safe_load(out.read_text()) == apply_overlay(base, tiny)
    assert load_params(out).train.epochs == tiny["train"]["epochs"]


def test_apply_profile_exp_args_name_every_profile_key() -> None:
    proc = _apply_profile("profiles/tiny.yaml", "--exp-args")
    assert proc.returncode == 0, proc.stderr
    words = shlex.split(proc.stdout)
    assert words[0::2] == ["-S"] * (len(words) // 2)
    assert "train.epochs=2" in words[1::2] and "mapping.interval=2" in words[1::2]


def test_apply_profile_refuses_an_unknown_key(tmp_path: Path) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("train:\n  epochz: 3\n")
    out = tmp_path / "out.yaml"
    proc = _apply_profile(str(bad), "--out", str(out))
    assert proc.returncode == 1 and "epochz" in proc.stderr
    assert not out.exists()
