"""tools/: helper scripts that are no pipeline stage (``tools/apply_profile.py``)."""

from __future__ import annotations

import os
import shlex
import subprocess
import sys
from pathlib import Path

import yaml

from hardening_helpers import run_tool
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


# The official ThermalMonoDepth training signal, written down by hand from its code (train.py,
# common/loss/loss_functions.py, common/models/DispPoseResNet.py, the resnet18 training scripts).
UPSTREAM_VALUES = {
    "loss": {
        "image_normalization": "upstream",
        "out_of_view": "zero",
        "padding_mode": "zeros",
        "smoothness": "all_depth",
        "lambda_sm": 0.01,
        "lambda_gc": 0.5,
        "mean_over": "masked_points",
        "static_mask_ssim": "always",
        "with_ssim": True,
        "with_mask": True,
        "with_auto_mask": True,
        "num_scales": 1,
    },
    "model": {
        "pose_net": "concat_squeeze",
        "pose_scale": 0.01,
        "pose_inputs": "both_orders",
        "pose_prior": "none",
        "pose_input_scale": 1,
        "encoder_bn_updates": "upstream",
        "input_normalization": "fixed",
        "input_units": "counts14",
    },
    "train": {"loss_image_order": "augment_then_map", "lr": 1.0e-4, "pose_lr_scale": 1.0},
}


def test_upstream_profile_selects_the_official_value_of_every_switch() -> None:
    """Whatever the defaults are, params.yaml + profiles/upstream.yaml is the official recipe."""
    base = load_yaml_file(ROOT / "params.yaml", "params file")
    overlay = load_yaml_file(ROOT / "profiles" / "upstream.yaml", "profile")
    merged = apply_overlay(base, overlay)
    wrong = {
        f"{section}.{key}": (merged[section][key], value)
        for section, keys in UPSTREAM_VALUES.items()
        for key, value in keys.items()
        if merged[section][key] != value
    }
    assert not wrong, f"profiles/upstream.yaml leaves these off the official value: {wrong}"


def test_sensor_variant_rerenders_only_the_test_frames(tmp_path: Path) -> None:
    """tools/sensor_variant.py on a small synthetic dataset: flir14 (the default response)
    reproduces the processed test frames bit for bit, tlinear16 changes them into centi-kelvin,
    and everything else (GT, training sequences, split lists) is the source's own files."""
    import dataclasses

    import numpy as np

    from thermodepth.config import to_dict
    from thermodepth.data.extract import extract
    from thermodepth.data.processed import load_sequence
    from thermodepth.synth import write_dataset

    base = load_params(ROOT / "params.yaml")
    synth = dataclasses.replace(
        base.synth, height=32, width=40, frames_per_sequence={"indoor": 8, "outdoor": 8},
        fps=5.0, num_val_sequences=1, workers=1,
    )  # fmt: skip
    ext = dataclasses.replace(
        base.extract, raw_root=str(tmp_path / "raw"), height=32, width=40, workers=1
    )
    params = dataclasses.replace(base, synth=synth, extract=ext)
    params_file = tmp_path / "params.yaml"
    params_file.write_text(yaml.safe_dump(to_dict(params)))
    write_dataset(tmp_path / "raw", synth)
    processed = tmp_path / "processed"
    extract(tmp_path / "raw", processed, ext)

    same, ck = tmp_path / "flir14", tmp_path / "tlinear16"
    for out, sensor in ((same, "flir14"), (ck, "tlinear16")):
        code, _, err = run_tool(
            "sensor_variant.py", processed, out, "--sensor", sensor, "--params", params_file
        )
        assert code == 0, err
    test_seq = "indoor_robust_dark"
    src, a, b = (load_sequence(r, test_seq) for r in (processed, same, ck))
    assert src.stems == a.stems == b.stems
    for i in range(len(src)):
        assert np.array_equal(a.read_thermal(i), src.read_thermal(i))  # bit for bit
        assert np.array_equal(b.read_depth(i), src.read_depth(i))  # the same GT
        assert 27000 < np.median(b.read_thermal(i)) < 31000  # 0.01 K, not 14-bit counts
    # a training sequence and the split lists are the source's files (hard links or copies)
    for rel in ("train_indoor.txt", "indoor_robust_global/Thermal/000001.png"):
        assert (ck / rel).read_bytes() == (processed / rel).read_bytes()
    # other synth params than the processed root was made with: refused, one line
    wrong = tmp_path / "wrong.yaml"
    other = dataclasses.replace(params, synth=dataclasses.replace(synth, seed=1))
    wrong.write_text(yaml.safe_dump(to_dict(other)))
    code, _, err = run_tool(
        "sensor_variant.py", processed, tmp_path / "x", "--sensor", "lepton14", "--params", wrong
    )
    assert code == 1 and "trajectory rendered from these params differs" in err
    assert not (tmp_path / "x").exists()
