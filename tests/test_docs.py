"""Documentation claims checked against the code they describe."""

from __future__ import annotations

import re
from pathlib import Path

import yaml

from thermodepth import config

ROOT = Path(__file__).resolve().parents[1]
# a switch table row: | `section.key` ... | values ... | ...
_ROW = re.compile(r"^\| `(?P<key>[a-z_][a-z0-9_]*(?:\.[a-z0-9_]+)+)`[^|]*\| (?P<values>.*?) \|")
# the default a values cell marks: "(default 1)", "`x` (default, ...)", "0.01 (default)"
_INSIDE = re.compile(r"\(default (?P<value>[\w.+-]+)\)")
_MARKED = re.compile(r"(?:`(?P<quoted>[^`]+)`|(?P<bare>[\w.+-]+)) \(default\b[^)]*\)")


def _documented_defaults(text: str) -> dict[str, str]:
    """``{switch key: the default its row names}`` of Markdown switch tables: the value marked
    "(default ...)" in the values cell, or the cell itself in tables whose second column is
    headed "default"."""
    found: dict[str, str] = {}
    default_column = False
    for line in text.splitlines():
        if line.startswith("| switch |"):
            default_column = line.split("|")[2].strip() == "default"
            continue
        row = _ROW.match(line)
        if row is None:
            continue
        values = row["values"]
        if default_column:
            found[row["key"]] = values.strip("` ")
        elif (inside := _INSIDE.search(values)) is not None:
            found[row["key"]] = inside["value"]
        elif (marked := _MARKED.search(values)) is not None:
            found[row["key"]] = marked["quoted"] or marked["bare"]
    return found


def test_upstream_doc_names_the_defaults_params_yaml_has() -> None:
    """docs/upstream.md names one default per switch: it must be params.yaml's."""
    params = config.flatten(yaml.safe_load((ROOT / "params.yaml").read_text()))
    documented = _documented_defaults((ROOT / "docs" / "upstream.md").read_text())
    assert len(documented) >= 20, documented  # the parser still finds the switch tables
    unknown = sorted(set(documented) - set(params))
    assert not unknown, f"docs/upstream.md documents keys params.yaml does not have: {unknown}"
    wrong = {
        key: (value, params[key])
        for key, value in documented.items()
        if str(params[key]) != value and yaml.safe_load(value) != params[key]
    }
    assert not wrong, f"docs/upstream.md's defaults differ from params.yaml: {wrong}"


def test_documented_defaults_reads_every_way_a_row_names_its_default() -> None:
    text = (
        "| switch | values | ours |\n"
        "| `loss.smoothness` | `target_disparity` \\| `all_depth` (default) | x | y |\n"
        "| `loss.lambda_sm` (value, not a new key) | 0.01 (default) \\| 0.1 (paper) | x |\n"
        "| `model.scale_2` | `1` (default, upstream) \\| `2` | x |\n"
        "| `train.threads` | integer ≥ 1 (default 1) | x |\n"
        "| `model.norm` | `fixed` \\| `robust` (default since session 10) | x |\n"
        "| `loss.mean_over` | `valid_points` \\| `masked_points` | no mark |\n"
        "\n"
        "| switch | default | upstream code |\n"
        "| `model.pose_scale` | `0.03` | `0.01` |\n"
    )
    assert _documented_defaults(text) == {
        "loss.smoothness": "all_depth",
        "loss.lambda_sm": "0.01",
        "model.scale_2": "1",
        "train.threads": "1",
        "model.norm": "robust",
        "model.pose_scale": "0.03",
    }
