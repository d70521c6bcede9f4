"""A quiet terminal: --quiet drops the progress of the long commands (eval, test-clutter,
test-vpg, compare, bench, pretrain), without it a log gets plain lines and a terminal a
progress bar, and no process prints PyBullet's build banner."""

from __future__ import annotations

import io
import json
import os
import re
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from rich.console import Console
from typer.testing import CliRunner

import gsctl.cli.base as cli_base
import gsctl.eval.compare as compare_module
import gsctl.tools.bench as bench_module
import gsctl.train.pretrain as pretrain_module
from gsctl.cli import app
from gsctl.core.presets import smoke
from gsctl.core.results import write_csv
from gsctl.eval.compare import Learned, _evaluation_progress, train_variants
from gsctl.eval.variants import variant_config
from gsctl.sim.pretrain_data import PretrainSamples
from gsctl.train.pretrain import run_pretrain

runner = CliRunner()

pytestmark = pytest.mark.usefixtures("one_thread")


class Updates(list):
    """A progress callable that keeps every (task, done, total, note) it is told."""

    def __call__(self, task: str, done: int, total: int, note: str) -> None:
        self.append((task, done, total, note))

    def of(self, task: str) -> list[int]:
        """The `done` counts told for one task, in order."""
        return [done for name, done, _, _ in self if name == task]


def test_quiet_progress_prints_nothing(capsys):
    with cli_base.episode_progress("eval", 3, quiet=True) as on_row:
        for episode in range(3):
            on_row({"scenario": "", "episode": episode, "category": "min", "placed": 1,
                    "objects": 2, "actions": 3, "wall_s": 1.0})  # fmt: skip
    assert capsys.readouterr().out == ""


@pytest.mark.parametrize(
    "command", ["eval", "test-clutter", "test-vpg", "compare", "bench", "pretrain"]
)
def test_every_long_command_takes_quiet(command):
    # --quiet parses: the command goes on to refuse the bad preset after it, not --quiet.
    result = runner.invoke(app, [command, "--quiet", "--preset", "nope"])
    assert result.exit_code == 1 and "--preset" in result.output, result.output
    assert "--quiet" not in result.output


# --- the shared progress of compare, bench and pretrain ------------------------------------------


def test_quiet_work_progress_drops_every_line(capsys):
    with cli_base.work_progress(quiet=True) as (log, progress):
        log("training gs in runs/gs")
    assert progress is None and capsys.readouterr().out == ""


def test_work_progress_off_a_terminal_is_the_plain_log(monkeypatch):
    monkeypatch.setattr(cli_base.sys, "stdout", io.StringIO())  # not a terminal
    with cli_base.work_progress(quiet=False) as (log, progress):
        assert log is cli_base.log_line and progress is None


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_work_progress_on_a_terminal_draws_a_bar_per_task(monkeypatch):
    screen = io.StringIO()
    monkeypatch.setattr(cli_base.sys, "stdout", _Terminal())
    monkeypatch.setattr(cli_base, "console", Console(file=screen, force_terminal=True, width=150))
    with cli_base.work_progress(quiet=False) as (log, progress):
        log("training gs (method gs) in runs/gs")
        progress("train gs", 300, 600, "")  # a continued run: its pace counts from here
        progress("train gs", 301, 600, "success 0.500 grasp 0.250 (last 50)")
        progress("evaluate gs", 0, 14, "")
    text = re.sub(r"\x1b\[[0-9;?]*[A-Za-z]", "", screen.getvalue())
    assert "training gs (method gs) in runs/gs" in text
    assert re.search(r"train gs .*301/600 .* left .*success 0\.500 grasp 0\.250", text)
    assert re.search(r"evaluate gs .*0/14 .*-:-- left", text)


# --- compare -------------------------------------------------------------------------------------


def _finished_run(folder: Path) -> Path:
    """A gs run folder of the smoke preset as --from reads it (config, log, checkpoint)."""
    (folder / "checkpoints").mkdir(parents=True)
    config = variant_config("gs", smoke(), None, 0)
    (folder / "config.json").write_text(json.dumps(config.to_dict()))
    (folder / "checkpoints" / "latest.pt").write_bytes(b"weights")
    rows = [{"episode": e, "success_rate": 0.5, "grasp_success": 0.5} for e in range(3)]
    write_csv(folder / "episodes.csv", ("episode", "success_rate", "grasp_success"), rows)
    return folder


def test_compare_quiet_prints_the_table_and_the_folder_only(tmp_path):
    run = _finished_run(tmp_path / "gs")
    args = ["compare", "gs", "--preset", "smoke", "--from", str(run), "--no-eval"]
    loud = runner.invoke(app, [*args, "--out", str(tmp_path / "loud")])
    assert loud.exit_code == 0, loud.output
    assert f"gs: using {run} (3 episodes)" in loud.output
    quiet = runner.invoke(app, [*args, "--out", str(tmp_path / "quiet"), "--quiet"])
    assert quiet.exit_code == 0, quiet.output
    assert "using" not in quiet.output
    assert "success / grasp" in quiet.output and f"wrote {tmp_path / 'quiet'}" in quiet.output
    assert (tmp_path / "quiet" / "training.csv").read_text() == (
        (tmp_path / "loud" / "training.csv").read_text()
    )


