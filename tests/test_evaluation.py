"""gsctl eval / test-clutter: policies, CSV contracts, reproducibility, videos, Q-map pictures."""

import json
import math

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from gsctl.agents.policy import Decision
from gsctl.agents.rules import parse_rules
from gsctl.cli import app
from gsctl.core.actions import GRASP, OUTCOME_LABELS, RIGHT_SLIDE, Action
from gsctl.core.presets import lite, smoke
from gsctl.core.results import read_csv
from gsctl.core.schemas import EVAL_EPISODE_COLUMNS as EPISODE_COLUMNS
from gsctl.core.schemas import EVAL_STEP_COLUMNS as STEP_COLUMNS
from gsctl.core.schemas import SUMMARY_COLUMNS
from gsctl.eval.evaluation import (
    PolicySpec,
    build_policy,
    evaluate,
    plan_jobs,
    policy_rules,
)
from gsctl.eval.recording import EpisodeRecorder, action_caption
from gsctl.loop.rollout import run_episode
from gsctl.sim.env import GraspSlideEnv

runner = CliRunner()
CONTRACT_EPISODE = (
    "category,scenario,episode,seed,objects,placed,actions,grasps,grasp_successes,"
    "slides,slide_changes,completed,success_rate,grasp_success,wall_s"
).split(",")
CONTRACT_SUMMARY = "category,episodes,success_rate,grasp_success,completion,action_efficiency"


def _scenario(tmp_path, name, objects):
    lines = [f'name = "{name}"', 'description = "test scene"']
    for shape, x, y in objects:
        lines += ["[[objects]]", f'shape = "{shape}"', f"position = [{x}, {y}]"]
    path = tmp_path / f"{name}.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


def test_contract_columns_come_first():
    assert list(EPISODE_COLUMNS[: len(CONTRACT_EPISODE)]) == CONTRACT_EPISODE
    assert ",".join(SUMMARY_COLUMNS[:6]) == CONTRACT_SUMMARY


@pytest.mark.slow
def test_heuristic_places_an_isolated_cube_in_one_action(tmp_path):
    path = _scenario(tmp_path, "lone-cube", [("cube", 0.03, -0.02)])
    (row,) = evaluate(PolicySpec("heuristic", lite()), plan_jobs([], [path], 1, 5))
    assert (row["objects"], row["placed"], row["actions"]) == (1, 1, 1)
    assert row["completed"] and row["success_rate"] == 1.0 and row["end"] == "cleared"


