"""GraspSlideEnv and the work cell: spaces, scenes, determinism, episode end, belt, basket."""

from __future__ import annotations

import numpy as np
import pybullet as p
import pytest

from gsctl.core.actions import GRASP, LEFT_SLIDE, RIGHT_SLIDE, Action, xy_to_pixel
from gsctl.core.presets import lite, smoke
from gsctl.scenes.scenarios import complicated_scenarios, load_scenario
from gsctl.sim.cell import Cell
from gsctl.sim.env import FEED_ATTEMPTS, FeedError, GraspSlideEnv
from gsctl.sim.shapes import ObjectSpec

INFO_KEYS = {
    "grasped",
    "placed",
    "dropped",
    "changed",
    "reason",
    "lost",
    "objects",
    "objects_left",
    "objects_removed",
    "placed_total",
    "sim_seconds",
    "physics_steps",
    "action_cap",
}

pytestmark = pytest.mark.slow  # every test builds the simulated cell


@pytest.fixture
def env():
    e = GraspSlideEnv(smoke(), seed=0)
    yield e
    e.close()


@pytest.fixture
def lite_env(straight_lite):
    """`lite_env(**sim)`: a lite GraspSlideEnv (straight-line planner), closed after the test."""
    envs: list[GraspSlideEnv] = []

    def make(**sim) -> GraspSlideEnv:
        envs.append(GraspSlideEnv(straight_lite.with_overrides(sim=sim), seed=0))
        return envs[-1]

    yield make
    for env in envs:
        env.close()


def _pixel(env: GraspSlideEnv, x: float, y: float) -> tuple[int, int]:
    return xy_to_pixel(x, y, env.config.workspace)


def test_spaces_and_observation(env):
    obs, info = env.reset(seed=3)
    n = env.config.workspace.pixels
    assert obs["color"].shape == (n, n, 3) and obs["color"].dtype == np.uint8
    assert obs["height"].shape == (n, n) and obs["height"].dtype == np.float32
    assert env.observation_space.contains(obs)
    assert list(env.action_space.nvec) == [3, env.config.model.rotations, n, n]
    assert set(info) >= INFO_KEYS
    assert info["objects"] == env.config.train.objects
    assert obs["height"].max() > 0.02, "the clutter must show in the heightmap"


def _aimed_actions(height: np.ndarray) -> list[Action]:
    """Three actions aimed at the tallest pixel: a slide from beside it, a grasp, a slide."""
    row, col = (int(v) for v in np.unravel_index(np.argmax(height), height.shape))
    n = height.shape[0]
    return [
        Action(RIGHT_SLIDE, 0, row, max(0, col - 3)),
        Action(GRASP, 1, row, col),
        Action(LEFT_SLIDE, 2, min(n - 1, row + 3), col),
    ]


def test_same_seed_same_scene_and_actions_give_same_heightmaps(env):
    runs, changes = [], []
    for _ in range(2):
        obs, _ = env.reset(seed=7)
        heights = [obs["height"]]
        for action in _aimed_actions(obs["height"]):
            obs, _, _, _, info = env.step(action)
            heights.append(obs["height"])
            changes.append(info["changed"])
        runs.append(heights)
    assert any(changes), "the actions must move something for the comparison to mean much"
    for a, b in zip(*runs, strict=True):
        np.testing.assert_array_equal(a, b)
    other, _ = env.reset(seed=8)
    assert not np.array_equal(other["height"], runs[0][0])


def test_determinism_with_ompl_at_lite_resolution():
    env = GraspSlideEnv(lite(), seed=0)
    try:
        assert env.config.sim.planner == "ompl"
        runs = []
        for _ in range(2):
            obs, _ = env.reset(seed=11, options={"objects": 6})
            heights = [obs["height"]]
            for action in _aimed_actions(obs["height"]):
                obs, *_ = env.step(action)
                heights.append(obs["height"])
            runs.append(heights)
        for a, b in zip(*runs, strict=True):
            np.testing.assert_array_equal(a, b)
    finally:
        env.close()


