"""Output that C code writes past Python's streams, kept off gsctl's terminal."""

from __future__ import annotations

import contextlib
import ctypes
import os
import sys
from collections.abc import Iterator

STDOUT_FD = 1
"""File descriptor of standard output."""
STDERR_FD = 2
"""File descriptor of standard error."""


@contextlib.contextmanager
def quiet_descriptor(fd: int) -> Iterator[None]:
    """Point a standard file descriptor at /dev/null for the duration of the block.

    C extensions (PyBullet's banner, V-HACD's progress, OpenCV's FFmpeg backend) write
    straight to the descriptor, past `sys.stdout` and `sys.stderr`; gsctl reports what
    matters itself. The C library's buffers are flushed before the descriptor is restored
    so that nothing buffered inside the block reaches the terminal afterwards.

    Args:
        fd: STDOUT_FD or STDERR_FD.
    """
    stream = sys.stdout if fd == STDOUT_FD else sys.stderr
    try:
        stream.flush()
        saved = os.dup(fd)
    except (OSError, ValueError):  # no usable descriptor: nothing to keep clean
        yield
        return
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, fd)
        yield
    finally:
        ctypes.CDLL(None).fflush(None)
        os.dup2(saved, fd)
        os.close(saved)
        os.close(devnull)
