"""The one kind of error a user sees: one line on stderr and exit status 2 (``cli.py``)."""

from __future__ import annotations

from bmrl.cluster import FinalError


class BadInput(FinalError):
    """A user mistake, or a failure the user must act on: reported as one line with exit status 2 (and
    not retried on Ray, where the same input fails the same way)."""


def checked(read, *args):
    """Read a run's file with ``read``; a damaged file becomes BadInput (its first line)."""
    try:
        return read(*args)
    except (OSError, ValueError) as e:
        raise BadInput(str(e).splitlines()[0]) from None


def cannot_write(e: OSError) -> str:
    return (f"cannot write {e.filename or 'a file'}: {e.strerror or e} "
            "(that file is as it was; finished phases stay done)")
