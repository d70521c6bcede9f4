"""PyBullet, imported once for the whole cell, without its banner on standard error."""

from __future__ import annotations

import ctypes
import os
import sys
from types import ModuleType


def _import_quietly() -> ModuleType:
    """Import pybullet with its "pybullet build time" banner sent to /dev/null.

    The C extension prints the banner to standard error on import (once per process, so
    once per evaluation worker too), in front of gsctl's own output and error lines.
    Standard error's file descriptor is pointed at /dev/null for the import only, and the
    C library's buffers are flushed before it is restored; an import error is still
    raised as usual.
    """
    if "pybullet" in sys.modules:
        return sys.modules["pybullet"]
    try:
        sys.stderr.flush()
        saved = os.dup(2)
    except (OSError, ValueError):  # no usable standard error: nothing to keep clean
        import pybullet

        return pybullet
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 2)
        import pybullet

        ctypes.CDLL(None).fflush(None)
    finally:
        os.dup2(saved, 2)
        os.close(saved)
        os.close(devnull)
    return pybullet


p = _import_quietly()
"""The pybullet module; every module of the cell imports it from here."""