class _Trainer:
    """Stands in for gsctl.train.training.Trainer: episodes with fixed running rates, no world."""

    def __init__(self, config, run_dir, resume=False, episodes=None):  # noqa: ANN001
        self.config, self.episode, self.log = config, 0, lambda line: None

    def run(self, on_episode=None, address=None, stop=None) -> int:  # noqa: ANN001
        for episode in range(self.config.train.episodes):
            self.episode = episode + 1
            on_episode(SimpleNamespace(episode=episode, running_success=0.5, running_grasp=0.25))
        return self.episode


@pytest.mark.parametrize("bar", [False, True])
def test_compare_training_lines_or_progress(tmp_path, monkeypatch, bar):
    monkeypatch.setattr(compare_module, "Trainer", _Trainer)
    item = Learned("gs", variant_config("gs", smoke(), 20, 0), tmp_path / "runs" / "gs", False)
    lines: list[str] = []
    updates = Updates()
    train_variants([item], 1, lines.append, progress=updates if bar else None)
    assert lines[0].startswith("training gs (method gs")
    episodes = [line for line in lines if "episode" in line and "/20" in line]
    if bar:
        assert episodes == [] and updates.of("train gs") == list(range(21))
        assert updates[-1] == ("train gs", 20, 20, "success 0.500 grasp 0.250 (last 50)")
    else:
        assert updates == [] and len(episodes) == 10  # a line every tenth of the run
        assert episodes[-1] == "  gs: episode 20/20, success 0.500 grasp 0.250 (last 50)"


def test_compare_evaluation_lines_or_progress():
    row = {"category": "min", "scenario": "", "episode": 0, "placed": 3, "objects": 5,
           "actions": 7, "wall_s": 2.0}  # fmt: skip
    lines: list[str] = []
    on_row = _evaluation_progress("gs", 2, lines.append, None)
    on_row(row)
    assert lines and lines[0].startswith("  gs 1/2: min episode 0: placed 3/5 in 7 actions")
    updates = Updates()
    on_row = _evaluation_progress("gs", 2, lines.append, updates)
    on_row(row)
    on_row({**row, "category": "complicated", "scenario": "03-pillar-boxed"})
    assert len(lines) == 1 and updates.of("evaluate gs") == [0, 1, 2]
    assert updates[-1][3] == "03-pillar-boxed: placed 3/5 in 7 actions"


@pytest.mark.slow
def test_compare_quiet_drops_the_training_lines(tmp_path):
    """One smoke training episode each; the output is a log (not a terminal)."""
    args = ["compare", "gs", "--preset", "smoke", "--episodes", "1", "--no-eval"]
    loud = runner.invoke(app, [*args, "--out", str(tmp_path / "loud")])
    assert loud.exit_code == 0, loud.output
    assert "training gs" in loud.output and "gs: episode 1/1, success" in loud.output
    quiet = runner.invoke(app, [*args, "--out", str(tmp_path / "quiet"), "--quiet"])
    assert quiet.exit_code == 0, quiet.output
    assert "training gs" not in quiet.output and "episode 1/1" not in quiet.output
    assert "success / grasp" in quiet.output and "wrote" in quiet.output
    assert (tmp_path / "quiet" / "runs" / "gs" / "checkpoints" / "latest.pt").is_file()


# --- bench ---------------------------------------------------------------------------------------


def test_bench_quiet_prints_the_table_and_the_file_only(tmp_path, monkeypatch):
    # The learner update is replaced: the test is about what is printed, not its speed.
    monkeypatch.setattr(bench_module, "measure_train_step", lambda config, dev, repeat: [2.5])
    args = ["bench", "--preset", "smoke", "--only", "train", "--repeat", "1"]
    loud = runner.invoke(app, [*args, "--json", str(tmp_path / "loud.json")])
    assert loud.exit_code == 0, loud.output
    assert (
        "bench smoke on" in loud.output and "train step (stored replay targets) ..." in loud.output
    )
    assert loud.output.rstrip().endswith(f"wrote {tmp_path / 'loud.json'}")
    quiet = runner.invoke(app, [*args, "--json", str(tmp_path / "quiet.json"), "--quiet"])
    assert quiet.exit_code == 0, quiet.output
    assert "bench smoke on" not in quiet.output and "train step (" not in quiet.output
    assert "train_step_ms" in quiet.output
    assert quiet.output.rstrip().endswith(f"wrote {tmp_path / 'quiet.json'}")
    assert json.loads((tmp_path / "quiet.json").read_text())["train_step_ms"] == 2.5


