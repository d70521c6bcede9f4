"""Motion planner: collision checks, RRT-Connect around a wall, the straight-line planner."""

from __future__ import annotations

import time

import numpy as np
import pybullet as p
import pybullet_data
import pytest

from gsctl.sim.planner import (
    CollisionChecker,
    OMPLPlanner,
    StraightLinePlanner,
    interpolate,
    make_planner,
)

MARGIN = 0.01
SLOW_CHECK_S = 2e-4
"""Delay added to each collision check to stand in for a busy machine, seconds."""
RESOLUTION = 0.05
# The wall stands in front of the arm; these two configurations reach around its two sides.
START = np.array([1.2, 0.9, 0.0, -0.6, 0.0, 0.6, 0.0])
GOAL = np.array([-1.2, 0.9, 0.0, -0.6, 0.0, 0.6, 0.0])


@pytest.fixture
def world():
    """A KUKA iiwa (7 joints) with a wall between START and GOAL's straight line."""
    client = p.connect(p.DIRECT)
    p.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=client)
    arm = p.loadURDF("kuka_iiwa/model.urdf", useFixedBase=True, physicsClientId=client)
    shape = p.createCollisionShape(
        p.GEOM_BOX, halfExtents=[0.05, 0.25, 0.6], physicsClientId=client
    )
    wall = p.createMultiBody(0, shape, basePosition=[0.6, 0.0, 0.6], physicsClientId=client)
    joints = list(range(p.getNumJoints(arm, physicsClientId=client)))
    checker = CollisionChecker(client, arm, joints, [wall], MARGIN)
    info = [p.getJointInfo(arm, j, physicsClientId=client) for j in joints]
    lower = np.array([i[8] for i in info])
    upper = np.array([i[9] for i in info])
    yield client, arm, wall, checker, lower, upper
    p.disconnect(client)


def _clear_of(client: int, arm: int, wall: int, q: np.ndarray, joints: list[int]) -> bool:
    for j, v in zip(joints, q, strict=True):
        p.resetJointState(arm, j, float(v), physicsClientId=client)
    return not p.getClosestPoints(arm, wall, 0.0, physicsClientId=client)


@pytest.mark.slow
def test_checker_sees_the_wall(world):
    client, arm, wall, checker, _, _ = world
    assert checker.is_valid(START)
    assert checker.is_valid(GOAL)
    through = np.zeros(7)
    through[1] = 0.9
    assert not checker.is_valid(through), "arm pointing into the wall must collide"
    assert p.getClosestPoints(arm, wall, 0.0, physicsClientId=client)


@pytest.mark.slow
def test_self_collision_detected(world):
    client, arm, wall, checker, _, _ = world
    assert checker.self_pairs, "non-adjacent link pairs must be checked"
    assert checker.is_valid(np.zeros(7))
    folded = np.zeros(7)
    folded[5] = 2.09  # the wrist folds link 6 back onto link 4
    assert not checker.is_valid(folded)
    assert not p.getClosestPoints(arm, wall, MARGIN, physicsClientId=client)


@pytest.mark.slow
def test_box_pre_test_gives_the_exact_answer(world):
    """The bounding-box pre-test only skips queries: every answer equals querying every pair."""
    client, arm, wall, checker, lower, upper = world
    rng = np.random.default_rng(0)
    exact = CollisionChecker(client, arm, checker.joints, [wall], MARGIN)
    exact._boxes_usable = False
    answers = []
    for q in [START, GOAL, *rng.uniform(lower, upper, size=(200, lower.size))]:
        answers.append(checker.is_valid(q))
        assert exact.is_valid(q) == answers[-1]
    assert any(answers) and not all(answers)


@pytest.mark.slow
def test_straight_line_refuses_the_wall(world):
    _, _, _, checker, _, _ = world
    planner = StraightLinePlanner(checker.is_valid, RESOLUTION)
    assert planner.plan(START, GOAL) is None
    near = START.copy()
    near[0] -= 0.3
    path = planner.plan(START, near)
    assert path is not None
    np.testing.assert_allclose(path[0], START)
    np.testing.assert_allclose(path[-1], near)


@pytest.mark.slow
def test_ompl_path_is_collision_free(world):
    client, arm, wall, checker, lower, upper = world
    planner = OMPLPlanner(lower, upper, checker.is_valid, seed=3, resolution=RESOLUTION)
    path = planner.plan(START, GOAL, time_limit=5.0)
    assert path is not None, planner.last_status
    assert planner.last_status != "straight line", "the wall must force a detour"
    np.testing.assert_allclose(path[0], START)
    np.testing.assert_allclose(path[-1], GOAL)
    steps = np.abs(np.diff(np.array(path), axis=0)).max(axis=1)
    assert steps.max() <= RESOLUTION + 1e-9
    assert checker.path_is_valid(path)
    joints = checker.joints
    assert all(_clear_of(client, arm, wall, q, joints) for q in path)


