"""`python -m gsctl` runs the command line."""

from gsctl.cli import app

app()