@pytest.mark.slow
def test_bench_quiet_drops_the_simulation_lines(tmp_path, monkeypatch):
    """The smoke work cell, one repetition: its actions and episode as lines, a progress
    bar's updates, or nothing."""
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    args = ["bench", "--preset", "smoke", "--only", "sim", "--repeat", "1"]
    loud = runner.invoke(app, args)
    assert loud.exit_code == 0, loud.output
    assert " at (" in loud.output and "episode 0:" in loud.output
    quiet = runner.invoke(app, [*args, "--quiet"])
    assert quiet.exit_code == 0, quiet.output
    assert " at (" not in quiet.output and "episode 0:" not in quiet.output
    assert "simulation" not in quiet.output and "sim_grasp_s" in quiet.output
    lines: list[str] = []
    updates = Updates()
    bench_module.run_bench(smoke(), repeat=1, log=lines.append, only=["sim"], progress=updates)
    assert updates.of("simulation") == [0, 1, 2] and updates.of("episode") == [0, 1]
    assert not any(" at (" in line or "episode 0:" in line for line in lines)
    assert "simulation (10 objects) ..." in lines  # what it is doing, still a line


# --- pretrain ------------------------------------------------------------------------------------


@pytest.fixture
def synthetic_rendering(monkeypatch: pytest.MonkeyPatch) -> None:
    """Random labelled heightmaps in place of the work cell's, reported sample by sample."""

    def render(config, count, seed, split, progress=None):  # noqa: ANN001, ANN202
        rng = np.random.default_rng(seed)
        pixels = config.workspace.pixels
        height = rng.uniform(0.0, 0.1, (count, pixels, pixels)).astype(np.float32)
        for done in range(1, count + 1):
            if progress is not None:
                progress(done)
        return PretrainSamples(
            color=rng.integers(0, 256, (count, pixels, pixels, 3), dtype=np.uint8),
            height=height,
            shape=np.arange(count, dtype=np.int64) % 10,
            object_height=height.max(axis=(1, 2)),
        )

    monkeypatch.setattr(pretrain_module, "render_samples", render)


def _words(text: str) -> str:
    """The text with line breaks as spaces: a long path folds the line it is on."""
    return " ".join(text.split())


PRETRAIN_ARGS = ["pretrain", "--backbone", "res_lite", "--preset", "smoke", "--samples", "3",
                 "--heldout", "2", "--epochs", "2"]  # fmt: skip


@pytest.mark.usefixtures("synthetic_rendering")
def test_pretrain_quiet_prints_the_files_only(tmp_path):
    loud = runner.invoke(app, [*PRETRAIN_ARGS, "--out", str(tmp_path / "loud.pt")])
    assert loud.exit_code == 0, loud.output
    for line in ("rendering train samples: 3/3", "rendering heldout samples: 2/2",
                 "epoch 1/2: loss", "epoch 2/2: loss"):  # fmt: skip
        assert line in loud.output
    quiet = runner.invoke(app, [*PRETRAIN_ARGS, "--out", str(tmp_path / "quiet.pt"), "--quiet"])
    assert quiet.exit_code == 0, quiet.output
    out = tmp_path / "quiet.pt"
    assert _words(quiet.output) == f"wrote {out} and {out.with_suffix('.json')}"


@pytest.mark.usefixtures("synthetic_rendering")
def test_pretrain_progress_counts_samples_and_steps(tmp_path):
    lines: list[str] = []
    updates = Updates()
    run_pretrain("res_lite", tmp_path / "t.pt", "smoke", samples=3, heldout=2, epochs=2,
                 log=lines.append, progress=updates)  # fmt: skip
    assert lines == []  # every line was a unit of work, now the bar's
    assert updates.of("render train") == [0, 1, 2, 3] and updates.of("render heldout") == [0, 1, 2]
    # One optimiser step per epoch of 3 samples (batch 32), and each epoch's figures.
    assert [(done, total) for name, done, total, _ in updates if name == "train"] == [
        (0, 2), (1, 2), (1, 2), (2, 2), (2, 2)
    ]  # fmt: skip
    notes = [note for name, _, _, note in updates if name == "train"]
    assert notes[1] == "epoch 1/2" and notes[2].startswith("epoch 1/2: loss")
    assert notes[3].startswith("epoch 2/2 (after epoch 1/2: loss")
    assert notes[4].startswith("epoch 2/2: loss")


@pytest.mark.slow
def test_pretrain_quiet_renders_in_the_work_cell_silently(tmp_path):
    out = tmp_path / "trunk.pt"
    args = ["pretrain", "--backbone", "dense_lite", "--preset", "smoke", "--samples", "2",
            "--heldout", "1", "--epochs", "1", "--out", str(out), "--quiet"]  # fmt: skip
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    assert _words(result.output) == f"wrote {out} and {out.with_suffix('.json')}"


# --- evaluation ----------------------------------------------------------------------------------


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
