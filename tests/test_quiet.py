"""A quiet terminal: --quiet drops the progress of eval and test-clutter, and no process
prints PyBullet's build banner."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
from typer.testing import CliRunner

import gsctl.cli as cli
from gsctl.cli import app

runner = CliRunner()


def test_quiet_progress_prints_nothing(capsys):
    with cli._episode_progress("eval", 3, quiet=True) as on_row:
        for episode in range(3):
            on_row({"scenario": "", "episode": episode, "category": "min", "placed": 1,
                    "objects": 2, "actions": 3, "wall_s": 1.0})  # fmt: skip
    assert capsys.readouterr().out == ""


@pytest.mark.parametrize("command", ["eval", "test-clutter"])
def test_eval_and_test_clutter_take_quiet(command):
    result = runner.invoke(app, [command, "--help"])
    assert result.exit_code == 0 and "--quiet" in result.output


@pytest.mark.slow
def test_quiet_eval_on_workers_prints_the_table_and_no_banner(tmp_path):
    """Two Ray workers, each importing pybullet in its own process; the output is read as
    a log (not a terminal), where progress would be plain lines."""
    out = tmp_path / "out"
    command = [sys.executable, "-m", "gsctl", "eval", "--policy", "random", "--density",
               "min", "--episodes", "2", "--workers", "2", "--preset", "smoke",
               "--out", str(out)]  # fmt: skip
    env = {**os.environ, "RAY_DEDUP_LOGS": "0"}
    loud = subprocess.run(command, capture_output=True, text=True, env=env, timeout=600)
    assert loud.returncode == 0, loud.stderr
    quiet = subprocess.run([*command, "--quiet"], capture_output=True, text=True, env=env,
                           timeout=600)  # fmt: skip
    assert quiet.returncode == 0, quiet.stderr
    for done in (loud, quiet):
        assert "pybullet build time" not in done.stdout + done.stderr
        assert "success" in done.stdout and "wrote" in done.stdout
    assert "eval 2/2" in loud.stdout and (out / "summary.csv").is_file()
    assert "eval 1/2" not in quiet.stdout and "eval 2/2" not in quiet.stdout