def test_empty_scene_terminates_with_every_info_key(env):
    obs, info = env.reset(seed=0, options={"specs": []})
    assert info["objects"] == 0 and info["objects_left"] == 0
    assert float(obs["height"].max()) == 0.0
    obs, value, terminated, truncated, info = env.step(Action(GRASP, 0, 5, 5))
    assert terminated and not truncated
    assert value == 0.0
    assert set(info) >= INFO_KEYS
    assert isinstance(info["reason"], str)
    assert info["physics_steps"] > 0 and info["sim_seconds"] > 0.0


def test_grasp_step_places_cube_and_clears_workspace(lite_env):
    env = lite_env()
    obs, info = env.reset(seed=0, options={"specs": [ObjectSpec("cube", (0.02, 0.04, 0.0))]})
    row, col = _pixel(env, 0.02, 0.04)
    obs, value, terminated, truncated, info = env.step(Action(GRASP, 0, row, col))
    assert value == 1.0, info["reason"]
    assert info["grasped"] and info["placed"] and not info["dropped"]
    assert terminated and info["objects_left"] == 0 and info["placed_total"] == 1
    assert float(obs["height"].max()) < 0.005


def test_unreachable_pixel_pose_fails_with_reason(lite_env):
    env = lite_env()
    env.reset(seed=0, options={"specs": [ObjectSpec("cube", (0.0, 0.0, 0.0))]})
    env.cell.robot.ik_tool = lambda *args, **kwargs: None
    row, col = _pixel(env, 0.0, 0.0)
    obs, value, terminated, truncated, info = env.step(Action(GRASP, 0, row, col))
    assert value == 0.0 and not terminated
    assert "unreachable" in info["reason"]
    assert info["objects_left"] == 1


def test_an_object_pushed_out_of_the_workspace_fails_the_slide(lite_env):
    env = lite_env()
    edge = env.config.workspace.half - 0.024  # the cube's centre 2.4 cm inside the edge
    specs = [ObjectSpec("cube", (edge, 0.0, 0.0)), ObjectSpec("cube", (-0.1, -0.1, 0.0))]
    env.reset(seed=0, options={"specs": specs})
    row, col = _pixel(env, edge - 0.045, 0.0)
    _, value, terminated, _, info = env.step(Action(RIGHT_SLIDE, 0, row, col))
    assert info["lost"] == 1 and info["objects_removed"] == 1, info["reason"]
    assert info["changed"] and value == 0.0 and not terminated
    assert "left the workspace" in info["reason"]
    assert info["objects_left"] == 1


@pytest.mark.parametrize("rail_height", [0.02, 0.0])
def test_the_rail_keeps_clutter_out_of_the_shoulders_circle(rail_height, lite_env):
    env = lite_env(rail_height=rail_height)
    edge = -(env.config.workspace.half - 0.024)  # 2.4 cm inside the robot-side edge
    specs = [ObjectSpec("cube", (edge, 0.0, 0.0)), ObjectSpec("cube", (0.1, -0.1, 0.0))]
    env.reset(seed=0, options={"specs": specs})
    row, col = _pixel(env, edge + 0.045, 0.0)
    _, _, _, _, info = env.step(Action(LEFT_SLIDE, 0, row, col))  # pushes toward -x
    assert info["changed"], info["reason"]
    if rail_height == 0.0:
        assert info["lost"] == 1  # off the belt's edge, toward the robot's base
        return
    assert info["lost"] == 0 and info["objects_left"] == 2, info["reason"]
    cube = env.cell.objects()[0]
    low_x = p.getAABB(cube, physicsClientId=env.cell.client)[0][0]
    inner_face = env.config.workspace.origin_world[0] - env.config.workspace.half
    assert low_x >= inner_face - 0.003
    assert env.cell.rail in env.cell.obstacles()


def test_the_beam_sees_an_object_against_the_rail_but_not_the_rail():
    cfg = lite()
    cell = Cell(cfg.sim, cfg.workspace, 0)
    try:
        assert not cell.beam_broken()
        half = cfg.workspace.half
        (cube,) = cell.load([ObjectSpec("cube", (-half + 0.026, half - 0.03, 0.0))])
        assert not cell.beam_broken()
        against = cell.to_world(-half + 0.026, -half, 0.025)
        p.resetBasePositionAndOrientation(cube, against, (0, 0, 0, 1), physicsClientId=cell.client)
        assert cell.beam_broken()
    finally:
        cell.close()


