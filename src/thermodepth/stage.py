"""Shared plumbing for the ``pipeline/`` entry points: one-line errors and non-zero exits."""

from __future__ import annotations

import sys
from collections.abc import Callable


class StageError(RuntimeError):
    """A user-facing failure: the message names the file and the problem (one line)."""


def run_stage(main: Callable[[], None]) -> None:
    """Run a stage's ``main``; known failures print ``error: <message>`` and exit with code 1.

    ``StageError``, ``ParamsError``, ``ValueError`` and ``FileNotFoundError`` are the user-facing
    failures (bad input, bad params); anything else is a bug and keeps its traceback.
    """
    try:
        main()
    except (StageError, ValueError, FileNotFoundError) as err:
        print(f"error: {err}", file=sys.stderr)
        sys.exit(1)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        sys.exit(130)
