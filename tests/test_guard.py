"""The null-action guard: a greedy policy does not repeat an action that changed nothing."""

from __future__ import annotations

import numpy as np
import pytest

from gsctl.actions import GRASP, LEFT_SLIDE, RIGHT_SLIDE, Action
from gsctl.agents.heuristic import HeuristicPolicy
from gsctl.agents.policy import (
    NullActionGuard,
    best_slide,
    failed_grasp_memory,
    greedy_action,
    guard_for,
)
from gsctl.config import lite, smoke
from gsctl.evaluation import GreedyQPolicy, clearance_for, plan_jobs, run_episode
from gsctl.sim.env import GraspSlideEnv

ROTATIONS, SIDE = 8, 24


def peaked_maps() -> np.ndarray:
    """(3, 8, 24, 24) maps rising towards a peak at grasp, rotation 1, pixel (10, 10)."""
    rows, cols = np.mgrid[:SIDE, :SIDE]
    bump = -np.hypot(rows - 10, cols - 10)
    q = np.broadcast_to(bump, (3, ROTATIONS, SIDE, SIDE)).copy()
    q[GRASP, 1] += 5.0
    return q


def test_an_action_that_changed_nothing_is_not_chosen_again() -> None:
    q = peaked_maps()
    guard = NullActionGuard(ROTATIONS, radius_px=2.0)
    first, _ = greedy_action(guard.mask(q))
    assert first == Action(GRASP, 1, 10, 10)
    guard.record(first, changed=False)
    second, _ = greedy_action(guard.mask(q))
    assert guard.forbids(first) and not guard.forbids(second)
    # The next best grasp at the same rotation lies just outside the ruled-out disc.
    assert (second.kind, second.rotation) == (GRASP, 1)
    assert (second.row - 10) ** 2 + (second.col - 10) ** 2 > 2.0**2
    # A grasp at the opposite rotation is the same jaw pose; other rotations stay open.
    assert guard.forbids(Action(GRASP, 5, 10, 11))
    assert not guard.forbids(Action(GRASP, 2, 10, 10))
    assert not guard.forbids(Action(LEFT_SLIDE, 1, 10, 10))
    guard.record(second, changed=True)
    assert not guard.blocked and guard.mask(q) is q


def test_a_slide_rules_out_its_own_rotation_only() -> None:
    guard = NullActionGuard(ROTATIONS, radius_px=1.0)
    guard.record(Action(LEFT_SLIDE, 3, 5, 5), changed=False)
    masked = guard.mask(peaked_maps())
    assert np.isneginf(masked[LEFT_SLIDE, 3, 5, 5])
    assert np.isfinite(masked[LEFT_SLIDE, 7, 5, 5]) and np.isfinite(masked[GRASP, 3, 5, 5])


def test_when_everything_is_ruled_out_the_maps_stay_as_they_are() -> None:
    q = np.zeros((3, 2, 2, 2))
    guard = NullActionGuard(2, radius_px=5.0)
    for kind in range(3):
        for rotation in range(2):
            guard.record(Action(kind, rotation, 0, 0), changed=False)
    assert guard.mask(q) is q


def test_guard_follows_the_config() -> None:
    assert guard_for(lite().with_overrides(eval={"guard": False})) is None
    guard = guard_for(lite())
    assert (
        guard is not None
        and guard.radius_px == lite().eval.guard_radius_m / lite().workspace.pixel_size
    )


def test_heuristic_takes_its_next_choice_after_a_null_action() -> None:
    config = lite()
    height = np.zeros((112, 112), dtype=np.float32)
    color = np.zeros((112, 112, 3), dtype=np.uint8)
    height[50:62, 50:62] = 0.05  # one 5 cm cube
    color[50:62, 50:62] = (200, 40, 40)
    obs = {"color": color, "height": height}
    rng = np.random.default_rng(0)
    plain = HeuristicPolicy(config).act(obs, rng).action
    policy = HeuristicPolicy(config, guard_for(config))
    assert policy.act(obs, rng).action == plain
    policy.record_outcome(plain, changed=False)
    other = policy.act(obs, rng).action
    assert other != plain and not policy.guard.forbids(other)
    policy.start_episode()
    assert policy.act(obs, rng).action == plain


def corner_maps(rotations: int, pixels: int) -> np.ndarray:
    """(3, R, P, P) maps that peak on empty belt in a corner of the workspace."""
    rows, cols = np.mgrid[:pixels, :pixels]
    return np.broadcast_to(-np.hypot(rows, cols), (3, rotations, pixels, pixels)).copy()


class StaticMaps:
    """A stand-in Q-network that returns the same maps for every observation."""

    def __init__(self, q: np.ndarray) -> None:
        self.q = q

    def q_maps(self, color: np.ndarray, height: np.ndarray) -> np.ndarray:
        return self.q


def test_best_slide_is_the_higher_of_the_two_slide_maxima() -> None:
    q = peaked_maps()
    q[RIGHT_SLIDE, 6, 3, 4] = 2.0
    assert best_slide(q) == (Action(RIGHT_SLIDE, 6, 3, 4), 2.0)
    q[LEFT_SLIDE] = q[RIGHT_SLIDE] = -np.inf
    assert best_slide(q) is None


