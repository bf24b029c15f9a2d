"""Typed params: params.yaml loads; unknown, missing and mistyped keys are one clear error."""

from __future__ import annotations

import dataclasses
import re
import shutil
from pathlib import Path
from typing import Literal

import pytest
import yaml

from thermodepth.config import ParamsError, flatten, from_mapping, to_dict
from thermodepth.params import Params, load_params, params_from_dict

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def raw_params() -> dict:
    return yaml.safe_load((ROOT / "params.yaml").read_text())


def _write(tmp_path: Path, data: dict) -> Path:
    path = tmp_path / "params.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def test_project_params_load_and_roundtrip() -> None:
    params = load_params(ROOT / "params.yaml")
    assert isinstance(params, Params)
    # to_dict -> from_mapping is the checkpoint round trip.
    again = params_from_dict(to_dict(params))
    assert again == params


def test_every_params_key_is_commented() -> None:
    """params.yaml documents every key (a trailing or preceding comment)."""
    lines = (ROOT / "params.yaml").read_text().splitlines()
    undocumented = []
    for i, line in enumerate(lines):
        m = re.match(r"^(\s*)([A-Za-z_][\w]*):", line)
        if not m:
            continue
        previous = lines[i - 1].strip() if i else ""
        if "#" not in line and not previous.startswith("#"):
            # nested mapping entries (e.g. clip_limit.indoor) are documented by their parent
            indent = len(m.group(1))
            parent = next(
                (
                    lines[j]
                    for j in range(i - 1, -1, -1)
                    if lines[j].strip() and len(lines[j]) - len(lines[j].lstrip()) < indent
                ),
                "",
            )
            if indent <= 2 or "#" not in parent:
                undocumented.append(line.strip())
    assert not undocumented, f"params.yaml keys without a comment: {undocumented}"


def test_unknown_key_is_an_error_naming_key_and_file(tmp_path: Path, raw_params: dict) -> None:
    raw_params["train"]["learning_rate"] = 0.1  # typo of lr
    path = _write(tmp_path, raw_params)
    with pytest.raises(ParamsError, match=r"params\.yaml: \.?train\.learning_rate: unknown key"):
        load_params(path)


def test_unknown_section_is_an_error(tmp_path: Path, raw_params: dict) -> None:
    raw_params["trian"] = {}
    with pytest.raises(ParamsError, match=r"trian: unknown key"):
        load_params(_write(tmp_path, raw_params))


def test_missing_key_is_an_error(tmp_path: Path, raw_params: dict) -> None:
    del raw_params["mapping"]["n_bins"]
    with pytest.raises(ParamsError, match=r"mapping\.n_bins: missing key"):
        load_params(_write(tmp_path, raw_params))


@pytest.mark.parametrize(
    ("section", "key", "value", "expected"),
    [
        ("mapping", "n_bins", "thirty", "expected an integer"),
        ("mapping", "n_bins", 30.5, "expected an integer"),
        ("train", "flip", "yes", "expected a boolean"),
        ("train", "lr", "fast", "expected a number"),
        ("model", "encoder", "vgg16", "must be one of"),
        ("model", "alignment_levels", "deep", "expected an integer or 'auto', got 'deep'"),
        ("model", "alignment_levels", 2.5, "expected an integer or 'auto', got 2.5"),
        ("model", "pretrained_weights", 3, "expected a string or null, got 3"),
    ],
)
def test_wrong_type_is_an_error(
    tmp_path: Path, raw_params: dict, section: str, key: str, value: object, expected: str
) -> None:
    raw_params[section][key] = value
    with pytest.raises(ParamsError, match=rf"{section}\.{key}: {expected}"):
        load_params(_write(tmp_path, raw_params))


