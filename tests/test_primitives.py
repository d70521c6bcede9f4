"""Grasp and slide primitives in the simulated cell (lite heightmap, straight-line planner)."""

from __future__ import annotations

import numpy as np
import pytest

from gsctl.core.actions import GRASP, LEFT_SLIDE, RIGHT_SLIDE, outcome_label, reward
from gsctl.sim.cell import Cell
from gsctl.sim.primitives import _Abort, _Motion, grasp, slide
from gsctl.sim.shapes import SHAPES, ObjectSpec

CUBE = SHAPES["cube"].footprint[0]

pytestmark = pytest.mark.slow  # every test drives the simulated cell


@pytest.fixture
def config(straight_lite):
    return straight_lite


@pytest.fixture
def cell(config):
    c = Cell(config.sim, config.workspace, seed=0)
    yield c
    c.close()


def _at_home(cell: Cell) -> bool:
    return bool(np.allclose(cell.robot.q(), cell.robot.home_q, atol=1e-3))


def _xy(cell: Cell, body: int) -> np.ndarray:
    return cell.to_workspace(cell.object_center(body))[:2]


def test_grasp_isolated_cube_places_it(cell, config):
    (cube,) = cell.load([ObjectSpec("cube", (0.05, -0.03, 0.0))])
    outcome = grasp(cell, cell.to_world(0.05, -0.03, CUBE), 0.0)
    assert outcome.kind == GRASP
    assert outcome.grasped and outcome.placed and not outcome.dropped, outcome.reason
    assert outcome.changed
    assert cell.in_basket(cube)
    assert reward(outcome, config.rewards) == 1.0
    assert cell.remove_lost() == 1 and cell.placed_total == 1
    assert _at_home(cell)


def test_grasp_yawed_cuboid_across_its_width(cell):
    yaw_deg = 30.0
    (body,) = cell.load([ObjectSpec("cuboid", (-0.04, 0.06, 0.0), yaw=yaw_deg)])
    # The jaws close across the 5 cm side: perpendicular to the cuboid's long axis.
    outcome = grasp(cell, cell.to_world(-0.04, 0.06, 0.05), np.radians(yaw_deg + 90.0))
    assert outcome.placed, outcome.reason
    assert cell.in_basket(body)


def test_grasp_at_empty_spot_gets_nothing(cell, config):
    (cube,) = cell.load([ObjectSpec("cube", (0.1, 0.1, 0.0))])
    before = _xy(cell, cube)
    outcome = grasp(cell, cell.to_world(-0.1, -0.1, 0.0), 0.0)
    assert not outcome.grasped and not outcome.placed
    assert not outcome.changed
    assert outcome.reason
    assert reward(outcome, config.rewards) == 0.0
    np.testing.assert_allclose(_xy(cell, cube), before, atol=1e-3)
    assert _at_home(cell)


def test_slide_beside_cube_pushes_it(cell, config):
    (cube,) = cell.load([ObjectSpec("cube", (0.0, 0.0, 0.0))])
    before = _xy(cell, cube)
    # Fingertip 2 cm outside the cube's -x face; a right slide at yaw 0 pushes along +x.
    start = -(CUBE / 2.0 + 0.02)
    outcome = slide(cell, cell.to_world(start, 0.0, 0.0), 0.0, "right")
    moved = _xy(cell, cube) - before
    assert outcome.kind == RIGHT_SLIDE
    assert moved[0] >= 0.03, f"cube moved {moved} ({outcome.reason})"
    assert abs(moved[1]) < 0.02
    assert outcome.changed
    assert reward(outcome, config.rewards) == 0.5
    assert reward(outcome, config.rewards, slide_rewards=False) == 0.0
    assert _at_home(cell)


def test_left_slide_pushes_against_the_jaw_axis(cell):
    (cube,) = cell.load([ObjectSpec("cube", (0.0, 0.0, 0.0))])
    before = _xy(cell, cube)
    # Yaw 90 degrees: jaw axis +y, so a left slide pushes toward -y; start above the cube.
    outcome = slide(cell, cell.to_world(0.0, CUBE / 2.0 + 0.02, 0.0), np.pi / 2.0, LEFT_SLIDE)
    moved = _xy(cell, cube) - before
    assert outcome.kind == LEFT_SLIDE
    assert moved[1] <= -0.03, f"cube moved {moved} ({outcome.reason})"
    assert outcome.changed


