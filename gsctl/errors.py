"""The one base class of gsctl's user errors.

Every error that means bad input or a refused file (an unknown option value, a
malformed scenario, a checkpoint of another network) derives from `GsctlError`, and
its message names the file, field or option and what was expected. The command line
turns this base class alone into one `error: ...` line and exit code 1.
"""

from __future__ import annotations


class GsctlError(ValueError):
    """Bad input or a refused file; the message names the file, field or option."""
