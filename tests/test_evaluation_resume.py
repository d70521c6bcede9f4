"""A long evaluation survives a kill: the command resumes its folder, a dead worker is replaced."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from gsctl.core.presets import smoke
from gsctl.core.results import read_csv
from gsctl.eval.evaluation import PolicySpec, evaluate, plan_jobs
from gsctl.eval.folders import UNFINISHED, UNFINISHED_EPISODES

TABLE1 = [sys.executable, "-m", "gsctl", "test-clutter", "--preset", "smoke", "--policy",
          "heuristic", "--episodes", "1", "--workers", "1", "--quiet"]  # fmt: skip


def _run(*args: str | Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.run([*TABLE1, *map(str, args)], capture_output=True, text=True, env=env)


def _without_wall(rows: list[dict[str, str]]) -> list[dict[str, str]]:
    return [{k: v for k, v in row.items() if k not in ("wall_s", "node")} for row in rows]


def _rows_in(path: Path) -> int:
    return max(0, len(path.read_text().splitlines()) - 1) if path.is_file() else 0


@pytest.mark.slow
def test_a_killed_test_clutter_resumes_to_the_rows_of_an_uninterrupted_one(tmp_path):
    whole, cut = tmp_path / "whole", tmp_path / "cut"
    assert _run("--out", whole).returncode == 0
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    process = subprocess.Popen([*TABLE1, "--out", str(cut)], env=env)
    deadline = time.monotonic() + 300
    while _rows_in(cut / UNFINISHED_EPISODES) < 3 and time.monotonic() < deadline:
        time.sleep(0.2)
    process.send_signal(signal.SIGKILL)
    process.wait()
    assert _rows_in(cut / UNFINISHED_EPISODES) >= 3, "the evaluation never got going"
    assert not (cut / "episodes.csv").exists() and not (cut / "run.json").exists()
    kept = (cut / UNFINISHED_EPISODES).read_text()

    other = _run("--out", cut, "--seed", "7")  # other scenes: refused, nothing touched
    assert other.returncode == 1 and "Traceback" not in other.stderr + other.stdout
    assert "other settings" in other.stdout + other.stderr
    assert (cut / UNFINISHED_EPISODES).read_text() == kept

    resumed = _run("--out", cut)
    assert resumed.returncode == 0, resumed.stderr
    assert _without_wall(read_csv(cut / "episodes.csv")) == _without_wall(
        read_csv(whole / "episodes.csv")
    )
    assert read_csv(cut / "steps.csv") == read_csv(whole / "steps.csv")
    for name in ("success_rate", "grasp_success", "completion"):
        assert [r[name] for r in read_csv(cut / "summary.csv")] == [
            r[name] for r in read_csv(whole / "summary.csv")
        ]
    assert not (cut / UNFINISHED).exists() and not (cut / UNFINISHED_EPISODES).exists()


@pytest.mark.slow
def test_a_killed_worker_is_replaced_and_its_episode_played_again():
    spec = PolicySpec("random", smoke())
    jobs = plan_jobs(["min"], [], 4, 3)
    alone = evaluate(spec, jobs, workers=1)
    killed: list[int] = []

    def kill_one_worker(row: dict) -> None:
        if killed:
            return
        found = subprocess.run(
            ["pgrep", "-f", "ray::EpisodeWorker"], capture_output=True, text=True
        ).stdout.split()
        assert found, "no worker process to kill"
        killed.append(int(found[0]))
        os.kill(killed[0], signal.SIGKILL)

    parallel = evaluate(spec, jobs, workers=2, progress=kill_one_worker)
    assert killed
    # repr: an undefined metric (NaN) reads the same on both sides.
    assert repr(
        [{k: v for k, v in r.items() if k not in ("wall_s", "node")} for r in parallel]
    ) == repr([{k: v for k, v in r.items() if k not in ("wall_s", "node")} for r in alone])
