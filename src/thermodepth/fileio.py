"""Atomic writes and the guard rails around them: a stage that is interrupted leaves either the
old output or none, never a half-written file or folder that DVC or a later stage could take for a
finished one; and no writer ever replaces or writes into data it did not produce.

Guarantees (docs/architecture.md, "Guarantees"):

* :func:`check_disjoint`: an output that equals, contains or lies inside an input is refused
  before anything is written (``pipeline/extract.py data/processed data/raw`` and the like).
* :func:`atomic_dir` replaces a directory only if it is empty or holds a previous output of the
  same writer, recognized by the marker file :data:`OUTPUT_MARKER` every writer leaves in its
  outputs. A folder of the user's (a raw dataset, a home directory) is never swapped away.
* Temporary siblings carry the writing process's id; one left behind by a killed process (kill -9)
  is removed the next time the same output is written.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import hashlib
import json
import os
import re
import shutil
import tempfile
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

# Left in every directory written by atomic_dir: ``<writer>`` on one line (e.g. "extract").
OUTPUT_MARKER = ".thermodepth-output"
# Below this much free space, a short write without an errno is reported as a full disk.
_LOW_SPACE_BYTES = 16 * 2**20


def _default_mode(directory: bool) -> int:
    """Permissions a plain open()/mkdir() would give (mkstemp/mkdtemp use 0600/0700)."""
    umask = os.umask(0)
    os.umask(umask)
    return (0o777 if directory else 0o666) & ~umask


def _real(path: Path) -> Path:
    return Path(os.path.realpath(path))


def check_disjoint(outputs: Iterable[str | Path], inputs: Iterable[str | Path | None]) -> None:
    """Refuse (``ValueError``, one line) when an output equals, contains or lies in an input.

    Paths are compared after resolving symbolic links, so ``out -> raw`` is caught too. Call it
    before anything is written: then a refusal leaves every file as it was.

    Example:
        >>> check_disjoint(["data/processed"], ["data/processed/raw"])
        Traceback (most recent call last):
        ...
        ValueError: data/processed: the output contains the input data/processed/raw; ...
    """
    ins = [Path(p) for p in inputs if p is not None]
    for out in map(Path, outputs):
        ro = _real(out)
        for inp in ins:
            ri = _real(inp)
            if ro == ri:
                relation = "is"
            elif ri.is_relative_to(ro):
                relation = "contains"
            elif ro.is_relative_to(ri):
                relation = "lies inside"
            else:
                continue
            raise ValueError(
                f"{out}: the output {relation} the input {inp}; writing it would destroy the "
                "input, choose another output path"
            )


def _ensure_parent(path: Path) -> list[Path]:
    """Create ``path.parent`` or fail with one line when a file stands in the way; returns the
    folders it created (outermost last), so that a failed write can remove them again."""
    created: list[Path] = []
    for anc in (path.parent, *path.parent.parents):
        if anc.exists():
            if not anc.is_dir():
                raise ValueError(f"{anc}: is a file, not a directory (cannot create {path})")
            break
        created.append(anc)
    path.parent.mkdir(parents=True, exist_ok=True)
    return created


def _remove_created(created: list[Path]) -> None:
    """Undo :func:`_ensure_parent` after a failure (only folders that are still empty)."""
    for d in created:
        try:
            d.rmdir()
        except OSError:
            return


def _short_write(err: OSError, path: Path) -> OSError:
    """An OSError with the cause spelled out: writers that see a short write (``5120 requested
    and 992 written``) raise it without errno; on a nearly full disk, say so."""
    if err.errno is None:
        try:
            free = shutil.disk_usage(path.parent).free
        except OSError:
            free = None
        if free is not None and free < _LOW_SPACE_BYTES:
            return OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))
        return OSError(errno.EIO, f"write failed ({err})", str(path))
    if err.filename is None:
        return OSError(err.errno, err.strerror, str(path))
    return err


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _clean_stale_siblings(path: Path) -> None:
    """Remove ``.<name>.<pid>.*.tmp`` / ``.<name>.old-<pid>`` siblings of dead processes (and the
    pid-less ``.<name>.XXXXXXXX.tmp`` of older versions)."""
    name = re.escape(path.name)
    ours = re.compile(rf"^\.{name}\.(?:(\d+)\.[A-Za-z0-9_]+\.tmp|old-(\d+))$")
    legacy = re.compile(rf"^\.{name}\.[a-z0-9_]{{8}}\.tmp$")
    if not path.parent.is_dir():
        return
    for sib in path.parent.iterdir():
        m = ours.match(sib.name)
        stale = (m is not None and not _pid_alive(int(m.group(1) or m.group(2)))) or (
            m is None and legacy.match(sib.name) is not None
        )
        if stale and not sib.is_symlink():
            if sib.is_dir():
                shutil.rmtree(sib, ignore_errors=True)
            else:
                sib.unlink(missing_ok=True)


def read_marker(directory: Path) -> str | None:
    """The writer named by ``<directory>/.thermodepth-output``, or None."""
    try:
        return (directory / OUTPUT_MARKER).read_text().strip() or None
    except (OSError, UnicodeDecodeError):
        return None


def check_replaceable(path: str | Path, writer: str) -> None:
    """Refuse (``ValueError``) unless ``path`` is absent, an empty directory, or a previous output
    of ``writer`` (its marker file says so). Called before work starts and again at the swap."""
    path = Path(path)
    if path.is_symlink() or (path.exists() and not path.is_dir()):
        raise ValueError(f"{path}: exists and is not a directory; refusing to replace it")
    if not path.exists():
        return
    owner = read_marker(path)
    if owner == writer or not any(path.iterdir()):
        return
    found = f"an output of '{owner}'" if owner else "files this stage did not write"
    raise ValueError(
        f"{path}: holds {found} (no {OUTPUT_MARKER} of '{writer}'); refusing to replace it — "
        "choose an empty or new output folder, or remove it yourself"
    )


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary file path next to ``path``; on success it is renamed onto ``path``.

    OS errors are re-raised naming ``path`` (a short write on a full disk as ENOSPC).

    Example:
        >>> with atomic_path("out.npy") as tmp:  # doctest: +SKIP
        ...     np.save(tmp, array)
    """
    path = Path(path)
    if path.is_dir():
        raise ValueError(f"{path}: is a directory, expected a file path")
    created = _ensure_parent(path)
    done = False
    try:
        fd, name = tempfile.mkstemp(
            prefix=f".{path.name}.{os.getpid()}.", suffix=".tmp", dir=path.parent
        )
        os.close(fd)
    except OSError as err:
        _remove_created(created)
        raise _short_write(err, path) from None
    tmp = Path(name)
    try:
        os.chmod(tmp, _default_mode(directory=False))
        try:
            yield tmp
            os.replace(tmp, path)
            done = True
        except OSError as err:
            raise _short_write(err, path) from None
    finally:
        tmp.unlink(missing_ok=True)
        if not done:
            _remove_created(created)


