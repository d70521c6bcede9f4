"""Presets, config round trips and the action vocabulary."""

import json
import math
from dataclasses import replace

import numpy as np
import pytest

from gsctl.core.actions import (
    GRASP,
    LEFT_SLIDE,
    RIGHT_SLIDE,
    Action,
    Outcome,
    changed_area_m2,
    pixel_to_xy,
    reward,
    slide_direction,
    succeeded,
    xy_to_pixel,
)
from gsctl.core.config import (
    Config,
    ConfigError,
    RewardConfig,
    SimConfig,
    WorkspaceConfig,
    rotation_yaw_deg,
)
from gsctl.core.presets import lite, paper, preset


def test_paper_preset_is_the_papers_configuration():
    cfg = paper()
    assert cfg.workspace.pixels == 224
    assert cfg.workspace.pixel_size == pytest.approx(0.002)
    assert cfg.model.rotations == 16 and cfg.model.backbone == "densenet121"
    assert (cfg.train.lr, cfg.train.momentum, cfg.train.weight_decay) == (1e-2, 0.9, 1e-3)
    assert (cfg.train.epsilon_start, cfg.train.epsilon_end) == (0.3, 0.1)
    assert cfg.train.episodes == 3000 and cfg.train.objects == 10


@pytest.mark.parametrize("name", ["paper", "lite", "smoke"])
def test_config_json_round_trip(name):
    cfg = preset(name)
    again = Config.from_dict(json.loads(cfg.to_json()))
    assert again == cfg


def test_a_config_from_before_stored_replay_targets_recomputes_them():
    stored = lite().with_overrides(train={"replay_targets": "stored"})
    old = json.loads(stored.to_json())
    del old["train"]["replay_targets"]
    assert Config.from_dict(old).train.replay_targets == "recompute"
    assert Config.from_dict(json.loads(stored.to_json())).train.replay_targets == "stored"


def test_a_config_from_before_the_planning_budget_gets_the_new_time_cap():
    old = json.loads(lite().to_json())
    del old["sim"]["planning_checks"]
    old["sim"]["planning_time"] = 1.0  # then the search's time limit
    loaded = Config.from_dict(old)
    assert loaded.sim.planning_time == SimConfig().planning_time
    assert loaded.sim.planning_checks == SimConfig().planning_checks
    current = json.loads(lite().to_json())
    current["sim"]["planning_time"] = 3.0
    assert Config.from_dict(current).sim.planning_time == 3.0


def test_unknown_preset_and_field_are_refused_by_name():
    with pytest.raises(ConfigError, match="--preset"):
        preset("huge")
    with pytest.raises(ConfigError, match="train.learning_rate"):
        Config.from_dict({"train": {"learning_rate": 1.0}})
    with pytest.raises(ConfigError, match="model.rotations"):
        Config.from_dict({"model": {"rotations": "eight"}})


def test_rotation_yaw_is_i_times_360_over_r():
    assert [rotation_yaw_deg(i, 16) for i in (0, 1, 4, 15)] == [0.0, 22.5, 90.0, 337.5]


def test_pixel_mapping_orientation_and_round_trip():
    ws = WorkspaceConfig(pixels=112)
    x, y = pixel_to_xy(0, 111, ws)
    assert x > 0.2 and y < -0.2  # col grows with +x, row with +y
    assert xy_to_pixel(*pixel_to_xy(37, 80, ws), ws) == (37, 80)
    assert pixel_to_xy(0, 0, ws)[0] == pytest.approx(-0.224 + 0.002)


def test_slide_directions_are_opposite_ends_of_the_jaw_axis():
    right = slide_direction(Action(RIGHT_SLIDE, 2, 0, 0), 8)
    left = slide_direction(Action(LEFT_SLIDE, 2, 0, 0), 8)
    assert right == pytest.approx((0.0, 1.0), abs=1e-12)  # rotation 2 of 8 is 90 degrees
    assert left == pytest.approx((-right[0], -right[1]))


def test_rewards_follow_the_papers_scheme():
    r = RewardConfig()
    assert reward(Outcome(GRASP, grasped=True, placed=True), r) == 1.0
    assert reward(Outcome(GRASP, grasped=True, dropped=True), r) == 0.8
    assert reward(Outcome(GRASP), r) == 0.0
    assert reward(Outcome(LEFT_SLIDE, changed=True), r) == 0.5
    assert reward(Outcome(RIGHT_SLIDE, changed=True), r, slide_rewards=False) == 0.0
    assert reward(Outcome(RIGHT_SLIDE), r) == 0.0


