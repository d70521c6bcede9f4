"""The evaluation metrics on a worked example (README, Metrics)."""

import math

import pytest

from gsctl.core.actions import GRASP, LEFT_SLIDE, RIGHT_SLIDE, Outcome
from gsctl.eval.evaluation import plan_jobs, summarize
from gsctl.loop.rollout import episode_metrics, episode_seed


def _row(category, objects, outcomes):
    return {"category": category, "wall_s": 1.0, **episode_metrics(objects, outcomes)}


def worked_example():
    # Episode A: 3 objects, 5 actions: slide (changed), grasp placed, grasp missed,
    # grasp placed, grasp placed -> completed.
    a = [
        Outcome(LEFT_SLIDE, changed=True),
        Outcome(GRASP, grasped=True, placed=True, changed=True),
        Outcome(GRASP),
        Outcome(GRASP, grasped=True, placed=True, changed=True),
        Outcome(GRASP, grasped=True, placed=True, changed=True),
    ]
    # Episode B: 2 objects, 4 actions: grasp dropped, slide unchanged, grasp placed,
    # slide unchanged -> not completed.
    b = [
        Outcome(GRASP, grasped=True, dropped=True, changed=True),
        Outcome(RIGHT_SLIDE),
        Outcome(GRASP, grasped=True, placed=True, changed=True),
        Outcome(RIGHT_SLIDE),
    ]
    # Episode C: 1 object, 2 slides, no grasp at all.
    c = [Outcome(LEFT_SLIDE), Outcome(LEFT_SLIDE, changed=True)]
    return [_row("min", 3, a), _row("min", 2, b), _row("min", 1, c)]


def test_per_episode_metrics_of_the_worked_example():
    a, b, c = worked_example()
    assert (a["placed"], a["actions"], a["grasps"], a["grasp_successes"]) == (3, 5, 4, 3)
    assert a["success_rate"] == pytest.approx(3 / 5)
    assert a["grasp_success"] == pytest.approx(3 / 4)
    assert a["completed"] and a["action_efficiency"] == pytest.approx(3 / 5)
    assert (a["slides"], a["slide_changes"]) == (1, 1)
    assert b["success_rate"] == pytest.approx(1 / 4)
    assert b["grasp_success"] == pytest.approx(2 / 2)  # a dropped object was still grasped
    assert not b["completed"] and math.isnan(b["action_efficiency"])
    assert c["success_rate"] == 0.0 and math.isnan(c["grasp_success"])


def test_summary_means_skip_undefined_values():
    (summary,) = summarize(worked_example(), ["min"])
    assert summary["episodes"] == 3
    assert summary["success_rate"] == pytest.approx((3 / 5 + 1 / 4 + 0) / 3)
    assert summary["grasp_success"] == pytest.approx((3 / 4 + 1.0) / 2)
    assert summary["completion"] == pytest.approx(1 / 3)
    assert summary["action_efficiency"] == pytest.approx(3 / 5)
    assert summary["success_rate_ci95"] > 0
    assert math.isnan(summary["action_efficiency_ci95"])  # one completed episode


def test_episode_seeds_depend_on_category_and_index_only():
    assert episode_seed(1000, "min", 3) == episode_seed(1000, "min", 3)
    assert episode_seed(1000, "min", 3) != episode_seed(1000, "max", 3)
    assert episode_seed(1000, "min", 3) != episode_seed(1001, "min", 3)


def test_complicated_runs_every_file_at_least_once(tmp_path):
    files = [tmp_path / f"{i}.toml" for i in range(4)]
    jobs = plan_jobs(["min", "complicated"], [], 2, 7, files)
    assert [j.category for j in jobs] == ["min"] * 2 + ["complicated"] * 4
    assert sorted(j.scenario for j in jobs if j.scenario) == sorted(str(f) for f in files)