def test_slide_in_empty_space_changes_nothing(cell):
    (cube,) = cell.load([ObjectSpec("cube", (0.15, 0.15, 0.0))])
    outcome = slide(cell, cell.to_world(-0.1, -0.1, 0.0), 0.0, "left")
    assert not outcome.changed
    assert cell.in_workspace(cube)


def test_wedged_cube_never_raises(cell):
    # Three cubes pressed together along x: the middle one cannot be grasped along x.
    specs = [ObjectSpec("cube", (dx * CUBE, 0.0, 0.0)) for dx in (-1.0, 0.0, 1.0)]
    cell.load(specs)
    outcome = grasp(cell, cell.to_world(0.0, 0.0, CUBE), 0.0)
    # The open fingers come down on the neighbours: the descent stops, the action fails
    # with its reason, nothing moves, and the arm is back home for the next action.
    assert outcome.kind == GRASP and not outcome.grasped and not outcome.changed
    assert outcome_label(outcome) == "stopped_descending", outcome.reason
    assert _at_home(cell)
    assert _at_home(cell)


def test_unreachable_pose_fails_with_reason(cell, monkeypatch):
    cell.load([ObjectSpec("cube", (0.0, 0.0, 0.0))])
    monkeypatch.setattr(cell.robot, "ik_tool", lambda *args, **kwargs: None)
    outcome = grasp(cell, cell.to_world(0.0, 0.0, CUBE), 0.0)
    assert not outcome.grasped
    assert "unreachable" in outcome.reason
    outcome = slide(cell, cell.to_world(0.0, 0.0, CUBE), 0.0, "right")
    assert "unreachable" in outcome.reason
    assert _at_home(cell)


def test_sim_fault_is_reported_not_raised(cell, monkeypatch):
    cell.load([ObjectSpec("cube", (0.0, 0.0, 0.0))])

    def broken(*args, **kwargs):
        raise RuntimeError("motor driver lost")

    monkeypatch.setattr(cell.robot, "move_linear", broken)
    outcome = grasp(cell, cell.to_world(0.0, 0.0, CUBE), 0.0)
    assert "sim fault" in outcome.reason and "motor driver lost" in outcome.reason
    assert _at_home(cell)


def test_slide_rejects_unknown_side(cell):
    with pytest.raises(ValueError, match="left"):
        slide(cell, cell.to_world(0.0, 0.0, 0.0), 0.0, "up")


def test_grasp_with_ompl_planner(config):
    cfg = config.with_overrides(sim={"planner": "ompl"})
    c = Cell(cfg.sim, cfg.workspace, seed=1)
    try:
        (cube,) = c.load([ObjectSpec("cube", (-0.08, 0.08, 0.0), yaw=20.0)])
        outcome = grasp(c, c.to_world(-0.08, 0.08, CUBE), np.radians(20.0))
        assert outcome.placed, outcome.reason
        assert c.in_basket(cube)
    finally:
        c.close()


def test_a_swing_blocked_one_way_is_planned_the_other_way_around(config):
    # Without the rail, a cuboid resting at the belt's robot-side edge lies in the circle the
    # shoulder sweeps: the base cannot turn from home toward the belt through it.
    cfg = config.with_overrides(sim={"rail_height": 0.0})
    cell = Cell(cfg.sim, cfg.workspace, seed=0)
    try:
        cell.load([ObjectSpec("cuboid", (-cfg.workspace.half + 0.01, -0.054, 0.0))])
        motion = _Motion(cell)
        with pytest.raises(_Abort, match="no collision-free path"):
            motion.plan(cell.ready_q, turn_around=False)
        path = motion.plan(cell.ready_q)
        turned = path[-1][0] - cell.ready_q[0]
        assert abs(abs(turned) - 2 * np.pi) < 1e-9
        np.testing.assert_allclose(path[-1][1:], cell.ready_q[1:])
    finally:
        cell.close()
