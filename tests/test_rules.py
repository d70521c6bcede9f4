"""Evaluation rules: the spec a user writes, each rule's effect, and the greedy policy."""

from __future__ import annotations

import numpy as np
import pytest

from gsctl.agents.greedy import GreedyQPolicy
from gsctl.agents.heuristic import HeuristicPolicy
from gsctl.agents.policy import best_slide, greedy_action
from gsctl.agents.rules import (
    REGISTRY,
    ActionMemory,
    RuleSet,
    describe_rules,
    parse_rules,
)
from gsctl.core.actions import GRASP, LEFT_SLIDE, RIGHT_SLIDE, Action, Outcome
from gsctl.core.config import Config, ConfigError, legacy_rules
from gsctl.core.presets import lite, smoke
from gsctl.loop.rollout import EpisodeHook, run_episode
from gsctl.sim.env import GraspSlideEnv

ROTATIONS, SIDE = 8, 24


class StaticMaps:
    """A stand-in Q-network that returns the same maps for every observation."""

    def __init__(self, q: np.ndarray) -> None:
        self.q = q

    def q_maps(self, color: np.ndarray, height: np.ndarray) -> np.ndarray:
        return self.q


def peaked_maps() -> np.ndarray:
    """(3, 8, 24, 24) maps rising towards a peak at grasp, rotation 1, pixel (10, 10)."""
    rows, cols = np.mgrid[:SIDE, :SIDE]
    bump = -np.hypot(rows - 10, cols - 10)
    q = np.broadcast_to(bump, (3, ROTATIONS, SIDE, SIDE)).copy()
    q[GRASP, 1] += 5.0
    return q


def empty_obs(side: int = SIDE) -> dict[str, np.ndarray]:
    return {"color": np.zeros((side, side, 3), np.uint8), "height": np.zeros((side, side))}


def small_grid() -> Config:
    """lite with the test maps' grid: 8 rotations, 24 pixels of 1 cm (radius 0.02 m = 2 px)."""
    return lite().with_overrides(workspace={"pixels": SIDE, "size_m": 0.24})


def policy_with(spec: str, q: np.ndarray, config: Config | None = None) -> GreedyQPolicy:
    return GreedyQPolicy(StaticMaps(q), parse_rules(spec).build(config or small_grid()))


def miss(kind: int = GRASP, changed: bool = True) -> Outcome:
    return Outcome(kind=kind, changed=changed)


# --------------------------------------------------------------------------- the spec

GSCTL_SPEC = (
    "guard=0.02,grasp-clearance,avoid-failed-grasps=0.02,slide-after-failed-grasps=3,"
    "slide-margin=0.1"
)


def test_named_sets_and_their_canonical_names() -> None:
    assert parse_rules("paper") == RuleSet(()) and parse_rules("").spec == "paper"
    everything = parse_rules("gsctl")
    assert [name for name, _ in everything.items] == [rule.name for rule in REGISTRY]
    # Stored with every value written out; printed by its name.
    assert everything.spec == GSCTL_SPEC and everything.name == "gsctl"
    # The same rules written out, in any order, are the named set.
    written = (
        "slide-margin=0.1,guard,avoid-failed-grasps,grasp-clearance,slide-after-failed-grasps=3"
    )
    assert parse_rules(written) == everything and parse_rules(GSCTL_SPEC) == everything


def test_values_replace_defaults_and_a_minus_drops_a_rule() -> None:
    rules = parse_rules("gsctl,slide-margin=0.25,-grasp-clearance")
    assert dict(rules.items)["slide-margin"] == 0.25 and "grasp-clearance" not in dict(rules.items)
    # Canonical: registry order, every value written out.
    assert rules.spec == (
        "guard=0.02,avoid-failed-grasps=0.02,slide-after-failed-grasps=3,slide-margin=0.25"
    )
    assert parse_rules(rules.spec) == rules and rules.name == rules.spec
    assert parse_rules("slide-after-failed-grasps=5,guard=0.03").spec == (
        "guard=0.03,slide-after-failed-grasps=5"
    )