@contextlib.contextmanager
def atomic_dir(path: str | Path, writer: str) -> Iterator[Path]:
    """Yield a temporary directory beside ``path``; on success it replaces ``path`` whole.

    ``writer`` names the stage; it is written to :data:`OUTPUT_MARKER` inside the output, and
    ``path`` is replaced only when :func:`check_replaceable` allows it (checked before the body
    runs, so a refusal costs no work). On any exception the temporary directory is removed and
    ``path`` is left untouched; stale temporary siblings of killed runs are removed first.
    """
    path = Path(path)
    check_replaceable(path, writer)
    created = _ensure_parent(path)
    _clean_stale_siblings(path)
    done = False
    try:
        tmp = Path(
            tempfile.mkdtemp(prefix=f".{path.name}.{os.getpid()}.", suffix=".tmp", dir=path.parent)
        )
    except OSError as err:
        _remove_created(created)
        raise _short_write(err, path) from None
    try:
        os.chmod(tmp, _default_mode(directory=True))
        try:
            yield tmp
            (tmp / OUTPUT_MARKER).write_text(f"{writer}\n")
            check_replaceable(path, writer)  # nothing may have moved in meanwhile
            if path.exists():
                old = path.with_name(f".{path.name}.old-{os.getpid()}")
                os.replace(path, old)
                os.replace(tmp, path)
                shutil.rmtree(old, ignore_errors=True)
            else:
                os.replace(tmp, path)
            done = True
        except OSError as err:
            raise _short_write(err, path) from None
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
        if not done:
            _remove_created(created)


@contextlib.contextmanager
def exclusive_lock(directory: str | Path, what: str) -> Iterator[None]:
    """Hold an exclusive ``flock`` on ``directory`` (created if missing) for the block; a second
    holder — another process writing the same folder — is refused with one ``ValueError`` line.

    The lock is on the directory itself (no lock file inside a DVC output) and is released by
    the kernel when the process ends, so a ``kill -9`` leaves no stale lock.
    """
    directory = Path(directory)
    _ensure_parent(directory)
    directory.mkdir(exist_ok=True)
    fd = os.open(directory, os.O_RDONLY)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise ValueError(
                f"{directory}: another {what} is running in this folder; wait for it or stop it"
            ) from None
        yield
    finally:
        os.close(fd)  # closing the descriptor releases the lock


def write_json(path: str | Path, obj: Any) -> None:
    """Write ``obj`` as indented JSON, atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(obj, indent=2, sort_keys=True) + "\n")


def write_text(path: str | Path, text: str) -> None:
    """Write ``text`` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def sha256_file(path: str | Path) -> str:
    """SHA-256 (hex) of a file's bytes: the content identity of a checkpoint (MLflow lineage)."""
    with open(path, "rb") as fh:
        return hashlib.file_digest(fh, "sha256").hexdigest()