def test_a_greedy_policy_slides_after_its_limit_of_failed_grasps() -> None:
    obs = {"color": np.zeros((SIDE, SIDE, 3), np.uint8), "height": np.zeros((SIDE, SIDE))}
    rng = np.random.default_rng(0)
    q = peaked_maps()
    grasp, slide = Action(GRASP, 1, 10, 10), best_slide(q)[0]
    policy = GreedyQPolicy(StaticMaps(q), slide_after_failed_grasps=2)
    chosen = []
    for grasped in (False, False, None, True, False, False):
        action = policy.act(obs, rng).action
        chosen.append(action)
        policy.record_outcome(action, changed=True, grasped=bool(grasped))
    # Two misses, a slide; a success and one miss do not reach the limit, two more do.
    assert chosen == [grasp, grasp, slide, grasp, grasp, grasp]
    assert policy.act(obs, rng).action == slide
    policy.start_episode()
    assert policy.act(obs, rng).action == grasp
    never = GreedyQPolicy(StaticMaps(q))
    for _ in range(5):
        never.record_outcome(grasp, changed=True, grasped=False)
    assert never.act(obs, rng).action == grasp


def test_a_grasp_that_placed_nothing_is_not_repeated_until_one_places_or_a_slide_runs() -> None:
    obs = {"color": np.zeros((SIDE, SIDE, 3), np.uint8), "height": np.zeros((SIDE, SIDE))}
    rng = np.random.default_rng(0)
    q = peaked_maps()
    peak = Action(GRASP, 1, 10, 10)
    memory = NullActionGuard(ROTATIONS, radius_px=2.0)
    policy = GreedyQPolicy(StaticMaps(q), failed=memory)
    assert policy.act(obs, rng).action == peak
    # The miss nudged the scene (changed), which would clear the plain guard.
    policy.record_outcome(peak, changed=True, grasped=False)
    second = policy.act(obs, rng).action
    assert second.kind == GRASP and (second.row - 10) ** 2 + (second.col - 10) ** 2 > 2.0**2
    policy.record_outcome(second, changed=True, grasped=False)
    third = policy.act(obs, rng).action
    assert third not in (peak, second) and not memory.forbids(third)
    # A grasp that lifts an object but does not place it is remembered too (it was put
    # back down for want of a path, or dropped); one that places an object frees them all.
    policy.record_outcome(third, changed=True, grasped=True)
    fourth = policy.act(obs, rng).action
    assert fourth not in (peak, second, third)
    policy.record_outcome(fourth, changed=True, grasped=True, placed=True)
    assert policy.act(obs, rng).action == peak
    policy.record_outcome(peak, changed=True, grasped=False)
    assert policy.act(obs, rng).action != peak
    policy.record_outcome(Action(LEFT_SLIDE, 0, 3, 3), changed=False)
    assert policy.act(obs, rng).action == peak
    policy.record_outcome(peak, changed=True, grasped=False)
    policy.start_episode()
    assert policy.act(obs, rng).action == peak
    # Without the memory the same grasp is chosen again after a miss.
    plain = GreedyQPolicy(StaticMaps(q))
    plain.record_outcome(peak, changed=True, grasped=False)
    assert plain.act(obs, rng).action == peak


def test_the_failed_grasp_memory_follows_the_eval_config() -> None:
    config = lite()
    assert failed_grasp_memory(config) is None
    memory = failed_grasp_memory(config.with_overrides(eval={"avoid_failed_grasps": True}))
    assert memory is not None and memory.radius_px == guard_for(config).radius_px


GRASP_BONUS = 1e3
"""Raises every grasp above every slide, so that a plain greedy policy never slides."""


def _episode_actions(tmp_path, guard: bool, slide_after: int = 0) -> list[Action]:
    config = smoke().with_overrides(eval={"guard": guard})
    scene = tmp_path / "cube.toml"
    scene.write_text('name = "cube"\n[[objects]]\nshape = "cube"\nposition = [0.05, 0.05]\n')
    (job,) = plan_jobs([], [scene], 1, 3)
    actions: list[Action] = []

    def hook(env, step, obs, decision, policy, reward, info) -> None:
        if decision is not None:
            assert not info["changed"]
            actions.append(decision.action)

    q = corner_maps(config.model.rotations, config.workspace.pixels)
    q[GRASP] += GRASP_BONUS
    policy = GreedyQPolicy(StaticMaps(q), guard_for(config), slide_after_failed_grasps=slide_after)
    with GraspSlideEnv(config, seed=0) as env:
        run_episode(env, policy, job, "learned", hook)
    return actions


@pytest.mark.slow
def test_in_simulation_a_guarded_policy_stops_repeating_a_grasp_at_empty_belt(tmp_path):
    unguarded = _episode_actions(tmp_path, guard=False)
    assert len(unguarded) > 1 and len(set(unguarded)) == 1
    guarded = _episode_actions(tmp_path, guard=True)
    assert len(guarded) == len(unguarded) and len(set(guarded)) == len(guarded)


@pytest.mark.slow
def test_in_simulation_grasps_that_lift_nothing_lead_to_a_slide(tmp_path):
    actions = _episode_actions(tmp_path, guard=True, slide_after=2)
    kinds = [action.kind for action in actions]
    assert len(kinds) > 3 and kinds[:3] == [GRASP, GRASP, LEFT_SLIDE]
    assert kinds[3] == GRASP
    assert set(action.kind for action in _episode_actions(tmp_path, guard=True)) == {GRASP}


def test_a_greedy_policy_with_clearance_grasps_where_the_fingers_fit() -> None:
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
    assert GreedyQPolicy(StaticMaps(q)).act(obs, rng).action == Action(GRASP, 0, 54, 54)
    assert clearance_for(config) is None
    on = config.with_overrides(eval={"grasp_clearance": True})
    policy = GreedyQPolicy(StaticMaps(q), clearance=clearance_for(on))
    assert policy.act(obs, rng).action == Action(GRASP, 2, 54, 54)
    # Policies keep the unmasked maps for pictures.
    assert policy.last_q is q