def test_a_rule_added_to_the_registry_leaves_the_shipped_sets_as_they_were(monkeypatch) -> None:
    import gsctl.agents.rules as rules_module

    class Extra(rules_module.Rule):
        name = "extra-rule"
        summary = "a rule added after a policy was shipped"
        default = 0.5

    before = parse_rules("gsctl")
    monkeypatch.setattr(rules_module, "REGISTRY", (*rules_module.REGISTRY, Extra))
    monkeypatch.setitem(rules_module._BY_NAME, "extra-rule", Extra)
    # What gs-lite.pt stores ("gsctl", as 0.2.0 wrote it) and what 0.3.0 writes both mean
    # the five rules at their values: the shipped policy is evaluated as it was measured.
    for stored in ("gsctl", GSCTL_SPEC):
        after = parse_rules(stored)
        assert after == before and after.spec == GSCTL_SPEC
        assert [rule.name for rule in after.build(small_grid())] == [
            name for name, _ in before.items
        ]
    assert "extra-rule" in dict(parse_rules("gsctl,extra-rule").items)


@pytest.mark.parametrize(
    ("spec", "message"),
    [
        ("foo", "--rules: unknown rule 'foo'"),
        ("slide-margin=abc", "slide-margin=abc: expected a number"),
        ("slide-after-failed-grasps=1.5", "expected an integer"),
        ("slide-after-failed-grasps=0", "expected a value above 0"),
        ("slide-margin=-1", "expected a value of at least 0"),
        ("grasp-clearance=1", "takes no value"),
        ("guard=nan", "expected a finite number"),
        ("-guard", "drops a rule that was not given before it"),
    ],
)
def test_a_bad_spec_names_the_option_and_what_was_expected(spec: str, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        parse_rules(spec)


def test_every_rule_is_listed_with_its_default() -> None:
    listed = {name: default for name, default, _ in describe_rules()}
    for rule in REGISTRY:
        assert listed[rule.name] == ("-" if rule.default is None else f"{rule.default:g}")
    assert {"paper", "gsctl"} <= set(listed)


def test_configs_of_gsctl_0_1_get_the_equivalent_rules() -> None:
    shipped = {
        "guard": True,
        "guard_radius_m": 0.02,
        "slide_margin": 0.1,
        "slide_after_failed_grasps": 3,
        "grasp_clearance": True,
        "avoid_failed_grasps": True,
    }
    assert parse_rules(legacy_rules(shipped)).name == "gsctl"
    assert parse_rules(legacy_rules({"guard": False})).spec == "paper"
    assert parse_rules(legacy_rules({})).spec == "guard=0.02"
    data = lite().to_dict()
    data["eval"] = {"episodes": 5, **shipped}
    del data["eval"]["grasp_clearance"]
    config = Config.from_dict(data)
    assert config.eval.episodes == 5
    assert parse_rules(config.eval.rules) == parse_rules("gsctl,-grasp-clearance")


# --------------------------------------------------------------------------- each rule


def test_paper_rules_are_plain_eq3() -> None:
    q = peaked_maps()
    q[RIGHT_SLIDE, 4, 2, 2] = 9.0
    policy = policy_with("paper", q)
    assert policy.rules == []
    assert policy.act(empty_obs(), np.random.default_rng(0)).action == greedy_action(q)[0]


def test_guard_skips_an_action_that_changed_nothing_until_the_scene_changes() -> None:
    q = peaked_maps()
    policy = policy_with("guard", q)
    rng = np.random.default_rng(0)
    first = policy.act(empty_obs(), rng).action
    assert first == Action(GRASP, 1, 10, 10)
    policy.record_outcome(first, miss(changed=False))
    second = policy.act(empty_obs(), rng).action
    # The next best grasp at the same rotation lies just outside the ruled-out disc.
    assert (second.kind, second.rotation) == (GRASP, 1)
    assert (second.row - 10) ** 2 + (second.col - 10) ** 2 > 2.0**2
    policy.record_outcome(second, miss(changed=True))
    assert policy.act(empty_obs(), rng).action == first
    policy.record_outcome(first, miss(changed=False))
    policy.start_episode()
    assert policy.act(empty_obs(), rng).action == first


def test_an_action_memory_rules_out_the_same_jaw_pose_only() -> None:
    memory = ActionMemory(ROTATIONS, radius_px=2.0)
    memory.add(Action(GRASP, 1, 10, 10))
    # A grasp at the opposite rotation is the same jaw pose; other rotations stay open.
    assert memory.forbids(Action(GRASP, 5, 10, 11))
    assert not memory.forbids(Action(GRASP, 2, 10, 10))
    assert not memory.forbids(Action(LEFT_SLIDE, 1, 10, 10))
    memory.clear()
    memory.add(Action(LEFT_SLIDE, 3, 5, 5))
    masked = memory.mask(peaked_maps())
    assert np.isneginf(masked[LEFT_SLIDE, 3, 5, 5])
    assert np.isfinite(masked[LEFT_SLIDE, 7, 5, 5]) and np.isfinite(masked[GRASP, 3, 5, 5])


def test_when_everything_is_ruled_out_the_maps_stay_as_they_are() -> None:
    q = np.zeros((3, 2, 2, 2))
    memory = ActionMemory(2, radius_px=5.0)
    for kind in range(3):
        for rotation in range(2):
            memory.add(Action(kind, rotation, 0, 0))
    assert memory.mask(q) is q


def test_slide_after_failed_grasps_slides_after_k_misses_in_a_row() -> None:
    q = peaked_maps()
    grasp, slide = Action(GRASP, 1, 10, 10), best_slide(q)[0]
    policy = policy_with("slide-after-failed-grasps=2", q)
    rng = np.random.default_rng(0)
    chosen = []
    for grasped in (False, False, None, True, False, False):
        action = policy.act(empty_obs(), rng).action
        chosen.append(action)
        policy.record_outcome(action, Outcome(kind=action.kind, grasped=bool(grasped)))
    # Two misses, a slide; a success and one miss do not reach the limit, two more do.
    assert chosen == [grasp, grasp, slide, grasp, grasp, grasp]
    assert policy.act(empty_obs(), rng).action == slide
    policy.start_episode()
    assert policy.act(empty_obs(), rng).action == grasp


def test_avoid_failed_grasps_remembers_misses_until_a_grasp_places_or_a_slide_runs() -> None:
    q = peaked_maps()
    peak = Action(GRASP, 1, 10, 10)
    policy = policy_with("avoid-failed-grasps", q)
    rng = np.random.default_rng(0)
    assert policy.act(empty_obs(), rng).action == peak
    # The miss nudged the scene (changed), which would clear the guard.
    policy.record_outcome(peak, miss(changed=True))
    second = policy.act(empty_obs(), rng).action
    assert second.kind == GRASP and (second.row - 10) ** 2 + (second.col - 10) ** 2 > 2.0**2
    # A grasp that lifts an object but does not place it is remembered too.
    policy.record_outcome(second, Outcome(kind=GRASP, grasped=True, changed=True))
    third = policy.act(empty_obs(), rng).action
    assert third not in (peak, second)
    policy.record_outcome(third, Outcome(kind=GRASP, grasped=True, placed=True, changed=True))
    assert policy.act(empty_obs(), rng).action == peak
    policy.record_outcome(peak, miss())
    assert policy.act(empty_obs(), rng).action != peak
    policy.record_outcome(Action(LEFT_SLIDE, 0, 3, 3), miss(LEFT_SLIDE, changed=False))
    assert policy.act(empty_obs(), rng).action == peak


def test_slide_margin_keeps_to_grasps_unless_a_slide_wins_by_the_margin() -> None:
    q = peaked_maps()
    grasp_value = q[GRASP, 1, 10, 10]
    q[LEFT_SLIDE, 0, 3, 3] = grasp_value + 0.05
    rng = np.random.default_rng(0)
    assert policy_with("paper", q).act(empty_obs(), rng).action == Action(LEFT_SLIDE, 0, 3, 3)
    assert policy_with("slide-margin", q).act(empty_obs(), rng).action == Action(GRASP, 1, 10, 10)
    q[LEFT_SLIDE, 0, 3, 3] = grasp_value + 0.2
    assert policy_with("slide-margin", q).act(empty_obs(), rng).action == Action(
        LEFT_SLIDE, 0, 3, 3
    )


def test_grasp_clearance_grasps_where_the_open_fingers_fit() -> None:
    config = lite()
    n = config.workspace.pixels
    height = np.zeros((n, n), np.float32)
    height[50:60, 50:60] = 0.05
    height[50:60, 70:76] = 0.05  # under the right finger at rotation 0, clear of it at 2
    q = np.zeros((3, ROTATIONS, n, n))
    q[GRASP, 0, 54, 54] = 2.0
    q[GRASP, 2, 54, 54] = 1.0
    q[LEFT_SLIDE] = 0.5
    obs = {"color": np.zeros((n, n, 3), np.uint8), "height": height}
    rng = np.random.default_rng(0)
    assert policy_with("paper", q, config).act(obs, rng).action == Action(GRASP, 0, 54, 54)
    policy = policy_with("grasp-clearance", q, config)
    assert policy.act(obs, rng).action == Action(GRASP, 2, 54, 54)
    # Policies keep the maps before any rule, for pictures.
    assert policy.last_q is q


def test_masks_apply_before_the_choice_rules() -> None:
    q = peaked_maps()
    slide = best_slide(q)[0]
    policy = policy_with("slide-after-failed-grasps=1,guard", q)
    rng = np.random.default_rng(0)
    first = policy.act(empty_obs(), rng).action
    policy.record_outcome(first, miss(changed=False))
    # The forced slide is the best slide the guard allows; here the guard has ruled out
    # nothing among the slides, so it is the overall best slide.
    assert policy.act(empty_obs(), rng).action == slide
    policy.record_outcome(slide, miss(LEFT_SLIDE, changed=False))
    policy.record_outcome(first, miss(changed=False))
    assert policy.act(empty_obs(), rng).action not in (slide, first)


def test_the_heuristic_applies_only_the_guard() -> None:
    config = lite()
    height = np.zeros((112, 112), dtype=np.float32)
    color = np.zeros((112, 112, 3), dtype=np.uint8)
    height[50:62, 50:62] = 0.05  # one 5 cm cube
    color[50:62, 50:62] = (200, 40, 40)
    obs = {"color": color, "height": height}
    rng = np.random.default_rng(0)
    plain = HeuristicPolicy(config).act(obs, rng).action
    rules = parse_rules("gsctl")
    assert rules.only_candidates().spec == "guard=0.02"
    policy = HeuristicPolicy(config, rules.build(config, candidates=True))
    assert [rule.name for rule in policy.rules] == ["guard"]
    assert policy.act(obs, rng).action == plain
    policy.record_outcome(plain, miss(plain.kind, changed=False))
    other = policy.act(obs, rng).action
    assert other != plain
    policy.start_episode()
    assert policy.act(obs, rng).action == plain


# --------------------------------------------------------------------------- in the cell

GRASP_BONUS = 1e3
"""Raises every grasp above every slide, so that a plain greedy policy never slides."""


class ActionLog(EpisodeHook):
    """Notes every executed action of an episode in which nothing changes."""

    def __init__(self) -> None:
        self.actions: list[Action] = []

    def on_step(self, env, policy, step) -> None:  # noqa: ANN001
        assert not step.outcome.changed
        self.actions.append(step.decision.action)


def _episode_actions(tmp_path, spec: str) -> list[Action]:
    """The actions of a greedy policy whose maps peak on empty belt, beside one cube."""
    config = smoke()
    scene = tmp_path / "cube.toml"
    scene.write_text('name = "cube"\n[[objects]]\nshape = "cube"\nposition = [0.05, 0.05]\n')
    pixels, rotations = config.workspace.pixels, config.model.rotations
    rows, cols = np.mgrid[:pixels, :pixels]
    q = np.broadcast_to(-np.hypot(rows, cols), (3, rotations, pixels, pixels)).copy()
    q[GRASP] += GRASP_BONUS
    policy = GreedyQPolicy(StaticMaps(q), parse_rules(spec).build(config))
    log = ActionLog()
    with GraspSlideEnv(config, seed=0) as env:
        run_episode(env, policy, 3, {"scenario": str(scene)}, np.random.default_rng(3), [log])
    return log.actions


@pytest.mark.slow
def test_in_the_cell_the_guard_stops_repeating_a_grasp_at_empty_belt(tmp_path):
    plain = _episode_actions(tmp_path, "paper")
    assert len(plain) > 1 and len(set(plain)) == 1
    guarded = _episode_actions(tmp_path, "guard")
    assert len(guarded) == len(plain) and len(set(guarded)) == len(guarded)


@pytest.mark.slow
def test_in_the_cell_grasps_that_lift_nothing_lead_to_a_slide(tmp_path):
    kinds = [
        action.kind for action in _episode_actions(tmp_path, "guard,slide-after-failed-grasps=2")
    ]
    assert len(kinds) > 3 and kinds[:3] == [GRASP, GRASP, LEFT_SLIDE] and kinds[3] == GRASP
    assert {action.kind for action in _episode_actions(tmp_path, "guard")} == {GRASP}
