"""The Makefile bootstrap works on a fresh Linux machine, not only on one whose pip configuration
already points at a local torch wheel.

The fresh machine is emulated by running the Makefile's own pip commands (``make -n``) with this
machine's package sources removed (``PIP_CONFIG_FILE=/dev/null``, no ``PIP_FIND_LINKS`` /
``PIP_EXTRA_INDEX_URL`` / ``PIP_INDEX_URL`` / ``PIP_CONSTRAINT``), so pip sees only PyPI and the
indexes the Makefile declares, in ``--dry-run --report`` mode (nothing is installed, torch is not
downloaded). Network plumbing (``PIP_CERT``, proxies) is kept: a fresh machine has its own.

Where download.pytorch.org cannot be reached (these machines), a local stand-in index serves the
same wheel file name from this machine's wheel folder; everything else really comes from PyPI.
Those tests skip when PyPI itself cannot be reached.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import shutil
import socket
import subprocess
import sys
from pathlib import Path
from urllib.parse import urlparse

import pytest

ROOT = Path(__file__).resolve().parents[1]
LOCK = ROOT / "requirements.lock"
TORCH_INDEX = "https://download.pytorch.org/whl/cpu"
# This machine's package sources; a fresh machine has none of them.
_LOCAL_PIP_SOURCES = (
    "PIP_FIND_LINKS",
    "PIP_EXTRA_INDEX_URL",
    "PIP_INDEX_URL",
    "PIP_CONSTRAINT",
    "PIP_NO_INDEX",
    "PIP_REQUIRE_VIRTUALENV",
)

# make's own lines ("make: *** ...", "make[1]: *** ..." when run under `make test`)
MAKE_MESSAGE = re.compile(r"^make(\[\d+\])?: ")


def _make() -> str:
    found = shutil.which("make")
    if found is None:
        pytest.skip("make not installed")
    return found


def _make_commands(venv: Path, *overrides: str) -> list[str]:
    """The shell lines ``make venv`` would run for a fresh ``venv`` (``make -n -B``)."""
    out = subprocess.run(
        [_make(), "-n", "-B", "-s", "venv", f"VENV={venv}", *overrides],
        cwd=ROOT,
        capture_output=True,
        text=True,
        check=True,
    )
    return [line for line in out.stdout.splitlines() if line.strip()]


def _pip_lines(commands: list[str], venv: Path) -> list[list[str]]:
    """The ``pip install`` commands, as argv without the venv's python and ``--quiet``."""
    prefix = [f"{venv}/bin/python", "-m", "pip", "install"]
    lines = []
    for line in commands:
        if not line.startswith(" ".join(prefix)):
            continue  # e.g. the interpreter check, a multi-line shell snippet
        argv = shlex.split(line)
        if argv[:4] == prefix:
            lines.append([a for a in argv[4:] if a != "--quiet"])
    return lines


def _lock_pins() -> dict[str, str]:
    pins = {}
    for line in LOCK.read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if line and not line.startswith("-"):
            name, _, version = line.partition("==")
            pins[_canonical(name)] = version
    return pins


def _canonical(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def _reachable(url: str, timeout: float = 5.0) -> bool:
    host = urlparse(url).hostname or ""
    try:
        with socket.create_connection((host, 443), timeout=timeout):
            return True
    except OSError:
        return False


def _fresh_env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in _LOCAL_PIP_SOURCES}
    env["PIP_CONFIG_FILE"] = os.devnull
    env["PIP_DISABLE_PIP_VERSION_CHECK"] = "1"
    return env


def _local_torch_wheel(version: str) -> Path | None:
    """A wheel of ``torch==version`` for this interpreter in this machine's find-links folders."""
    folders = [Path(p) for p in os.environ.get("PIP_FIND_LINKS", "").split() if p]
    folders.append(Path("/opt/wheels"))
    tag = f"cp{sys.version_info.major}{sys.version_info.minor}"
    for folder in folders:
        for wheel in sorted(folder.glob(f"torch-{version}-{tag}-*.whl")):
            return wheel
    return None


def _torch_index_for_test(tmp_path: Path, version: str) -> str:
    """The Makefile's torch index if reachable, else a local stand-in serving the same file."""
    if _reachable(TORCH_INDEX):
        return TORCH_INDEX
    wheel = _local_torch_wheel(version)
    if wheel is None:
        pytest.skip(f"{TORCH_INDEX} unreachable and no local torch-{version} wheel to stand in")
    page = tmp_path / "torch-index" / "torch"
    page.mkdir(parents=True)
    # PEP 503 project page: the wheel's name is what the real index lists for this version
    page.joinpath("index.html").write_text(
        f'<html><body><a href="{wheel.resolve().as_uri()}">{wheel.name}</a></body></html>\n'
    )
    return page.parent.as_uri()


def _dry_run(args: list[str], report: Path, timeout: int = 600) -> subprocess.CompletedProcess:
    pip = [sys.executable, "-m", "pip", "install", "--dry-run", "--ignore-installed", "--quiet"]
    return subprocess.run(
        [*pip, "--report", str(report), *args],
        cwd=ROOT,
        env=_fresh_env(),
        capture_output=True,
        text=True,
        timeout=timeout,
        check=False,
    )


@pytest.fixture
def pypi() -> None:
    if not _reachable("https://pypi.org"):
        pytest.skip("PyPI unreachable: the fresh-machine resolution needs it")


