"""The `gsctl` command line (`gsctl.cli:app`, also `python -m gsctl`).

Importing the command modules registers their commands on the one typer app.
"""

# The order of these imports is the order in which `gsctl --help` lists the commands.
# isort: off
from gsctl.cli import train  # noqa: F401
from gsctl.cli import evaluate  # noqa: F401
from gsctl.cli import novel  # noqa: F401
from gsctl.cli import compare  # noqa: F401
from gsctl.cli import tools  # noqa: F401
from gsctl.cli import pretrain  # noqa: F401
from gsctl.cli import scenario  # noqa: F401

# isort: on
from gsctl.cli.base import app

__all__ = ["app"]
