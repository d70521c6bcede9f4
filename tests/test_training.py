"""Training end to end on the smoke preset: files, resume after SIGKILL, epsilon schedule."""

import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import asdict
from pathlib import Path

import pytest
from typer.testing import CliRunner

from gsctl.cli import app
from gsctl.core.actions import OUTCOME_LABELS
from gsctl.core.presets import smoke
from gsctl.core.results import read_csv
from gsctl.core.schemas import TRAIN_EPISODE_COLUMNS as EPISODE_COLUMNS
from gsctl.core.schemas import TRAIN_STEP_COLUMNS as STEP_COLUMNS
from gsctl.loop.rollout import episode_objects, training_reset_options
from gsctl.train.checkpoints import load_checkpoint, load_learned, save_torch
from gsctl.train.run_folder import deferred_interrupts
from gsctl.train.training import epsilon_for

runner = CliRunner()
CONTRACT_STEP_COLUMNS = [
    *("episode", "step", "action", "rotation", "row", "col", "q_value", "reward"),
    *("grasped", "placed", "changed", "epsilon", "loss"),
]
CONTRACT_EPISODE_COLUMNS = [
    *("episode", "objects", "placed", "actions", "grasps", "grasp_successes", "slides"),
    *("slide_changes", "success_rate", "grasp_success", "epsilon", "wall_s"),
]


def test_epsilon_decays_linearly_then_stays():
    cfg = smoke().with_overrides(train={"epsilon_decay_episodes": 10})
    assert epsilon_for(cfg, 0) == pytest.approx(0.3)
    assert epsilon_for(cfg, 5) == pytest.approx(0.2)
    assert epsilon_for(cfg, 10) == pytest.approx(0.1)
    assert epsilon_for(cfg, 50) == pytest.approx(0.1)


def test_log_columns_keep_the_contract():
    assert list(STEP_COLUMNS[: len(CONTRACT_STEP_COLUMNS)]) == CONTRACT_STEP_COLUMNS
    assert list(EPISODE_COLUMNS[: len(CONTRACT_EPISODE_COLUMNS)]) == CONTRACT_EPISODE_COLUMNS