@pytest.mark.slow
@pytest.mark.parametrize("policy", ["random", "heuristic"])
def test_policies_write_both_csv_files_with_values_in_range(tmp_path, policy):
    scene = _scenario(
        tmp_path, "three", [("cube", -0.1, 0.0), ("cylinder", 0.05, 0.08), ("plank", 0.08, -0.1)]
    )
    out = tmp_path / "out"
    result = runner.invoke(
        app,
        ["eval", "--policy", policy, "--preset", "smoke", "--scenario", str(scene),
         "--episodes", "1", "--out", str(out)],
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    (row,) = read_csv(out / "episodes.csv")
    (summary,) = read_csv(out / "summary.csv")
    assert set(CONTRACT_EPISODE) <= set(row) and set(CONTRACT_SUMMARY.split(",")) <= set(summary)
    assert int(row["objects"]) == 3 and 1 <= int(row["actions"]) <= 4
    assert 0 <= int(row["placed"]) <= 3
    assert 0.0 <= float(row["success_rate"]) <= 1.0
    assert int(row["grasps"]) + int(row["slides"]) == int(row["actions"])
    assert summary["category"] == "scenario" and summary["episodes"] == "1"
    steps = read_csv(out / "steps.csv")
    assert list(steps[0]) == list(STEP_COLUMNS)
    assert [int(r["step"]) for r in steps] == list(range(int(row["actions"])))
    assert sum(r["outcome"] == "placed" for r in steps) == int(row["placed"])
    assert sum(r["action"] == "grasp" for r in steps) == int(row["grasps"])
    assert {r["outcome"] for r in steps} <= set(OUTCOME_LABELS)
    assert int(steps[0]["objects_before"]) == 3
    assert {r["target"] for r in steps} <= {"", "cube", "cylinder", "plank"}
    if policy == "heuristic":  # it acts on objects, so the ray under its pixel meets one
        assert any(r["target"] for r in steps)
    for before, after in zip(steps, steps[1:], strict=False):
        placed = before["outcome"] == "placed"
        assert int(after["objects_before"]) <= int(before["objects_before"]) - placed


def _without_wall(rows):
    def same(value):  # NaN (an undefined metric) compares equal to itself here
        return None if isinstance(value, float) and math.isnan(value) else value

    def plain(row):
        return {k: same(v) for k, v in row.items() if k not in ("wall_s", "node", "steps")}

    return [{**plain(r), "steps": [plain(step) for step in r["steps"]]} for r in rows]


@pytest.mark.slow
def test_same_seed_gives_identical_episodes_with_one_or_two_workers():
    spec = PolicySpec("random", smoke())
    jobs = plan_jobs(["min"], [], 3, 11)
    first = evaluate(spec, jobs, workers=1)
    again = evaluate(spec, jobs, workers=1)
    seen = []  # each row as its episode finishes, whichever worker played it
    parallel = evaluate(spec, jobs, workers=2, progress=seen.append)
    assert _without_wall(first) == _without_wall(again) == _without_wall(parallel)
    assert sorted(row["episode"] for row in seen) == [0, 1, 2]
    assert first[0]["seed"] != first[1]["seed"]
    assert not math.isnan(first[0]["success_rate"])


@pytest.mark.slow
def test_record_and_heatmaps_of_a_learned_policy(tmp_path, write_checkpoint):
    config = smoke()
    ckpt = write_checkpoint(tmp_path / "policy.pt", config)
    scene = _scenario(tmp_path, "two", [("cube", -0.08, 0.0), ("cuboid", 0.08, 0.05)])
    video, pictures = tmp_path / "ep.mp4", tmp_path / "maps"
    result = runner.invoke(
        app,
        ["eval", "--checkpoint", str(ckpt), "--scenario", str(scene), "--episodes", "1",
         "--out", str(tmp_path / "out"), "--record", str(video), "--heatmaps", str(pictures)],
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    (row,) = read_csv(tmp_path / "out" / "episodes.csv")
    assert len(list(pictures.glob("decision_*.png"))) == int(row["actions"])
    capture = cv2.VideoCapture(str(video))
    frames = 0
    while capture.read()[0]:
        frames += 1
    assert frames > 1


class _Scripted:
    """A policy that plays a fixed list of actions."""

    def __init__(self, actions):
        self.actions = list(actions)

    def start_episode(self):
        self.left = list(self.actions)

    def act(self, obs, rng):
        return Decision(self.left.pop(0), math.nan, explored=False)

    def record_outcome(self, action, outcome):
        pass


@pytest.mark.slow
def test_video_captions_name_the_action_the_frames_show(monkeypatch):
    config = smoke().with_overrides(sim={"max_actions": 2})
    actions = [Action(GRASP, 1, 16, 16), Action(RIGHT_SLIDE, 2, 10, 20)]
    recorder = EpisodeRecorder(None, None)
    frames = []  # the caption lines of every frame, and where each action begins and ends
    recorder.recorder = type("Frames", (), {"add": lambda self, lines: frames.append(lines)})()
    monkeypatch.setattr("gsctl.eval.recording.caption", lambda image, lines: tuple(lines))
    env = GraspSlideEnv(config, seed=0)
    real_step = env.step

    def step(action):
        frames.append(("begin", actions.index(action)))
        result = real_step(action)
        frames.append(("end", actions.index(action)))
        return result

    monkeypatch.setattr(env, "step", step)
    try:
        result = run_episode(env, _Scripted(actions), 5, {"objects": 2}, np.random.default_rng(0),
                             (recorder,))  # fmt: skip
    finally:
        env.close()
    assert len(result.outcomes) == 2
    for k, action in enumerate(actions):
        begin, end = frames.index(("begin", k)), frames.index(("end", k))
        during = frames[begin + 1 : end]
        assert during, "no frame while the action ran"
        assert all(lines == (action_caption(k, action), "running") for lines in during)
        after = frames[end + 1]  # the frame once it has ended carries its outcome
        assert after[0] == action_caption(k, action) and after[1].startswith("reward")
    assert frames[0] == ("start: 2 objects",)


@pytest.mark.slow
def test_test_time_learning_updates_within_an_episode_only(tmp_path, write_checkpoint):
    config = smoke()
    ckpt = write_checkpoint(tmp_path / "policy.pt", config)
    before = ckpt.read_bytes()
    scene = _scenario(tmp_path, "pair", [("cube", -0.08, 0.0), ("cylinder", 0.08, 0.05)])
    spec = PolicySpec("learned", config, checkpoint=str(ckpt), learn=True)
    jobs = plan_jobs([], [scene], 2, 3)
    first, second = evaluate(spec, jobs)
    assert first["actions"] >= 1 and second["actions"] >= 1
    assert ckpt.read_bytes() == before
    again = evaluate(spec, jobs[1:])  # each episode starts from the checkpoint's weights
    assert _without_wall(again) == _without_wall([second])


def test_heatmaps_need_a_learned_policy(tmp_path):
    result = runner.invoke(app, ["eval", "--policy", "random", "--heatmaps", str(tmp_path)])
    assert result.exit_code == 1 and "--heatmaps" in result.output


def _eval_scene(checkpoint, scene, out, *options: str):
    """`gsctl eval` of a checkpoint on one scenario file, writing to `out`."""
    args = ["eval", "--checkpoint", str(checkpoint), "--scenario", str(scene), "--out", str(out)]
    return runner.invoke(app, [*args, *options])


@pytest.mark.slow
def test_a_large_slide_margin_keeps_a_learned_policy_to_grasps(tmp_path, write_checkpoint):
    config = smoke()
    ckpt = write_checkpoint(tmp_path / "policy.pt", config)
    scene = _scenario(tmp_path, "pair", [("cube", -0.08, 0.0), ("cylinder", 0.08, 0.05)])
    out = tmp_path / "out"
    result = _eval_scene(ckpt, scene, out, "--episodes", "2", "--rules", "guard,slide-margin=1e6")
    assert result.exit_code == 0, result.output
    rows = read_csv(out / "episodes.csv")
    assert all(int(r["slides"]) == 0 and int(r["grasps"]) >= 1 for r in rows)
    spec = parse_rules("guard,slide-margin=1e6").spec
    assert {r["rules"] for r in rows} == {spec}
    assert [r["rules"] for r in read_csv(out / "summary.csv")] == [spec]
    assert json.loads((out / "run.json").read_text())["rules"] == spec
    assert f"rules {spec}" in result.output
    refused = runner.invoke(app, ["eval", "--checkpoint", str(ckpt), "--rules", "slide-margin=-1"])
    assert refused.exit_code == 1 and "--rules: slide-margin=-1" in refused.output
    assert "Traceback" not in refused.output


@pytest.mark.slow
def test_rules_default_to_the_checkpoints_and_reach_the_policy(tmp_path, write_checkpoint):
    config = smoke().with_overrides(eval={"rules": "gsctl"})
    ckpt = write_checkpoint(tmp_path / "policy.pt", config)
    scene = _scenario(tmp_path, "one", [("cube", 0.0, 0.0)])
    out = tmp_path / "out"
    result = _eval_scene(ckpt, scene, out, "--episodes", "1")
    assert result.exit_code == 0, result.output
    stored = parse_rules("gsctl").spec  # every rule with its value
    assert json.loads((out / "run.json").read_text())["rules"] == stored
    assert read_csv(out / "episodes.csv")[0]["rules"] == stored
    names = [rule.name for rule in parse_rules("gsctl").build(config)]
    policy, hooks = build_policy(PolicySpec(kind="learned", config=config, checkpoint=str(ckpt)))
    assert [rule.name for rule in policy.rules] == names and hooks == []
    paper = config.with_overrides(eval={"rules": "paper"})
    policy, _ = build_policy(PolicySpec(kind="learned", config=paper, checkpoint=str(ckpt)))
    assert policy.rules == []
    # The heuristic applies only the guard of a set, the random policy none; rows say so.
    for kind, expected in (("heuristic", "guard=0.02"), ("random", "paper")):
        assert policy_rules(PolicySpec(kind=kind, config=config)) == expected
    assert policy_rules(PolicySpec(kind="learned", config=config, learn=True)) == "paper"


@pytest.mark.slow
def test_packed_density_runs_random_packed_grids(tmp_path):
    out = tmp_path / "out"
    result = runner.invoke(
        app,
        ["eval", "--policy", "heuristic", "--preset", "smoke", "--density", "packed",
         "--episodes", "2", "--seed", "3", "--out", str(out)],
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    rows = read_csv(out / "episodes.csv")
    (summary,) = read_csv(out / "summary.csv")
    assert [r["category"] for r in rows] == ["packed", "packed"]
    assert rows[0]["seed"] != rows[1]["seed"] and all(int(r["objects"]) >= 4 for r in rows)
    assert summary["category"] == "packed" and summary["episodes"] == "2"


def _fake_rows(jobs):
    """Episode rows as evaluate returns them, without playing: one per job."""
    placed = [5 if i % 5 == 4 else i % 5 for i in range(len(jobs))]
    return [
        {"category": j.category, "scenario": "", "episode": j.episode, "seed": j.seed,
         "objects": 5, "placed": placed[i], "actions": 7, "grasps": i % 2, "grasp_successes": 0,
         "slides": 2, "slide_changes": 1, "completed": placed[i] == 5,
         "success_rate": placed[i] / 7, "grasp_success": 0.0 if i % 2 else math.nan,
         "wall_s": 1.5, "action_efficiency": 5 / 7 if placed[i] == 5 else math.nan,
         "removed": 0, "policy": "heuristic", "end": "cut off", "rules": "guard"}
        for i, j in enumerate(jobs)
    ]  # fmt: skip


def test_an_evaluation_folder_is_kept_only_for_the_same_episodes_policy_and_stamp(
    tmp_path, monkeypatch
):
    import gsctl.eval.folders as folders

    jobs = plan_jobs(["min", "max"], [], 3, 1000)
    spec = PolicySpec(kind="heuristic", config=smoke())
    played = []

    def fake_evaluate(spec, jobs, *args, **kwargs):
        played.append(len(jobs))
        return _fake_rows(jobs)

    monkeypatch.setattr(folders, "evaluate", fake_evaluate)
    categories = ["min", "max"]

    def kept_or_played(spec, jobs, extra):
        """What compare does for a variant: keep the folder's evaluation, else play it."""
        kept = folders.kept_summary(tmp_path, spec, jobs, categories, extra)
        if kept is not None:
            return kept
        return folders.run_evaluation(spec, jobs, categories, tmp_path, "c", extra=extra)

    first = kept_or_played(spec, jobs, {"train_episodes": 5})
    again = kept_or_played(spec, jobs, {"train_episodes": 5})
    assert played == [6]
    # The rows read back summarise as the rows played did (to the CSV's 6 digits).
    for a, b in zip(first, again, strict=True):
        assert b.keys() == a.keys()
        for key, value in a.items():
            if isinstance(value, float):
                assert b[key] == pytest.approx(value, rel=1e-5, nan_ok=True), key
            else:
                assert b[key] == value, key
    assert json.loads((tmp_path / "run.json").read_text())["train_episodes"] == 5
    stamp = folders.run_stamp(spec, jobs, {"train_episodes": 5})
    rows = folders.stored_rows(tmp_path, stamp, jobs)
    assert rows[4]["completed"] is True and rows[3]["completed"] is False
    assert math.isnan(rows[0]["grasp_success"]) and rows[1]["placed"] == 1
    # Trained further, other scenes, other rules: played again.
    kept_or_played(spec, jobs, {"train_episodes": 6})
    other = plan_jobs(["min", "max"], [], 3, 2000)
    kept_or_played(spec, other, {"train_episodes": 6})
    paper = PolicySpec(kind="random", config=smoke())
    kept_or_played(paper, other, {"train_episodes": 6})
    assert played == [6, 6, 6, 6]
    # Without the check (eval, test-clutter) every call plays.
    folders.run_evaluation(paper, other, categories, tmp_path, "c")
    assert played == [6, 6, 6, 6, 6]
