"""What a sub-command reports as one line with exit status 2, and how it words it.

Every sub-command (``collect`` here, ``train`` / ``eval`` / ``reproduce`` / ``demo`` in the
evaluate layer) catches :data:`USER_ERRORS` around its work and prints
``sheafpolicy <command>: error: <describe(exc)>``: bad input (``ValueError`` -- including
``CheckpointError`` --, ``TypeError``), paths that are missing, taken, busy or unwritable, and a
training whose loss became non-finite. Anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

import sys

from sheafpolicy.data.lock import LockedError

__all__ = ["USER_ERRORS", "describe", "report"]

USER_ERRORS: tuple[type[BaseException], ...] = (
    ValueError,
    TypeError,
    FileNotFoundError,
    FileExistsError,
    NotADirectoryError,
    IsADirectoryError,
    PermissionError,
    LockedError,
    FloatingPointError,
)


def describe(exc: BaseException) -> str:
    """One line: the message, or ``"<strerror>: <path>"`` for an OS error about a path."""
    if isinstance(exc, OSError) and exc.filename is not None:
        return f"{exc.strerror}: {exc.filename}"
    return " ".join(str(exc).split()) or type(exc).__name__


def report(command: str, exc: BaseException) -> int:
    """Print ``sheafpolicy <command>: error: ...`` to stderr; returns the exit status 2."""
    print(f"sheafpolicy {command}: error: {describe(exc)}", file=sys.stderr)
    return 2