@pytest.mark.slow
def test_ompl_is_deterministic_for_a_seed(world):
    _, _, _, checker, lower, upper = world
    paths = []
    for _ in range(2):
        planner = OMPLPlanner(lower, upper, checker.is_valid, seed=11, resolution=RESOLUTION)
        paths.append(planner.plan(START, GOAL, time_limit=5.0))
    assert paths[0] is not None and paths[1] is not None
    assert len(paths[0]) == len(paths[1])
    np.testing.assert_array_equal(np.array(paths[0]), np.array(paths[1]))


@pytest.mark.slow
def test_a_search_ends_at_its_check_budget_however_slow_the_checks(world):
    _, _, _, checker, lower, upper = world

    def slow(q: np.ndarray) -> bool:
        time.sleep(SLOW_CHECK_S)
        return checker.is_valid(q)

    def search(is_valid, max_checks):
        planner = OMPLPlanner(lower, upper, is_valid, seed=5, resolution=RESOLUTION)
        return planner.plan(START, GOAL, time_limit=60.0, max_checks=max_checks), planner

    path, planner = search(checker.is_valid, None)
    needed = planner.last_checks
    assert path is not None and needed > 0
    # A third of the checks the search needed: it gives up, on a fast and on a slow machine.
    for is_valid in (checker.is_valid, slow):
        cut, planner = search(is_valid, needed // 3)
        assert cut is None and needed // 3 <= planner.last_checks < needed
    # Enough checks: the same path as without a budget, slow checks or not.
    for is_valid in (checker.is_valid, slow):
        again, _ = search(is_valid, 10 * needed)
        np.testing.assert_array_equal(np.array(again), np.array(path))


@pytest.mark.slow
def test_ompl_refuses_invalid_goal(world):
    _, _, _, checker, lower, upper = world
    planner = OMPLPlanner(lower, upper, checker.is_valid, seed=0)
    through = np.zeros(7)
    through[1] = 0.9
    assert planner.plan(START, through, time_limit=0.2) is None
    outside = START.copy()
    outside[0] = upper[0] + 0.1
    assert planner.plan(START, outside, time_limit=0.2) is None


def test_interpolate_steps_and_ends():
    a, b = np.zeros(3), np.array([0.1, -0.35, 0.0])
    path = interpolate(a, b, 0.05)
    assert len(path) == 8
    np.testing.assert_allclose(path[-1], b)
    assert np.abs(np.diff(np.array(path), axis=0)).max() <= 0.05 + 1e-12


def test_make_planner_kinds():
    def ok(q):
        return True

    assert isinstance(make_planner("straight", [-1], [1], ok), StraightLinePlanner)
    assert isinstance(make_planner("ompl", [-1], [1], ok), OMPLPlanner)
    with pytest.raises(ValueError, match="unknown planner"):
        make_planner("prm", [-1], [1], ok)


@pytest.mark.slow
def test_ur5_plans_over_a_wall():
    from gsctl.core.presets import lite
    from gsctl.sim.ur5 import PRACTICAL_LIMITS, Robot

    cfg = lite()
    client = p.connect(p.DIRECT)
    try:
        robot = Robot(client, cfg.sim, cfg.workspace)
        shape = p.createCollisionShape(
            p.GEOM_BOX, halfExtents=[0.2, 0.02, 0.15], physicsClientId=client
        )
        wall = p.createMultiBody(0, shape, basePosition=[0.45, 0.0, 0.45], physicsClientId=client)
        links = robot.link_ids_for_collision
        checker = CollisionChecker(client, robot.body, robot.arm_joints, [wall], MARGIN, links)
        # Elbow-up poses on the two sides of the wall, fingers down 10 cm above the belt.
        reference = np.array([2.9, -1.67, 1.87, -1.78, -1.57, -1.82])
        start = robot.ik_tool([0.45, -0.15, 0.4], 0.0, q_ref=reference)
        goal = robot.ik_tool([0.45, 0.15, 0.4], 0.0, q_ref=reference)
        assert start is not None and goal is not None
        assert StraightLinePlanner(checker.is_valid, RESOLUTION).plan(start, goal) is None
        lower, upper = PRACTICAL_LIMITS[:, 0], PRACTICAL_LIMITS[:, 1]
        planner = OMPLPlanner(lower, upper, checker.is_valid, seed=1, resolution=0.02)
        path = planner.plan(start, goal, time_limit=5.0)
        assert path is not None, planner.last_status
        np.testing.assert_allclose(path[0], start)
        np.testing.assert_allclose(path[-1], goal)
        for q in path:
            checker.set_joints(q)
            for point in p.getClosestPoints(robot.body, wall, 0.0, physicsClientId=client):
                assert point[3] not in links, f"link {point[3]} touches the wall at {q}"
    finally:
        p.disconnect(client)