def _fake_python(tmp_path: Path, version: tuple[int, int]) -> Path:
    """An interpreter that reports ``version`` (the Makefile's check reads sys.version_info)."""
    fake = tmp_path / f"python{version[0]}.{version[1]}"
    fake.write_text(
        f"#!{sys.executable}\n"
        "import sys\n"
        "if sys.argv[1:2] != ['-c']:\n"
        "    sys.exit('fake python: only -c CODE is supported')\n"
        "code, sys.executable = sys.argv[2], sys.argv[0]\n"
        "sys.argv = ['-c', *sys.argv[3:]]\n"
        f"sys.version_info = ({version[0]}, {version[1]}, 0, 'final', 0)\n"
        "exec(compile(code, '<string>', 'exec'))\n"
    )
    fake.chmod(0o755)
    return fake


def _venv_errors(venv: Path, python: str | Path) -> list[str]:
    """``make -s venv`` with ``python``: it must fail; its stderr lines other than make's own."""
    out = subprocess.run(
        [_make(), "-s", "venv", f"VENV={venv}", f"PYTHON={python}"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert out.returncode != 0, out.stderr
    return [ln for ln in out.stderr.splitlines() if not MAKE_MESSAGE.match(ln)]


def test_interpreter_is_checked_first_with_one_line(tmp_path: Path) -> None:
    venv = tmp_path / "venv"
    fake = _fake_python(tmp_path, (3, 12))
    errors = _venv_errors(venv, fake)
    assert len(errors) == 1, errors
    assert "needs Python 3.11" in errors[0] and "is 3.12" in errors[0]
    assert not venv.exists(), "nothing may be created before the interpreter check"


def test_missing_interpreter_is_one_line(tmp_path: Path) -> None:
    venv = tmp_path / "venv"
    errors = _venv_errors(venv, "python3.99-not-here")
    assert errors == [
        "error: thermodepth needs Python 3.11; python3.99-not-here not found "
        "(use make PYTHON=python3.11)"
    ]
    assert not venv.exists()


def test_interpreter_version_matches_pyproject() -> None:
    pyproject = (ROOT / "pyproject.toml").read_text()
    makefile = (ROOT / "Makefile").read_text()
    assert 'requires-python = ">=3.11,<3.12"' in pyproject
    assert re.search(r"^PYTHON_VERSION := 3\.11$", makefile, re.M)


def test_torch_alone_is_installed_from_the_declared_index(tmp_path: Path) -> None:
    venv = tmp_path / "venv"
    lines = _pip_lines(_make_commands(venv), venv)
    torch_pin = f"torch=={_lock_pins()['torch']}"
    with_index = [a for a in lines if "--extra-index-url" in a]
    assert len(with_index) == 1, lines
    argv = with_index[0]
    assert argv[argv.index("--extra-index-url") + 1] == TORCH_INDEX
    assert torch_pin in argv and "--no-deps" in argv
    # the whole lock comes after torch, from the default index only
    lock_line = next(a for a in lines if "-r" in a)
    assert lines.index(argv) < lines.index(lock_line)
    # emptied: no index at all (this machine's own pip configuration provides the wheel)
    emptied = _pip_lines(_make_commands(venv, "TORCH_INDEX="), venv)
    assert not [a for a in emptied if "--extra-index-url" in a]


@pytest.mark.slow
def test_lock_resolves_on_a_fresh_machine(tmp_path: Path, pypi: None) -> None:
    """The Makefile's torch step, then its lock step (with torch as the first step found it),
    resolve from PyPI + the declared index to exactly the lock: nothing missing, nothing extra,
    no CUDA packages."""
    venv = tmp_path / "venv"
    pins = _lock_pins()
    torch_step, lock_step = (
        a for a in _pip_lines(_make_commands(venv), venv) if "-r" in a or "--extra-index-url" in a
    )
    index = _torch_index_for_test(tmp_path, pins["torch"])
    torch_step = [index if a == TORCH_INDEX else a for a in torch_step]
    out = _dry_run(torch_step, tmp_path / "torch.json")
    assert out.returncode == 0, out.stderr[-3000:]
    (torch_item,) = json.loads((tmp_path / "torch.json").read_text())["install"]
    assert torch_item["metadata"]["version"] == pins["torch"]
    # step 2 runs with torch installed by step 1: emulate by naming the file step 1 found
    lock = tmp_path / "lock.txt"
    lines = [ln for ln in LOCK.read_text().splitlines() if not ln.startswith("torch==")]
    lock.write_text("\n".join([*lines, f"torch @ {torch_item['download_info']['url']}"]) + "\n")
    lock_step = [str(lock) if a == "requirements.lock" else a for a in lock_step]
    out = _dry_run(lock_step, tmp_path / "lock.json")
    assert out.returncode == 0, out.stderr[-3000:]
    installed = {
        _canonical(i["metadata"]["name"]): i["metadata"]["version"]
        for i in json.loads((tmp_path / "lock.json").read_text())["install"]
    }
    assert installed == pins
    assert not [n for n in installed if n.startswith(("nvidia-", "triton"))]


@pytest.mark.slow
def test_without_the_torch_index_the_lock_does_not_resolve(tmp_path: Path, pypi: None) -> None:
    """What a fresh machine saw before the index was declared: proves the test above can fail."""
    venv = tmp_path / "venv"
    (torch_step,) = (
        a
        for a in _pip_lines(_make_commands(venv, "TORCH_INDEX="), venv)
        if "--no-deps" in a and any(x.startswith("torch==") for x in a)
    )
    out = _dry_run(torch_step, tmp_path / "r.json")
    assert out.returncode != 0
    assert f"No matching distribution found for torch=={_lock_pins()['torch']}" in out.stderr
