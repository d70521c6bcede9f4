"""Training with actors on a real local Ray instance: order, logs, resume, dead actors."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import ray
import torch

from gsctl.agents.policy import Decision
from gsctl.core.actions import GRASP, Action, Outcome
from gsctl.core.cluster import ray_session
from gsctl.core.hosts import usable_cpus
from gsctl.core.presets import smoke
from gsctl.core.results import read_csv
from gsctl.loop.rollout import (
    TRAIN_CATEGORY,
    EpisodeResult,
    Step,
    episode_seed,
    training_reset_options,
)
from gsctl.tools.bench_throughput import measure_throughput
from gsctl.train.actors import (
    ActorPool,
    EpisodeEnd,
    PlayedStep,
    as_arrays,
    as_tensors,
    checked_actors,
    played_steps,
)
from gsctl.train.checkpoints import load_checkpoint
from gsctl.train.training import Trainer


@pytest.fixture(scope="module")
def local_ray():
    """One local Ray instance on 2 CPUs for the module's tests."""
    with ray_session(None, 2):
        yield


def check_logs(
    run: Path, episodes: int, updates_per_step: int = 1, crashed: bool = False
) -> list[dict[str, str]]:
    """Every episode once, in order, every action once, each update on one row; the rows.

    With actors the rows of two episodes interleave in the learner's update count, and
    after a crash the updates on the first attempt of an episode then in flight have no
    row (`crashed`): the counts are then unique and increasing within each episode only.
    """
    rows = read_csv(run / "episodes.csv")
    steps = read_csv(run / "steps.csv")
    assert [int(r["episode"]) for r in rows] == list(range(episodes))
    keys = [(int(r["episode"]), int(r["step"])) for r in steps]
    assert keys == sorted(keys), "steps.csv out of episode order"
    assert len(keys) == len(set(keys)), "duplicated steps"
    for row in rows:
        mine = [s for e, s in keys if e == int(row["episode"])]
        assert mine == list(range(int(row["actions"]))), f"gap in episode {row['episode']}"
    iterations = [int(r["iteration"]) for r in steps]
    assert all(i % updates_per_step == 0 for i in iterations)
    if crashed:
        assert len(set(iterations)) == len(iterations)
        for row in rows:
            mine = [int(s["iteration"]) for s in steps if s["episode"] == row["episode"]]
            assert mine == sorted(mine)
    else:
        expected = [updates_per_step * i for i in range(1, len(steps) + 1)]
        assert sorted(iterations) == expected
    return rows


def _events(values: list[float], terminated: bool):
    """An episode loop's events, one decision per value, each on the last step's next
    state; returns its EpisodeResult."""
    rng = np.random.default_rng(0)
    obs = {"color": np.zeros((4, 4, 3), np.uint8), "height": rng.random((4, 4), np.float32)}
    for i, value in enumerate(values):
        decision = Decision(Action(GRASP, 0, 1, 2), value, explored=False, best_value=value)
        yield decision
        next_obs = {
            "color": np.zeros((4, 4, 3), np.uint8),
            "height": rng.random((4, 4), np.float32),
        }
        last = i == len(values) - 1
        yield Step(i, obs, decision, 0.0, next_obs, last and terminated, last and not terminated,
                   {}, Outcome(GRASP))  # fmt: skip
        obs = next_obs
    return EpisodeResult(objects=1, outcomes=(), end="cut off", removed=0, wall_s=0.0)


@pytest.mark.parametrize("bootstrap", [True, False])
def test_each_step_carries_the_best_value_of_the_decision_on_its_next_state(bootstrap):
    config = smoke().with_overrides(train={"actor_bootstrap": bootstrap})
    versions = iter([4, 7, 9])
    stream = played_steps(_events([0.3, 0.7, 0.2], False), config, lambda: next(versions))
    steps = []
    with pytest.raises(StopIteration) as end:
        while True:
            steps.append(next(stream))
    assert end.value.value.objects == 1  # the episode's result comes back at the end
    # The last action's next state was never decided on: the learner evaluates it.
    assert [s.future for s in steps] == ([0.7, 0.2, None] if bootstrap else [None] * 3)
    assert [s.weights_version for s in steps] == [4, 7, 9]