def test_an_action_that_loses_an_object_fails():
    r = RewardConfig()
    pushed_out = Outcome(LEFT_SLIDE, changed=True, lost=1)
    placed_but_knocked_out = Outcome(GRASP, grasped=True, placed=True, lost=1)
    assert reward(pushed_out, r) == 0.0 and not succeeded(pushed_out, r)
    assert reward(placed_but_knocked_out, r) == 0.0 and not succeeded(placed_but_knocked_out, r)
    assert succeeded(Outcome(LEFT_SLIDE, changed=True), r)
    assert succeeded(Outcome(GRASP, grasped=True, placed=True), r)
    assert not succeeded(Outcome(GRASP, grasped=True, dropped=True), r)
    old_rule = RewardConfig(lost_fails=False)
    assert reward(pushed_out, old_rule) == 0.5 and succeeded(pushed_out, old_rule)


def test_changed_area_is_in_square_metres_at_any_resolution():
    for pixels in (32, 112, 224):
        ws = WorkspaceConfig(pixels=pixels)
        before = np.zeros((pixels, pixels), np.float32)
        after = before.copy()
        n = pixels // 4
        after[:n, :n] = 0.05
        expected = (n * ws.pixel_size) ** 2
        assert math.isclose(changed_area_m2(before, after, ws, 0.01), expected, rel_tol=1e-6)


# --- section.field=value settings ------------------------------------------------------------


def test_a_setting_is_typed_by_its_field():
    from gsctl.core.settings import parse_setting

    assert parse_setting("train.gamma=0.3") == ("train", "gamma", 0.3)
    assert parse_setting("train.episodes=50") == ("train", "episodes", 50)
    assert parse_setting("train.double_q=true") == ("train", "double_q", True)
    assert parse_setting("sim.feed=belt") == ("sim", "feed", "belt")
    assert parse_setting("train.null_target=reward") == ("train", "null_target", "reward")
    assert parse_setting("sim.perspective_eye=0.5,0,0.6") == (
        "sim",
        "perspective_eye",
        (0.5, 0.0, 0.6),
    )


@pytest.mark.parametrize(
    "text, needles",
    [
        ("train.gamma", ["section.field=value"]),
        ("gamma=0.3", ["section.field=value"]),
        ("learner.gamma=0.3", ["learner", "expected one of"]),
        ("train.gama=0.3", ["train.gama", "no field 'gama'"]),
        ("train.gamma=high", ["train.gamma", "expected a number"]),
        ("train.gamma=1.5", ["train.gamma", "0 to 1"]),
        ("train.gamma=nan", ["train.gamma", "finite"]),
        ("train.episodes=2.5", ["train.episodes", "integer"]),
        ("train.double_q=maybe", ["train.double_q", "true or false"]),
        ("train.null_target=zero", ["train.null_target", "bootstrap, reward"]),
        ("sim.feed=air", ["sim.feed", "drop, belt"]),
        ("sim.perspective_eye=1,2", ["sim.perspective_eye", "3 comma-separated"]),
    ],
)
def test_a_bad_setting_names_its_key_and_what_it_expects(text, needles):
    from gsctl.core.settings import parse_setting

    with pytest.raises(ConfigError) as info:
        parse_setting(text)
    message = str(info.value)
    assert message.startswith("--set") and "\n" not in message
    for needle in needles:
        assert needle in message, message


def test_settings_apply_in_order_and_keep_the_rest():
    from gsctl.core.settings import with_settings

    base = lite()
    changed = with_settings(
        base, ["train.gamma=0.3", "sim.change_area_m2=0.0012", "train.gamma=0.2"]
    )
    assert changed.train.gamma == 0.2 and changed.sim.change_area_m2 == 0.0012
    assert replace(changed, train=base.train, sim=base.sim) == base
    assert with_settings(base, []) is base
    again = Config.from_dict(json.loads(changed.to_json()))
    assert again == changed  # recorded in config.json like any field


def test_outcome_labels_name_what_each_action_did():
    from gsctl.core.actions import OUTCOME_LABELS, outcome_label

    cases = [
        (Outcome(GRASP, grasped=True, placed=True, changed=True), "placed"),
        (Outcome(GRASP, grasped=True, dropped=True, reason="dropped before the basket"), "dropped"),
        (Outcome(GRASP, reason="nothing grasped"), "closed_on_nothing"),
        (
            Outcome(GRASP, reason="collision on the way down: finger force 41 N"),
            "stopped_descending",
        ),
        (Outcome(GRASP, reason="no collision-free path"), "no_plan"),
        (Outcome(LEFT_SLIDE, reason="unreachable: no IK solution for the tool pose"), "no_plan"),
        (Outcome(RIGHT_SLIDE, changed=True), "slide_changed"),
        (Outcome(RIGHT_SLIDE, changed=True, reason="slide stopped early: force"), "slide_changed"),
        (Outcome(LEFT_SLIDE), "slide_unchanged"),
        (
            Outcome(RIGHT_SLIDE, changed=True, lost=1, reason="1 object left the workspace"),
            "lost_object",
        ),  # fmt: skip
        (Outcome(GRASP, placed=True, reason="sim fault: RuntimeError: boom"), "sim_fault"),
    ]
    for outcome, label in cases:
        assert outcome_label(outcome) == label, outcome
    assert {label for _, label in cases} == set(OUTCOME_LABELS)
