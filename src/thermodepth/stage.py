"""Shared plumbing for the ``pipeline/`` entry points: one-line errors and non-zero exits.

The boundary of every stage script (:func:`run_stage`) and of the ``thermodepth`` console script
(``cli.main``): a failure a user can cause — bad input, bad params, a full or read-only disk, a
path that is a file where a folder is needed — ends as exactly one ``error: ...`` line naming the
path and the cause, and exit code 1. Anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

import errno
import sys
from collections.abc import Callable

# Error messages are cut to this many characters: a value's repr (a YAML alias bomb, a huge
# array) must never turn one line into megabytes.
MAX_MESSAGE_CHARS = 500

# Causes worth a hint beyond the system's strerror.
_HINTS = {
    errno.ENOSPC: "free some space and run again",
    errno.EROFS: "the file system is mounted read-only",
    errno.EDQUOT: "disk quota exceeded",
}


class StageError(RuntimeError):
    """A user-facing failure: the message names the file and the problem (one line)."""


USER_ERRORS: tuple[type[BaseException], ...] = (StageError, ValueError, OSError)


def format_error(err: BaseException) -> str:
    """One line for a user-facing failure: ``<path>: <cause>`` for OS errors, else the message
    (first line only, at most :data:`MAX_MESSAGE_CHARS` characters)."""
    if isinstance(err, OSError) and err.strerror:
        where = err.filename if err.filename is not None else "(unknown path)"
        text = f"{where}: {err.strerror}"
        if err.filename2 is not None:
            text = f"{where} -> {err.filename2}: {err.strerror}"
        hint = _HINTS.get(err.errno or -1)
        if hint:
            text += f" ({hint})"
    else:
        text = str(err).strip()
    lines = text.splitlines()
    line = lines[0] if lines else type(err).__name__
    if len(line) > MAX_MESSAGE_CHARS:
        line = line[: MAX_MESSAGE_CHARS - 3] + "..."
    return line


def run_stage(main: Callable[[], None]) -> None:
    """Run a stage's ``main``; known failures print ``error: <message>`` and exit with code 1.

    ``StageError``, ``ValueError`` (``ParamsError``, ``CheckpointError``) and ``OSError``
    (ENOSPC, EROFS, EEXIST, EISDIR, ...) are the user-facing failures; anything else is a bug
    and keeps its traceback.
    """
    try:
        main()
    except USER_ERRORS as err:
        print(f"error: {format_error(err)}", file=sys.stderr)
        sys.exit(1)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        sys.exit(130)