def test_a_step_leaves_before_the_next_action_runs():
    """The learner can train on a step while its actor simulates the next action."""
    config = smoke()
    seen: list[str] = []

    def events():
        for item in _events([0.3, 0.7], False):
            seen.append(type(item).__name__)
            yield item
        return EpisodeResult(objects=1, outcomes=(), end="cut off", removed=0, wall_s=0.0)

    stream = played_steps(events(), config, lambda: 0)
    first = next(stream)
    assert isinstance(first, PlayedStep) and first.future == 0.7
    # Out by the second decision, before the second action's step exists.
    assert seen == ["Decision", "Step", "Decision"]


def test_published_weights_come_back_as_the_same_state_dict():
    state = {
        "conv.weight": torch.randn(4, 3, 3, 3),
        "bn.num_batches_tracked": torch.tensor(7),
        "half.weight": torch.randn(2, 2).to(torch.bfloat16),  # numpy has no bfloat16
    }
    arrays = as_arrays(state)
    assert isinstance(arrays["conv.weight"], np.ndarray)
    # Ray hands numpy arrays back read-only; the loaded weights must not share them.
    readonly = {k: v.copy() if isinstance(v, np.ndarray) else v for k, v in arrays.items()}
    for v in readonly.values():
        if isinstance(v, np.ndarray):
            v.flags.writeable = False
    back = as_tensors(readonly)
    for key, tensor in state.items():
        assert back[key].dtype == tensor.dtype and torch.equal(back[key], tensor), key
    back["conv.weight"].add_(1.0)  # writable, and a copy
    assert not torch.equal(back["conv.weight"], state["conv.weight"])


@pytest.mark.slow
def test_actors_play_the_sequential_runs_scenes_and_the_learner_takes_them_in_order(
    tmp_path, local_ray
):
    config = smoke().with_overrides(train={"episodes": 4, "actors": 2})
    trainer = Trainer(config, tmp_path / "run")
    assert trainer.run() == 4
    rows = check_logs(tmp_path / "run", 4)
    assert {r["actor"] for r in rows} <= {"0", "1"}
    steps = read_csv(tmp_path / "run" / "steps.csv")
    # The run's first decision is the initial weights' (version 0); which episode it falls
    # in depends on which actor is ready first.
    assert min(int(s["weights_version"]) for s in steps) == 0
    # Actors load new weights between the actions of an episode, not only between episodes.
    first = {r["episode"]: int(r["weights_version"]) for r in rows}
    assert any(int(s["weights_version"]) > first[s["episode"]] for s in steps)
    for row in rows:
        mine = [int(s["weights_version"]) for s in steps if s["episode"] == row["episode"]]
        assert mine == sorted(mine) and mine[-1] < int(row["iterations"])
    # The scenes are the sequential run's: same object counts from the same episode seeds.
    for row in rows:
        seed = episode_seed(config.train.seed, TRAIN_CATEGORY, int(row["episode"]))
        assert int(row["objects"]) == training_reset_options(config, seed)["objects"]
    stored = json.loads((tmp_path / "run" / "config.json").read_text())["train"]
    assert stored["actors"] == 2 and stored["publish_every"] == config.train.publish_every
    progress = load_checkpoint(tmp_path / "run" / "checkpoints" / "latest.pt")["progress"]
    assert progress["episode"] == 4
    assert progress["iteration"] == max(int(r["iterations"]) for r in rows) == len(steps)


@pytest.mark.slow
def test_each_transition_gets_updates_per_step_updates(tmp_path):
    config = smoke().with_overrides(train={"episodes": 1, "updates_per_step": 3})
    Trainer(config, tmp_path / "run").run()
    check_logs(tmp_path / "run", 1, updates_per_step=3)


