"""PyBullet, imported once for the whole cell, without its banner on standard error."""

from __future__ import annotations

import sys
from types import ModuleType

from gsctl.core.streams import STDERR_FD, quiet_descriptor


def _import_quietly() -> ModuleType:
    """Import pybullet with its "pybullet build time" banner sent to /dev/null.

    The C extension prints the banner to standard error on import (once per process, so
    once per evaluation worker too), in front of gsctl's own output and error lines; an
    import error is still raised as usual.
    """
    if "pybullet" in sys.modules:
        return sys.modules["pybullet"]
    with quiet_descriptor(STDERR_FD):
        import pybullet
    return pybullet


p = _import_quietly()
"""The pybullet module; every module of the cell imports it from here."""
