"""The one base class of gsctl's user errors.

Every error that means bad input or a refused file (an unknown option value, a
malformed scenario, a checkpoint of another network) derives from `GsctlError`, and
its message names the file, field or option and what was expected. The command line
turns this base class alone into one `error: ...` line and exit code 1.
"""

from __future__ import annotations


class GsctlError(ValueError):
    """Bad input or a refused file; the message names the file, field or option."""


def one_line(exc: BaseException) -> str:
    """An exception as a short clause of a message: its type and the first line of its text."""
    lines = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {lines[0][:200]}" if lines else type(exc).__name__