@pytest.mark.slow
def test_smoke_train_writes_every_file(tmp_path):
    run = tmp_path / "run"
    result = runner.invoke(
        app,
        ["train", "--preset", "smoke", "--episodes", "2", "--run-dir", str(run), "--quiet",
         "--set", "train.gamma=0.3", "--set", "train.null_target=reward"],
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    config = json.loads((run / "config.json").read_text())
    assert config["preset"] == "smoke" and config["train"]["episodes"] == 2
    assert (config["train"]["gamma"], config["train"]["null_target"]) == (0.3, "reward")
    steps = read_csv(run / "steps.csv")
    episodes = read_csv(run / "episodes.csv")
    assert [r["episode"] for r in episodes] == ["0", "1"]
    assert steps and set(CONTRACT_STEP_COLUMNS) <= set(steps[0])
    assert sum(int(r["actions"]) for r in episodes) == len(steps)
    assert {r["outcome"] for r in steps} <= set(OUTCOME_LABELS)
    assert all(int(r["objects_before"]) >= 1 for r in steps)
    for name in ("latest.pt", "episode_00001.pt", "episode_00002.pt"):
        assert (run / "checkpoints" / name).is_file(), name
    ckpt = load_checkpoint(run / "checkpoints" / "latest.pt")
    assert ckpt["progress"]["episode"] == 2
    assert ckpt["progress"]["iteration"] == len(steps)

    assert ckpt["progress"]["machine"]["cores"] >= 1
    # As if trained elsewhere: the card names the machine the checkpoint recorded.
    ckpt["progress"]["machine"] = {"cores": 64, "cpu": "the training machine"}
    save_torch(ckpt, run / "checkpoints" / "latest.pt")
    shipped = tmp_path / "ship" / "policy.pt"
    result = runner.invoke(app, ["ship", str(run), "--out", str(shipped)])
    assert result.exit_code == 0, result.output
    card = json.loads(shipped.with_suffix(".json").read_text())
    assert card["episodes_trained"] == 2 and card["iterations_trained"] == len(steps)
    assert card["preset"] == "smoke"
    assert card["machine"] == {
        "cores": 64,
        "cpu": "the training machine",
        "torch_threads": ckpt["progress"]["torch_threads"],
    }
    assert card["config"] == config
    config, qnet = load_learned(str(shipped))
    assert config == smoke().with_overrides(
        train={
            "episodes": 2,
            "epsilon_decay_episodes": 2,
            "device": "auto",
            "gamma": 0.3,
            "null_target": "reward",
        }
    )
    assert "learner" not in load_checkpoint(shipped)  # no optimizer or replay in a shipped file

    # An evaluation folder without run.json is refused before anything is written.
    (tmp_path / "eval").mkdir()
    (tmp_path / "eval" / "summary.csv").write_text("category\nmin\n")
    refused = tmp_path / "refused.pt"
    result = runner.invoke(
        app, ["ship", str(run), "--out", str(refused), "--results", str(tmp_path / "eval")]
    )
    assert (
        result.exit_code == 1 and "run.json" in result.output and "Traceback" not in result.output
    )
    assert not refused.exists() and not refused.with_suffix(".json").exists()

    # The rules travel with the shipped policy; results measured with other ones are refused.
    def ship_measured(run_json: dict, *options: str):
        (tmp_path / "eval" / "run.json").write_text(json.dumps(run_json))
        args = ["ship", str(run), "--out", str(refused), "--results", str(tmp_path / "eval")]
        return runner.invoke(app, [*args, *options])

    result = ship_measured({"rules": "paper", "eval": {}}, "--rules", "gsctl")
    assert result.exit_code == 1 and "measured with rules paper" in result.output
    assert "carries gsctl" in result.output and not refused.exists()
    # A run.json of gsctl 0.1 (separate eval fields) is read as the rules it stood for.
    old = {"eval": {"guard": True, "slide_margin": 0.2}}
    result = ship_measured(old, "--rules", "guard")
    assert result.exit_code == 1 and "guard=0.02,slide-margin=0.2" in result.output
    result = ship_measured(old, "--rules", "slide-margin=0.2,guard")
    assert result.exit_code == 0, result.output
    config, _ = load_learned(str(refused))
    stored = "guard=0.02,slide-margin=0.2"  # every rule with its value
    assert config.eval.rules == stored
    card = json.loads(refused.with_suffix(".json").read_text())
    assert card["rules"] == stored
    assert card["config"]["eval"] == asdict(config.eval)
    assert card["evaluation"]["rules"] == stored
    result = ship_measured(old, "--rules", "bogus")
    assert result.exit_code == 1 and "--rules: unknown rule 'bogus'" in result.output


@pytest.mark.slow
def test_resume_continues_with_the_runs_own_preset(tmp_path):
    run = tmp_path / "run"
    args = ["train", "--preset", "smoke", "--episodes", "1", "--run-dir", str(run), "--quiet"]
    assert runner.invoke(app, args).exit_code == 0
    result = runner.invoke(
        app, ["train", "--resume", "--run-dir", str(run), "--episodes", "2", "--quiet"]
    )
    assert result.exit_code == 0, result.output
    assert [r["episode"] for r in read_csv(run / "episodes.csv")] == ["0", "1"]
    stored = json.loads((run / "config.json").read_text())
    assert stored["preset"] == "smoke"
    assert stored["train"]["episodes"] == 2  # the new budget is the run's from now on


@pytest.mark.slow
def test_a_resume_without_the_replay_files_says_so_and_the_card_records_it(tmp_path):
    import shutil

    run = tmp_path / "run"
    args = ["train", "--preset", "smoke", "--episodes", "1", "--run-dir", str(run), "--quiet"]
    assert runner.invoke(app, args).exit_code == 0
    shutil.rmtree(run / "checkpoints" / "replay")  # as a committed run folder arrives
    resume = ["train", "--resume", "--run-dir", str(run), "--episodes", "2", "--quiet"]
    result = runner.invoke(app, resume)
    assert result.exit_code == 0, result.output
    assert "note: no replay memory beside" in result.output
    assert load_checkpoint(run / "checkpoints" / "latest.pt")["progress"]["replay_restarts"] == [1]
    # A resume that finds its memory adds nothing, and the record stays.
    result = runner.invoke(app, [*resume[:-3], "--episodes", "3", "--quiet"])
    assert result.exit_code == 0 and "no replay memory" not in result.output
    out = tmp_path / "shipped.pt"
    assert runner.invoke(app, ["ship", str(run), "--out", str(out)]).exit_code == 0
    assert json.loads(out.with_suffix(".json").read_text())["replay_restarted_at"] == [1]


class _Killed(Exception):
    """Stands for a SIGKILL at one chosen point of a save."""


@pytest.mark.slow
def test_a_resumed_run_trains_exactly_as_one_that_never_stopped(tmp_path, one_thread, monkeypatch):
    from gsctl.train import training
    from gsctl.train.training import Trainer

    config = smoke().with_overrides(train={"episodes": 3, "seed": 3})
    straight, stopped = tmp_path / "straight", tmp_path / "stopped"
    Trainer(config, straight).run()
    first = Trainer(config, stopped)
    first.run(stop=lambda: first.episode >= 2)
    # The replay memory went to disk as chunks of transitions, none written twice.
    chunks = sorted((stopped / "checkpoints" / "replay").glob("items-*.npz"))
    firsts = [int(path.name.split("-")[1]) for path in chunks]
    assert chunks and firsts == sorted(set(firsts))
    Trainer(config, stopped, resume=True).run()
    # Killed after the replay memory of episode 2 went to disk and before its latest.pt.
    killed = tmp_path / "killed"
    trainer = Trainer(config, killed)
    real_save = training.save_torch

    def save_or_die(obj, path, **kwargs):
        if path.name == "latest.pt" and trainer.episode == 2:
            raise _Killed
        real_save(obj, path, **kwargs)

    with monkeypatch.context() as patch, pytest.raises(_Killed):
        patch.setattr(training, "save_torch", save_or_die)
        trainer.run()
    Trainer(config, killed, resume=True).run()

    def rows(run: Path, name: str) -> list[dict[str, str]]:
        return [{k: v for k, v in r.items() if k != "wall_s"} for r in read_csv(run / name)]

    for run in (stopped, killed):
        assert [r["episode"] for r in rows(run, "episodes.csv")] == ["0", "1", "2"]
        assert rows(run, "episodes.csv") == rows(straight, "episodes.csv")
        assert rows(run, "steps.csv") == rows(straight, "steps.csv")


def _wait_for_episodes(path: Path, count: int, proc: subprocess.Popen, limit_s: float) -> None:
    deadline = time.monotonic() + limit_s
    while time.monotonic() < deadline:
        if path.exists() and len(read_csv(path)) >= count:
            return
        if proc.poll() is not None:
            raise AssertionError(f"training exited early with {proc.returncode}")
        time.sleep(0.2)
    raise AssertionError("training did not reach the kill point in time")


@pytest.mark.slow
def test_sigkilled_run_resumes_without_gaps(tmp_path):
    run = tmp_path / "run"
    cmd = [sys.executable, "-m", "gsctl", "train", "--preset", "smoke", "--episodes", "5",
           "--run-dir", str(run), "--quiet"]  # fmt: skip
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    _wait_for_episodes(run / "episodes.csv", 2, proc, 240)
    time.sleep(0.5)  # land inside the next episode
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    saved = load_checkpoint(run / "checkpoints" / "latest.pt")["progress"]
    done = subprocess.run(
        [*cmd[:-1], "--resume", "--quiet"], env=env, capture_output=True, text=True
    )
    assert done.returncode == 0, done.stderr
    episodes = read_csv(run / "episodes.csv")
    steps = read_csv(run / "steps.csv")
    assert [int(r["episode"]) for r in episodes] == list(range(5))
    keys = [(int(r["episode"]), int(r["step"])) for r in steps]
    assert len(keys) == len(set(keys)), "duplicated steps"
    for episode in range(5):
        mine = sorted(s for e, s in keys if e == episode)
        assert mine == list(range(len(mine))) and mine, f"gap in episode {episode}"
        assert len(mine) == int(episodes[episode]["actions"])
    iterations = [int(r["iteration"]) for r in steps]
    assert iterations == list(range(1, len(steps) + 1)), "iteration counter did not continue"
    assert saved["episode"] >= 2
    eps = [float(r["epsilon"]) for r in episodes]
    assert eps == sorted(eps, reverse=True)


@pytest.mark.slow
def test_init_warm_starts_a_new_run_from_a_shipped_checkpoint(tmp_path):
    import torch

    from gsctl.train.training import Trainer

    first = tmp_path / "first"
    args = ["train", "--preset", "smoke", "--episodes", "1", "--run-dir", str(first), "--quiet"]
    assert runner.invoke(app, args).exit_code == 0
    shipped = tmp_path / "policy.pt"
    assert runner.invoke(app, ["ship", str(first), "--out", str(shipped)]).exit_code == 0
    saved = load_checkpoint(shipped)

    config = smoke().with_overrides(train={"episodes": 3, "init": str(shipped)})
    trainer = Trainer(config, tmp_path / "second")
    assert trainer.episode == saved["progress"]["episode"] == 1
    assert trainer.learner.iteration == saved["progress"]["iteration"]
    for name, tensor in trainer.learner.qnet.state_dict().items():
        assert torch.equal(tensor, saved["model"][name]), name
    stored = json.loads((tmp_path / "second" / "config.json").read_text())
    assert stored["train"]["init"] == str(shipped)


@pytest.mark.slow
def test_init_refuses_a_checkpoint_of_another_network(tmp_path):
    first = tmp_path / "first"
    args = ["train", "--preset", "smoke", "--episodes", "1", "--run-dir", str(first), "--quiet"]
    assert runner.invoke(app, args).exit_code == 0
    other = tmp_path / "other"
    result = runner.invoke(
        app,
        ["train", "--preset", "smoke", "--backbone", "res_lite", "--episodes", "2",
         "--init", str(first / "checkpoints" / "latest.pt"), "--run-dir", str(other)],
    )  # fmt: skip
    assert result.exit_code == 1
    assert "model settings differ" in result.output and "Traceback" not in result.output
    assert not other.exists()


def test_mixed_densities_draw_each_clutter_size_from_the_episode_seed(tmp_path):
    mixed = smoke().with_overrides(train={"objects": 3, "objects_max": 6})
    counts = [episode_objects(mixed, seed) for seed in range(200)]
    assert set(counts) == {3, 4, 5, 6}
    assert counts == [episode_objects(mixed, seed) for seed in range(200)]
    assert {episode_objects(smoke(), seed) for seed in range(20)} == {smoke().train.objects}
    result = runner.invoke(
        app,
        ["train", "--preset", "smoke", "--objects", "4", "--objects-max", "3",
         "--run-dir", str(tmp_path / "run")],
    )  # fmt: skip
    assert result.exit_code == 1 and "--objects-max" in result.output
    assert "Traceback" not in result.output and not (tmp_path / "run").exists()


@pytest.mark.slow
def test_packed_fraction_draws_packed_grids_from_the_episode_seed(tmp_path):
    packed = smoke().with_overrides(train={"packed_fraction": 0.3})
    options = [training_reset_options(packed, seed) for seed in range(400)]
    share = sum(o == {"density": "packed"} for o in options) / len(options)
    assert 0.2 < share < 0.4
    assert options == [training_reset_options(packed, seed) for seed in range(400)]
    assert all(training_reset_options(smoke(), seed) == {"objects": smoke().train.objects}
               for seed in range(50))  # fmt: skip
    run = tmp_path / "run"
    result = runner.invoke(
        app,
        ["train", "--preset", "smoke", "--packed-fraction", "1", "--episodes", "1",
         "--run-dir", str(run), "--quiet"],
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    assert json.loads((run / "config.json").read_text())["train"]["packed_fraction"] == 1.0
    (row,) = read_csv(run / "episodes.csv")
    assert int(row["objects"]) >= 4
    bad = runner.invoke(app, ["train", "--preset", "smoke", "--packed-fraction", "1.5",
                              "--run-dir", str(tmp_path / "bad")])  # fmt: skip
    assert bad.exit_code == 1 and "--packed-fraction: expected 0 to 1" in bad.output
    assert not (tmp_path / "bad").exists()


def _stop(signum, frame):
    raise KeyboardInterrupt


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_stop_during_the_save_lands_after_it(sig):
    # The row and the checkpoint that counts it are written together: a stop in between
    # is held until both are written, then acts as it would have (gsctl's CLI makes
    # SIGTERM stop like Ctrl-C). Both handlers are set here: a process started in the
    # background may inherit SIGINT ignored.
    signals = (signal.SIGINT, signal.SIGTERM)
    previous = {s: signal.signal(s, _stop) for s in signals}
    written = []
    try:
        with pytest.raises(KeyboardInterrupt), deferred_interrupts():
            os.kill(os.getpid(), sig)
            time.sleep(0.05)  # handlers run between bytecodes: give this one its chance
            written.append("row and checkpoint")
    finally:
        restored = {s: signal.getsignal(s) for s in signals}
        for s, handler in previous.items():
            signal.signal(s, handler)
    assert written == ["row and checkpoint"]
    assert all(handler is _stop for handler in restored.values())
