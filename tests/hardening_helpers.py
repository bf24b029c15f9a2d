"""Helpers of the hardening tests (test_hardening*.py): run a stage script, a tools/ script or
``thermodepth infer`` in process the way its shell entry point would, hash folder trees, and
fabricate hostile inputs."""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import io
import os
import runpy
import struct
import sys
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from thermodepth.params import Params, load_params

ROOT = Path(__file__).resolve().parents[1]
PIPELINE = ROOT / "pipeline"


@dataclass(frozen=True)
class Outcome:
    """How a command ended: exit code, stderr, and the exception that escaped (a traceback)."""

    code: int
    stderr: str
    escaped: BaseException | None

    @property
    def errors(self) -> list[str]:
        return [ln for ln in self.stderr.splitlines() if ln.startswith("error:")]


def _run_path(
    path: Path, args: tuple[str | Path, ...]
) -> tuple[int, str, str, BaseException | None]:
    """``python PATH ARGS`` in this process: exit code, stdout, stderr, and any exception that
    escaped its ``run_stage`` boundary (code -1; it would print a traceback)."""
    argv, sys.argv = sys.argv, [str(path), *map(str, args)]
    out, err = io.StringIO(), io.StringIO()
    code, escaped = 0, None
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            runpy.run_path(str(path), run_name="__main__")
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else 1
    except BaseException as exc:
        code, escaped = -1, exc
    finally:
        sys.argv = argv
    return code, out.getvalue(), err.getvalue(), escaped


def run_script(script: str, *args: str | Path) -> Outcome:
    """``python pipeline/<script> ARGS`` in this process (``run_stage`` included): exit code,
    stderr, and any exception that escaped the stage boundary (it would print a traceback)."""
    code, _, err, escaped = _run_path(PIPELINE / script, args)
    return Outcome(code, err, escaped)


def run_tool(script: str, *args: str | Path) -> tuple[int, str, str]:
    """``python tools/<script> ARGS`` in this process (its ``run_stage`` boundary included):
    exit code, stdout, stderr. An exception that escapes the boundary is raised here."""
    code, out, err, escaped = _run_path(ROOT / "tools" / script, args)
    if escaped is not None:
        raise escaped
    return code, out, err


def run_infer(*args: str | Path) -> Outcome:
    """``thermodepth infer ARGS`` in this process."""
    from thermodepth.cli import main

    err = io.StringIO()
    code, escaped = 0, None
    try:
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            code = main(["infer", *map(str, args)])
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else 1
    except BaseException as exc:
        code, escaped = -1, exc
    return Outcome(code, err.getvalue(), escaped)


def model_params(height: int = 48, width: int = 64) -> Params:
    """The project's params with a ``height`` × ``width`` model and no ImageNet file."""
    params = load_params(ROOT / "params.yaml")
    return dataclasses.replace(
        params,
        train=dataclasses.replace(params.train, height=height, width=width),
        model=dataclasses.replace(params.model, pretrained_weights=None),
    )


def save_test_checkpoint(
    path: Path, params: Params, seed: int = 0, model: Any = None, **extra: object
) -> Path:
    """A checkpoint of a freshly initialized network (``seed``) with ``params`` stored; ``model``
    saves that network's weights instead (e.g. another architecture than ``params`` says)."""
    import torch

    from thermodepth.checkpoint import save_checkpoint
    from thermodepth.models import DepthPoseNet

    torch.manual_seed(seed)
    return save_checkpoint(
        path,
        model=DepthPoseNet(params.model, load_pretrained=False) if model is None else model,
        optimizer=None,
        epoch=1,
        global_step=1,
        params=params,
        metrics={},
        best={},
        extra=extra or None,
    )


def tree_hash(*roots: Path) -> dict[str, str]:
    """``{path: sha256 | "<dir>" | "<link>"}`` of every entry under ``roots`` (absent: {})."""
    out: dict[str, str] = {}
    for root in roots:
        if not root.exists() and not root.is_symlink():
            continue
        paths = [root] if not root.is_dir() else [root, *sorted(root.rglob("*"))]
        for p in paths:
            if p.is_symlink():
                out[str(p)] = f"<link {os.readlink(p)}>"
            elif p.is_dir():
                out[str(p)] = "<dir>"
            else:
                out[str(p)] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def png_bomb(path: Path, height: int = 40000, width: int = 40000) -> Path:
    """A small, well-formed 16-bit gray PNG whose header claims ``height`` × ``width`` pixels."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        crc = zlib.crc32(kind + data) & 0xFFFFFFFF
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", crc)

    ihdr = struct.pack(">IIBBBBB", width, height, 16, 0, 0, 0, 0)
    idat = zlib.compress(b"\0" * 100_000, 9)
    path.write_bytes(
        b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", idat) + chunk(b"IEND", b"")
    )
    return path


def alias_bomb(levels: int) -> str:
    """A one-line YAML flow value that expands to 10**levels strings ("billion laughs"): each
    level defines its anchor once and refers to the level below ten times."""
    value = "&a0 [" + ", ".join(["lol"] * 10) + "]"
    for i in range(1, levels + 1):
        value = f"&a{i} [{value}, " + ", ".join([f"*a{i - 1}"] * 9) + "]"
    return value


def set_param(params_text: str, section: str, key: str, value: str) -> str:
    """``params.yaml`` text with ``section.key`` set to the YAML ``value`` (first match)."""
    out, in_section, done = [], False, False
    for line in params_text.splitlines():
        if line and not line[0].isspace() and not line.startswith("#"):
            in_section = line.split(":", 1)[0] == section
        elif in_section and not done and line.strip().startswith(f"{key}:"):
            indent = line[: len(line) - len(line.lstrip())]
            line, done = f"{indent}{key}: {value}", True
        out.append(line)
    if not done:
        raise KeyError(f"{section}.{key} not in params.yaml")
    return "\n".join(out) + "\n"