@pytest.mark.slow
def test_a_dead_actor_is_replaced_and_its_episode_played_again(local_ray):
    config = smoke()
    pool = ActorPool(config, 1)
    events = []
    try:
        seed = episode_seed(0, TRAIN_CATEGORY, 0)
        pool.start(0, seed, training_reset_options(config, seed), 0.0)
        ray.kill(pool.actors[0], no_restart=True)
        while not events or not isinstance(events[-1].item, EpisodeEnd):
            events.extend(pool.poll(timeout=None))
    finally:
        pool.close()
    assert pool.restarts == 1 and pool.idle == [0]
    # The news of the restart, then the whole episode from its start.
    restart = [i for i, e in enumerate(events) if e.item is None]
    assert restart and all(e.episode == 0 for e in events)
    replayed = [e.item for e in events[restart[-1] + 1 : -1]]
    assert replayed and all(isinstance(item, PlayedStep) for item in replayed)


@pytest.mark.slow
def test_a_killed_actors_run_resumes_without_gaps(tmp_path):
    run = tmp_path / "run"
    cmd = [sys.executable, "-m", "gsctl", "train", "--preset", "smoke", "--episodes", "6",
           "--actors", "2", "--run-dir", str(run), "--quiet"]  # fmt: skip
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(
        cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True
    )
    deadline = time.monotonic() + 240
    while time.monotonic() < deadline:
        path = run / "episodes.csv"
        if path.is_file() and len(read_csv(path)) >= 2:
            break
        assert proc.poll() is None, proc.stderr.read().decode()
        time.sleep(0.2)
    time.sleep(0.5)
    os.killpg(proc.pid, signal.SIGKILL)  # the learner and everything it started
    proc.wait()
    saved = load_checkpoint(run / "checkpoints" / "latest.pt")["progress"]
    assert 2 <= saved["episode"] < 6
    done = subprocess.run([*cmd, "--resume"], env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    check_logs(run, 6, crashed=True)


def test_an_unreachable_cluster_is_one_line_and_writes_nothing(tmp_path):
    run = tmp_path / "run"
    # A fresh process: this one may hold a local Ray instance, which a command would join.
    cmd = [sys.executable, "-m", "gsctl", "train", "--preset", "smoke", "--actors", "1",
           "--address", "127.0.0.1:1", "--run-dir", str(run)]  # fmt: skip
    result = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert result.returncode == 1 and "Traceback" not in result.stderr, result.stderr
    assert result.stderr.strip().startswith("error: cannot reach the Ray cluster at 127.0.0.1:1")
    assert not run.exists()


def test_more_actors_than_cpus_warn_and_use_the_cpus():
    with pytest.warns(UserWarning, match="usable CPUs"):
        assert checked_actors(usable_cpus() + 3, None) == usable_cpus()
    assert checked_actors(usable_cpus() + 3, "auto") == usable_cpus() + 3


@pytest.mark.slow
def test_the_throughput_benchmark_trains_three_ways_and_reports_their_ratios():
    results = measure_throughput(smoke(), 3.0, lambda line: None)
    for way in ("reference", "sequential", "actors"):
        assert results[f"iterations_per_hour_{way}"] > 0, way
        assert results[f"throughput_episodes_{way}"] >= 1, way
    assert results["updates_per_hour_actors"] == results["iterations_per_hour_actors"]
    ratio = results["iterations_per_hour_actors"] / results["iterations_per_hour_sequential"]
    assert results["throughput_ratio"] == pytest.approx(ratio)
    speedup = results["iterations_per_hour_actors"] / results["iterations_per_hour_reference"]
    assert results["speedup_vs_reference"] == pytest.approx(speedup)
    assert results["throughput_actors"] == usable_cpus()
    for name in ("throughput_learner_wait_fraction", "throughput_actor_busy_fraction"):
        assert 0.0 < results[name] < 1.0, name


@pytest.mark.slow
def test_kill_stops_an_actors_run_as_ctrl_c_does(tmp_path):
    run = tmp_path / "run"
    cmd = [sys.executable, "-m", "gsctl", "train", "--preset", "smoke", "--episodes", "50",
           "--actors", "2", "--run-dir", str(run), "--quiet"]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 240
    while not (run / "episodes.csv").is_file() or len(read_csv(run / "episodes.csv")) < 1:
        assert proc.poll() is None and time.monotonic() < deadline
        time.sleep(0.2)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert "interrupted:" in err and "--resume" in err
    saved = load_checkpoint(run / "checkpoints" / "latest.pt")["progress"]["episode"]
    check_logs(run, saved, crashed=True)
