"""TensorBoard scalars beside a training run's CSVs, read back with TensorBoard's own reader."""

from __future__ import annotations

import math

import pytest
from typer.testing import CliRunner

from gsctl.cli import app
from gsctl.core.results import read_csv
from gsctl.train.tensorboard_log import TB_FOLDER, TENSORBOARD_OFF, TensorBoardLog, open_tensorboard

runner = CliRunner()

EPISODE_TAGS = {
    "episode/success_rate",
    "episode/objects_placed",
    "train/epsilon",
    "train/loss_mean",
    "train/updates_per_s",
}


def _scalars(folder):
    """{tag: [(step, value), ...]} of the event files in `folder`."""
    pytest.importorskip("tensorboard")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(folder))
    events.Reload()
    return {
        tag: [(e.step, e.value) for e in events.Scalars(tag)] for tag in events.Tags()["scalars"]
    }


def _step(episode, action, q, iteration, version):
    return {"episode": episode, "action": action, "q_value": q, "actor": 1,
            "iteration": iteration, "weights_version": version}  # fmt: skip


def test_the_log_writes_each_episodes_scalars(tmp_path):
    pytest.importorskip("tensorboard")
    log = TensorBoardLog(tmp_path, first_iteration=10)
    for row in (
        _step(0, "grasp", 0.5, 11, 9),
        _step(0, "left_slide", 0.2, 12, 9),
        _step(0, "grasp", 0.7, 13, 12),
    ):
        log.step(row)
    episode = {"episode": 0, "success_rate": 1 / 3, "grasp_success": 0.5, "placed": 1,
               "epsilon": 0.3, "loss_mean": 0.25, "iterations": 13, "actions": 3,
               "actor": 1, "weights_version": 9, "wall_s": 1.5}  # fmt: skip
    log.episode(episode)
    log.step(_step(1, "right_slide", 0.1, 14, 13))
    log.episode({**episode, "episode": 1, "grasp_success": math.nan, "iterations": 14,
                 "actions": 1, "weights_version": 13, "wall_s": 0.5})  # fmt: skip
    log.close()
    scalars = _scalars(tmp_path)
    assert scalars["q/grasp_chosen_mean"] == [(0, pytest.approx(0.6))]  # none in episode 1
    assert [v for _, v in scalars["q/slide_chosen_mean"]] == pytest.approx([0.2, 0.1])
    assert scalars["episode/grasp_success"] == [(0, 0.5)]  # undefined values are left out
    # Per action: the update count after training on it minus the weights that chose it.
    assert [v for _, v in scalars["actors/weight_lag_updates"]] == pytest.approx([2.0, 1.0])
    assert [v for _, v in scalars["actors/actions_per_s"]] == pytest.approx([2.0, 2.0])
    assert [s for s, _ in scalars["train/updates_per_s"]] == [0, 1]
    assert all(v > 0 for _, v in scalars["train/updates_per_s"])


def test_without_tensorboard_there_is_no_log(tmp_path, monkeypatch):
    monkeypatch.setattr("gsctl.train.tensorboard_log.tensorboard_available", lambda: False)
    assert open_tensorboard(tmp_path) is None
    assert 'pip install -e ".[tb]"' in TENSORBOARD_OFF


@pytest.mark.slow
def test_training_writes_scalars_beside_its_csvs(tmp_path):
    pytest.importorskip("tensorboard")
    run = tmp_path / "run"
    args = ["train", "--preset", "smoke", "--episodes", "2", "--run-dir", str(run), "--quiet"]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    assert TENSORBOARD_OFF not in result.output
    scalars = _scalars(run / TB_FOLDER)
    assert set(scalars) >= EPISODE_TAGS
    assert {"q/grasp_chosen_mean", "q/slide_chosen_mean"} & set(scalars)
    rows = read_csv(run / "episodes.csv")
    for tag, column in (("episode/success_rate", "success_rate"), ("train/epsilon", "epsilon"),
                        ("episode/objects_placed", "placed")):  # fmt: skip
        assert [s for s, _ in scalars[tag]] == [0, 1]
        assert [v for _, v in scalars[tag]] == pytest.approx([float(r[column]) for r in rows])
    steps = read_csv(run / "steps.csv")
    grasps = [float(r["q_value"]) for r in steps if r["episode"] == "0" and r["action"] == "grasp"]
    if grasps:
        got = dict(scalars["q/grasp_chosen_mean"])[0]
        assert got == pytest.approx(sum(grasps) / len(grasps), rel=1e-4)


@pytest.mark.slow
def test_training_without_tensorboard_says_so_once(tmp_path, monkeypatch):
    monkeypatch.setattr("gsctl.train.tensorboard_log.tensorboard_available", lambda: False)
    run = tmp_path / "run"
    args = ["train", "--preset", "smoke", "--episodes", "1", "--run-dir", str(run), "--quiet"]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    assert result.output.count("TensorBoard logging is off") == 1
    assert not (run / TB_FOLDER).exists()
    assert (run / "episodes.csv").is_file()