def test_no_change_limit_truncates(lite_env):
    env = lite_env(no_change_limit=2)
    env.reset(seed=0, options={"specs": [ObjectSpec("cube", (0.1, 0.1, 0.0))]})
    row, col = _pixel(env, -0.1, -0.1)
    *_, terminated, truncated, info = env.step(Action(GRASP, 0, row, col))
    assert not terminated and not truncated and not info["changed"]
    *_, terminated, truncated, info = env.step(Action(GRASP, 0, row, col))
    assert truncated and not terminated


def test_action_cap_truncates():
    cfg = smoke().with_overrides(sim={"max_actions": 1})
    capped = GraspSlideEnv(cfg, seed=0)
    try:
        _, info = capped.reset(seed=1)
        assert info["action_cap"] == 1
        *_, terminated, truncated, _ = capped.step((GRASP, 0, 0, 0))
        assert truncated or terminated
    finally:
        capped.close()
    uncapped = GraspSlideEnv(cfg.with_overrides(sim={"max_actions": 0}), seed=0)
    try:
        _, info = uncapped.reset(seed=1, options={"objects": 12})
        assert info["action_cap"] == max(30, 3 * 12)
    finally:
        uncapped.close()


def test_reset_options(env):
    _, info = env.reset(seed=2, options={"objects": 2})
    assert info["objects"] == 2
    _, info = env.reset(seed=2, options={"density": "min"})
    assert 6 <= info["objects"] <= 10
    path = complicated_scenarios()[0]
    _, info = env.reset(seed=2, options={"scenario": str(path)})
    assert info["objects"] == len(load_scenario(path, env.config.workspace).objects)
    with pytest.raises(ValueError, match="unknown"):
        env.reset(seed=2, options={"clutter": 3})


def test_malformed_actions_are_refused(env):
    env.reset(seed=0, options={"specs": []})
    n = env.config.workspace.pixels
    with pytest.raises(ValueError):
        env.step((3, 0, 0, 0))
    with pytest.raises(ValueError):
        env.step((GRASP, 0, n, 0))
    with pytest.raises(ValueError):
        env.step((GRASP, 0, 0))


def test_render_frame(env):
    env.reset(seed=0)
    frame = env.render_frame(64, 48)
    assert frame.shape == (48, 64, 3) and frame.dtype == np.uint8


def test_remove_lost_counts_basket_and_floor():
    cfg = smoke()
    cell = Cell(cfg.sim, cfg.workspace, 0)
    try:
        a, b, c = cell.load([ObjectSpec("cube", (x, 0.0, 0.0)) for x in (-0.1, 0.0, 0.1)])
        bx, by = cfg.sim.basket_center
        drop = (bx, by, cfg.sim.basket_floor_z + 0.05)
        p.resetBasePositionAndOrientation(a, drop, (0, 0, 0, 1), physicsClientId=cell.client)
        p.resetBasePositionAndOrientation(
            b, (0.0, 0.8, 0.1), (0, 0, 0, 1), physicsClientId=cell.client
        )
        cell.settle()
        assert cell.in_basket(a) and not cell.in_workspace(b)
        assert cell.remove_lost() == 2
        assert cell.placed_total == 1 and cell.lost_total == 1
        assert cell.objects() == [c]
    finally:
        cell.close()


def test_an_object_lying_across_the_rail_into_the_shoulders_sweep_is_lost():
    cfg = smoke()
    cell = Cell(cfg.sim, cfg.workspace, 0)
    try:
        edge = -cfg.workspace.half
        near, across = cell.load(
            [ObjectSpec("cube", (edge + 0.03, 0.1, 0.0)), ObjectSpec("cuboid", (0.0, -0.05, 0.0))]
        )
        # The cuboid's centre just inside the workspace, its far end over the rail toward
        # the robot, resting on the rail's top.
        centre = cell.to_world(edge + 0.015, 0.0, cfg.sim.rail_height + 0.03)
        p.resetBasePositionAndOrientation(across, centre, (0, 0, 0, 1), physicsClientId=cell.client)
        assert cell.in_workspace(across) and cell.in_shoulder_sweep(across)
        assert cell.in_workspace(near) and not cell.in_shoulder_sweep(near)
        assert cell.remove_lost() == 1 and cell.lost_total == 1
        assert cell.objects() == [near]
    finally:
        cell.close()