def test_missing_file_and_bad_yaml(tmp_path: Path) -> None:
    with pytest.raises(ParamsError, match="file not found"):
        load_params(tmp_path / "nope.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("train: [unclosed\n")
    with pytest.raises(ParamsError, match="not valid YAML"):
        load_params(bad)


@dataclasses.dataclass(frozen=True)
class Inner:
    a: tuple[float, float]
    b: dict[str, int]


@dataclasses.dataclass(frozen=True)
class Outer:
    inner: Inner
    maybe: str | None
    mode: Literal["x", "y"]
    items: list[int]


def test_converter_nested_types() -> None:
    obj = from_mapping(
        Outer,
        {"inner": {"a": [1, 2.5], "b": {"k": 3}}, "maybe": None, "mode": "y", "items": [1, 2]},
        source="f.yaml",
        prefix="s",
    )
    assert obj.inner.a == (1.0, 2.5) and isinstance(obj.inner.a[0], float)
    assert obj.inner.b == {"k": 3} and obj.maybe is None and obj.items == [1, 2]
    with pytest.raises(ParamsError, match=r"f\.yaml: s\.inner\.a: expected a list of 2 items"):
        from_mapping(
            Outer,
            {"inner": {"a": [1], "b": {}}, "maybe": None, "mode": "x", "items": []},
            source="f.yaml",
            prefix="s",
        )
    with pytest.raises(ParamsError, match=r"s\.items\[1\]: expected an integer"):
        from_mapping(
            Outer,
            {"inner": {"a": [1, 2], "b": {}}, "maybe": "m", "mode": "x", "items": [1, "2"]},
            source="f.yaml",
            prefix="s",
        )
    assert flatten(to_dict(obj)) == {
        "inner.a": [1.0, 2.5],
        "inner.b.k": 3,
        "maybe": None,
        "mode": "y",
        "items": [1, 2],
    }


def test_range_validation_reports_section(tmp_path: Path, raw_params: dict) -> None:
    raw_params["train"]["batch_size"] = 0
    with pytest.raises(ParamsError, match=r"train: batch_size must be > 0"):
        load_params(_write(tmp_path, raw_params))


@pytest.mark.parametrize(
    ("section", "key", "table", "message"),
    [
        ("eval", "max_depth", {"indoor": 10.0, "outdoor": 80.0, "forest": 5.0}, "unknown scene"),
        ("eval", "max_depth", {"indoor": 10.0}, "missing scene type 'outdoor'"),
        ("mapping", "clip_limit", {"indoor": 3.0, "outdoor": 2.0, "sky": 1.0}, "unknown scene"),
        ("mapping", "clip_limit", {"indoor": 0.0, "outdoor": 2.0}, r"clip_limit\.indoor must"),
        ("synth", "depth_range", {"outdoor": 100.0}, "missing scene type 'indoor'"),
    ],
)
def test_per_scene_tables_need_exactly_the_scene_types(
    tmp_path: Path, raw_params: dict, section: str, key: str, table: dict, message: str
) -> None:
    raw_params[section][key] = table
    with pytest.raises(ParamsError, match=rf"{section}: {key}.*{message}|{section}: {message}"):
        load_params(_write(tmp_path, raw_params))


def test_alignment_levels_take_a_count_or_auto(tmp_path: Path, raw_params: dict) -> None:
    raw_params["model"]["alignment_levels"] = "auto"
    assert load_params(_write(tmp_path, raw_params)).model.alignment_levels == "auto"
    raw_params["model"]["alignment_levels"] = 0
    with pytest.raises(ParamsError, match=r"alignment_levels must be an integer >= 1 or auto"):
        load_params(_write(tmp_path, raw_params))
    model = load_params(ROOT / "params.yaml").model
    for bad in ("deep", True, 2.5):  # built in Python, past the loader's type check
        with pytest.raises(ValueError, match=r"alignment_levels must be an integer >= 1 or auto"):
            dataclasses.replace(model, alignment_levels=bad)


def test_train_threads_must_be_positive(tmp_path: Path, raw_params: dict) -> None:
    raw_params["train"]["threads"] = 0
    with pytest.raises(ParamsError, match=r"train: threads must be > 0"):
        load_params(_write(tmp_path, raw_params))


@pytest.mark.parametrize("profile", sorted(p.name for p in (ROOT / "profiles").glob("*.yaml")))
def test_profile_as_exp_run_args_gives_the_merged_params(tmp_path: Path, profile: str) -> None:
    """`dvc exp run -S ...` from set_param_args, applied by DVC's own override code, yields the
    same params.yaml content as apply_overlay (the profile as an experiment)."""
    from dvc.utils.hydra import apply_overrides

    from thermodepth.config import apply_overlay, set_param_args

    base = yaml.safe_load((ROOT / "params.yaml").read_text())
    overlay = yaml.safe_load((ROOT / "profiles" / profile).read_text())
    target = tmp_path / "params.yaml"
    shutil.copy(ROOT / "params.yaml", target)
    args = set_param_args(overlay)
    assert args[::2] == ["-S"] * (len(args) // 2)
    apply_overrides(target, args[1::2])
    assert yaml.safe_load(target.read_text()) == apply_overlay(base, overlay)


def test_exp_run_args_quote_what_the_grammar_would_misread(tmp_path: Path) -> None:
    from dvc.utils.hydra import apply_overrides

    from thermodepth.config import set_param_args

    values = {"a": "has space: and, comma", "b": "true", "c": None, "d": [1, 2.5], "e": "x/y.pth"}
    target = tmp_path / "p.yaml"
    target.write_text(yaml.safe_dump({"s": dict.fromkeys(values, 0)}))
    apply_overrides(target, set_param_args({"s": values})[1::2])
    assert yaml.safe_load(target.read_text()) == {"s": values}
