"""PyBullet work cell: UR5, gripper, belt, basket, shapes, sensors, planner, primitives, env.

Nothing here imports torch. `kinematics` (UR5 DH kinematics and IK) and `shape_geometry`
(shape sizes, masses, footprints) are pure numpy and import no PyBullet either.
"""

from __future__ import annotations

import ctypes
import os
import sys


def _import_pybullet_quietly() -> None:
    """Import pybullet with its "pybullet build time" banner sent to /dev/null.

    The C extension prints the banner to standard error on import (once per process, so
    once per evaluation worker too), in front of gsctl's own output and error lines.
    Standard error's file descriptor is pointed at /dev/null for the import only, and the
    C library's buffers are flushed before it is restored; an import error is still
    raised as usual.
    """
    if "pybullet" in sys.modules:
        return
    try:
        sys.stderr.flush()
        saved = os.dup(2)
    except (OSError, ValueError):  # no usable standard error: nothing to keep clean
        import pybullet  # noqa: F401

        return
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 2)
        import pybullet  # noqa: F401

        ctypes.CDLL(None).fflush(None)
    finally:
        os.dup2(saved, 2)
        os.close(saved)
        os.close(devnull)


_import_pybullet_quietly()