def test_belt_feed_carries_objects_in_and_beam_sees_them():
    cfg = smoke().with_overrides(sim={"feed": "belt"})
    cell = Cell(cfg.sim, cfg.workspace, 0)
    try:
        specs = [ObjectSpec("cube", (0.0, 0.05, 0.0)), ObjectSpec("cylinder", (0.1, -0.05, 0.0))]
        bodies = cell.load(specs)
        for body, spec in zip(bodies, specs, strict=True):
            assert cell.in_workspace(body)
            xy = cell.to_workspace(cell.object_center(body))[:2]
            np.testing.assert_allclose(xy, spec.position[:2], atol=0.02)
        assert not cell.beam_broken()
        edge = cell.to_world(0.0, -cfg.workspace.half, 0.025)
        p.resetBasePositionAndOrientation(
            bodies[0], edge, (0, 0, 0, 1), physicsClientId=cell.client
        )
        assert cell.beam_broken()
    finally:
        cell.close()


def test_belt_feed_stops_when_the_beam_breaks():
    cfg = smoke().with_overrides(sim={"feed": "belt"})
    cell = Cell(cfg.sim, cfg.workspace, 0)
    try:
        # Its scene pose overhangs the downstream edge, so the beam stops the belt first.
        (cube,) = cell.load([ObjectSpec("cube", (0.0, -0.21, 0.0))])
        y = cell.to_workspace(cell.object_center(cube))[1]
        front = y - 0.025
        assert -cfg.workspace.half - 0.01 <= front <= -cfg.workspace.half + 0.01
        assert cell.in_workspace(cube)
    finally:
        cell.close()


@pytest.mark.slow
def test_a_jammed_belt_redraws_the_scene_and_never_hangs(monkeypatch):
    cfg = smoke().with_overrides(sim={"feed": "belt"})
    env = GraspSlideEnv(cfg, seed=0)
    try:
        _, info = env.reset(seed=5)
        assert info["reason"] == ""
        objects = info["objects"]
        # A belt that does not move on the first reset: every object stays upstream.
        run_belt, calls = env.cell.run_belt, []

        def jammed_once() -> int:
            calls.append(1)
            return 0 if len(calls) == 1 else run_belt()

        monkeypatch.setattr(env.cell, "run_belt", jammed_once)
        _, info = env.reset(seed=5)
        assert info["reason"].startswith(f"belt feed: {objects} of {objects} objects never")
        assert "scene redrawn from seed" in info["reason"] and len(calls) == 2
        assert info["objects_left"] == info["objects"] and not env.cell.feed_jammed()
        # A belt that never moves: a clear error after FEED_ATTEMPTS scenes, not a hang.
        monkeypatch.setattr(env.cell, "run_belt", lambda: 0)
        with pytest.raises(
            FeedError, match=rf"never reached the workspace .*attempt {FEED_ATTEMPTS}"
        ):
            env.reset(seed=5)
        # A fixed scene would jam again: refused at once.
        with pytest.raises(FeedError, match="attempt 1"):
            env.reset(seed=5, options={"specs": [ObjectSpec("cube", (0.0, 0.0, 0.0))]})
    finally:
        env.close()


def test_removing_an_unseen_object_keeps_the_observation():
    """A placed object leaves the basket without a new capture; the kept heightmaps are
    those a capture without it gives. Removing a visible object forces a new capture."""
    cfg = lite()
    with Cell(cfg.sim, cfg.workspace) as cell:
        seen, unseen = cell.load(
            [ObjectSpec("cube", (0.05, 0.0, 0.0)), ObjectSpec("cube", (-0.1, 0.1, 0.0))]
        )
        bx, by = cfg.sim.basket_center
        p.resetBasePositionAndOrientation(
            unseen,
            (bx, by, cfg.sim.basket_floor_z + 0.03),
            (0, 0, 0, 1),
            physicsClientId=cell.client,
        )
        cell.settle()
        assert cell.in_basket(unseen)
        kept = cell.observe()
        cell.remove(unseen)
        assert cell.observe() is kept
        for a, b in zip(cell.sensor.capture(), kept, strict=True):
            np.testing.assert_array_equal(a, b)
        cell.remove(seen)
        _, height = cell.observe()
        assert not np.any(height > 0.0)
