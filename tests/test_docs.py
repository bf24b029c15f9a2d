"""Documentation claims checked against the code they describe."""

from __future__ import annotations

import re
from pathlib import Path

import yaml

from thermodepth import config

ROOT = Path(__file__).resolve().parents[1]
# a switch table row: | `section.key` ... | ... `value` (default) ... |  (or a bare value, e.g. 0.1)
_ROW = re.compile(r"^\| `(?P<key>[a-z_]+\.[a-z_.]+)`[^|]*\| (?P<values>.*?) \|")
_DEFAULT = re.compile(r"`?(?P<value>[^`\s|\\]+)`? \(default\)")


def _documented_defaults(text: str) -> dict[str, str]:
    """``{switch key: the value its row marks "(default)"}`` of a Markdown switch table."""
    found = {}
    for line in text.splitlines():
        row = _ROW.match(line)
        if row is None:
            continue
        default = _DEFAULT.search(row["values"])
        if default is not None:
            found[row["key"]] = default["value"]
    return found


def test_upstream_doc_marks_the_defaults_params_yaml_has() -> None:
    """docs/upstream.md marks one value per switch "(default)": it must be params.yaml's."""
    params = config.flatten(yaml.safe_load((ROOT / "params.yaml").read_text()))
    documented = _documented_defaults((ROOT / "docs" / "upstream.md").read_text())
    assert len(documented) >= 15, documented  # the parser still finds the switch tables
    wrong = {
        key: (value, params[key])
        for key, value in documented.items()
        if str(params[key]) != value and yaml.safe_load(value) != params[key]
    }
    assert not wrong, f"docs/upstream.md (default) differs from params.yaml: {wrong}"


def test_documented_defaults_reads_the_marked_value_of_each_row() -> None:
    text = (
        "| switch | values |\n"
        "| `loss.smoothness` | `target_disparity` \\| `all_depth` (default) | x | y |\n"
        "| `loss.lambda_sm` (value, not a new key) | 0.01 (default) | x |\n"
        "| `loss.mean_over` | `valid_points` \\| `masked_points` | no marker |\n"
    )
    assert _documented_defaults(text) == {"loss.smoothness": "all_depth", "loss.lambda_sm": "0.01"}
