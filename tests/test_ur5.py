"""UR5 kinematics, URDF and motion: DH FK vs PyBullet, closed-form IK, IK choice, moves."""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pybullet as p
import pytest

from gsctl.core.config import SimConfig, WorkspaceConfig
from gsctl.sim.gripper import FINGER_JOINTS
from gsctl.sim.kinematics import DH, JOINT_LIMITS, JOINT_SPEEDS, PRACTICAL_LIMITS, fk, ik, nearest
from gsctl.sim.urdf import ARM_JOINTS, robot_urdf, write_robot_urdf

SIM = SimConfig()
WS = WorkspaceConfig()
BELT_Z = WS.origin_world[2]
POSITION_TOL = 1e-3
ANGLE_TOL = math.radians(0.5)


def _rotation_angle(a: np.ndarray, b: np.ndarray) -> float:
    """Angle of the rotation taking orientation a to orientation b, radians."""
    cos = (np.trace(a.T @ b) - 1.0) / 2.0
    return math.acos(max(-1.0, min(1.0, cos)))


def _stepper(client: int, log: list | None = None, probe=None):
    def step() -> None:
        p.stepSimulation(physicsClientId=client)
        if log is not None:
            log.append(probe())

    return step


def test_fk_at_zero_is_the_stretched_arm():
    # At q = 0 the DH chain lies along -x: the flange sits at (a2 + a3, -(d4 + d6), d1 - d5).
    T = fk(np.zeros(6))
    expected = [DH.a[1] + DH.a[2], -(DH.d[3] + DH.d[5]), DH.d[0] - DH.d[4]]
    np.testing.assert_allclose(T[:3, 3], expected, atol=1e-12)


@pytest.mark.slow
def test_pybullet_flange_matches_dh_fk(ur5_world):
    client, robot = ur5_world
    rng = np.random.default_rng(0)
    for _ in range(50):
        q = rng.uniform(-math.pi, math.pi, 6)
        robot.reset_q(q)
        expected = robot.base_pose @ fk(q)
        actual = robot.flange_pose()
        assert np.linalg.norm(actual[:3, 3] - expected[:3, 3]) < 1e-4
        assert _rotation_angle(actual[:3, :3], expected[:3, :3]) < 1e-4


@pytest.mark.slow
def test_base_stands_at_belt_height(robot):
    np.testing.assert_allclose(robot.base_pose[:3, 3], [0.0, 0.0, BELT_Z])
    # The pedestal reaches the floor.
    low, high = p.getAABB(robot.body, -1, physicsClientId=robot.client)
    assert low[2] < 0.01
    assert high[2] == pytest.approx(BELT_Z + 0.04, abs=0.01)


def test_ik_round_trip_on_random_poses():
    rng = np.random.default_rng(1)
    for _ in range(200):
        q = rng.uniform(-math.pi, math.pi, 6)
        T = fk(q)
        solutions = ik(T)
        assert solutions, f"no IK solution for reachable q={q}"
        assert len(solutions) <= 8
        for s in solutions:
            F = fk(s)
            assert np.linalg.norm(F[:3, 3] - T[:3, 3]) < POSITION_TOL
            assert _rotation_angle(F[:3, :3], T[:3, :3]) < ANGLE_TOL
        # The sampled configuration itself is one of the solutions (modulo 2 pi).
        gaps = [np.max(np.abs(np.angle(np.exp(1j * (s - q))))) for s in solutions]
        assert min(gaps) < 1e-6


def test_ik_gives_eight_solutions_for_a_generic_pose_and_none_out_of_reach():
    T = fk(np.array([0.3, -1.2, 1.4, -1.0, 0.7, 0.2]))
    solutions = ik(T)
    assert len(solutions) == 8
    distinct = {tuple(np.round(s, 6)) for s in solutions}
    assert len(distinct) == 8
    far = np.eye(4)
    far[:3, 3] = [1.5, 0.0, 0.2]
    assert ik(far) == []


def test_nearest_wraps_toward_reference_and_respects_limits():
    q = np.array([3.0, -1.0, 1.0, 0.0, 0.5, -3.0])
    ref = np.array([-3.0, -1.0, 1.0, 0.0, 0.5, 3.0])
    chosen = nearest([q], ref, JOINT_LIMITS)
    np.testing.assert_allclose(chosen, [3.0 - 2 * math.pi, -1.0, 1.0, 0.0, 0.5, -3.0 + 2 * math.pi])
    # Of two solutions the closer one wins.
    other = ref + 0.1
    np.testing.assert_allclose(nearest([q, other], ref, JOINT_LIMITS), other)
    # A shoulder angle with no 2 pi wrap inside [-pi, 0] is dropped.
    assert (
        nearest([np.array([0.0, 1.0, 0.0, 0.0, 0.0, 0.0])], np.zeros(6), PRACTICAL_LIMITS) is None
    )
    assert nearest([], ref, JOINT_LIMITS) is None
    # Wrapping never leaves the limits even when the reference lies outside them.
    edge = nearest([np.array([0.0, -0.5, 0.0, 0.0, 0.0, 6.0])], np.full(6, 9.0), JOINT_LIMITS)
    assert np.all(edge <= JOINT_LIMITS[:, 1]) and np.all(edge >= JOINT_LIMITS[:, 0])


@pytest.mark.slow
def test_ik_tool_covers_the_workspace(robot):
    rng = np.random.default_rng(2)
    origin = np.asarray(WS.origin_world)
    offsets = np.linspace(-WS.half, WS.half, 5)
    for x in offsets:
        for y in offsets:
            for h in (0.0, 0.1, 0.2, 0.3):
                yaw = rng.uniform(-math.pi, math.pi)
                target = origin + [x, y, h]
                q = robot.ik_tool(target, yaw, q_ref=robot.home_q)
                assert q is not None, f"no IK for tool at {target}, yaw {yaw:.2f}"
                assert np.all(q >= PRACTICAL_LIMITS[:, 0]) and np.all(q <= PRACTICAL_LIMITS[:, 1])
                robot.reset_q(q)
                assert np.linalg.norm(robot.tool_position() - target) < POSITION_TOL
                R = robot.flange_pose()[:3, :3]
                assert R[:, 2] @ [0.0, 0.0, -1.0] > math.cos(ANGLE_TOL)
                jaw = np.array([math.cos(yaw), math.sin(yaw), 0.0])
                assert abs(R[:, 0] @ jaw) > math.cos(ANGLE_TOL)


@pytest.mark.slow
def test_ik_tool_prefers_the_solution_near_the_reference(robot):
    target = np.asarray(WS.origin_world) + [0.05, 0.05, 0.1]
    q1 = robot.ik_tool(target, 0.3, q_ref=robot.home_q)
    q2 = robot.ik_tool(target + [0.005, 0.0, 0.0], 0.3, q_ref=q1)
    assert np.max(np.abs(q2 - q1)) < 0.05
    assert robot.ik_tool([2.0, 0.0, BELT_Z], 0.0) is None


@pytest.mark.slow
def test_home_pose_keeps_the_arm_out_of_the_workspace_view(robot):
    ox, oy, _ = WS.origin_world
    margin = 0.05
    for link in [-1, *range(p.getNumJoints(robot.body, physicsClientId=robot.client))]:
        low, high = p.getAABB(robot.body, link, physicsClientId=robot.client)
        overlaps_x = low[0] < ox + WS.half + margin and high[0] > ox - WS.half - margin
        overlaps_y = low[1] < oy + WS.half + margin and high[1] > oy - WS.half - margin
        assert not (overlaps_x and overlaps_y), f"link {link} over the workspace at home"
    # Raised: the fingertips hang well above the belt.
    assert robot.tool_position()[2] > BELT_Z + 0.15


@pytest.mark.slow
def test_joint_and_link_indices(robot):
    names = [
        p.getJointInfo(robot.body, j, physicsClientId=robot.client)[1].decode()
        for j in robot.arm_joints
    ]
    assert names == list(ARM_JOINTS)
    assert robot.gripper.finger_joints == robot.finger_joints
    finger_names = [
        p.getJointInfo(robot.body, j, physicsClientId=robot.client)[1].decode()
        for j in robot.finger_joints
    ]
    assert finger_names == list(FINGER_JOINTS)
    assert set(robot.arm_joints) < set(robot.link_ids_for_collision)
    assert set(robot.finger_joints) < set(robot.link_ids_for_collision)


@pytest.mark.slow
def test_move_joints_reaches_the_goal_at_the_scaled_rated_speed(ur5_world, robot):
    client, _ = ur5_world
    goal = robot.ik_tool(np.asarray(WS.origin_world) + [0.0, 0.0, 0.15], 0.0)
    speeds: list[np.ndarray] = []
    step = _stepper(client, speeds, robot.qd)
    assert robot.move_joints(goal, step, 5000)
    assert np.max(np.abs(robot.q() - goal)) < 2e-3
    peak = np.max(np.abs(np.array(speeds)), axis=0)
    limit = JOINT_SPEEDS * SIM.joint_speed_scale
    assert np.all(peak <= limit * 1.02)
    # The slowest joint really runs near its limit: the move is not needlessly slow.
    assert np.max(peak / limit) > 0.9


@pytest.mark.slow
def test_move_joints_reports_failure_when_out_of_steps(ur5_world, robot):
    client, _ = ur5_world
    goal = robot.home_q + np.array([1.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    assert not robot.move_joints(goal, _stepper(client), 20)


@pytest.mark.slow
def test_move_linear_follows_a_straight_line(ur5_world, robot):
    client, _ = ur5_world
    start = np.asarray(WS.origin_world) + [0.1, -0.1, 0.2]
    robot.reset_q(robot.ik_tool(start, 0.5))
    goal = start + [-0.05, 0.08, -0.15]
    trace: list[np.ndarray] = []
    ok, reason = robot.move_linear(goal, 0.5, _stepper(client, trace, robot.tool_position), 5000)
    assert (ok, reason) == (True, "reached")
    assert np.linalg.norm(robot.tool_position() - goal) < 1e-3
    direction = (goal - start) / np.linalg.norm(goal - start)
    for point in trace:
        offset = point - start
        assert np.linalg.norm(offset - (offset @ direction) * direction) < 3e-3
    assert abs(robot.tool_yaw() % math.pi - 0.5) < 0.01


@pytest.mark.slow
def test_move_linear_turns_the_jaws_on_the_spot(ur5_world, robot):
    client, _ = ur5_world
    spot = np.asarray(WS.origin_world) + [0.0, 0.1, 0.1]
    robot.reset_q(robot.ik_tool(spot, 0.0))
    ok, reason = robot.move_linear(spot, 1.0, _stepper(client), 5000)
    assert (ok, reason) == (True, "reached")
    assert np.linalg.norm(robot.tool_position() - spot) < 1e-3
    # The jaws are symmetric: yaw 1.0 and 1.0 - pi are the same jaw axis.
    assert abs((robot.tool_yaw() - 1.0 + math.pi / 2) % math.pi - math.pi / 2) < 0.01


@pytest.mark.slow
def test_move_linear_refuses_an_unreachable_line_without_moving(ur5_world, robot):
    client, _ = ur5_world
    q0 = robot.q()
    ok, reason = robot.move_linear([1.5, 0.0, BELT_Z + 0.1], 0.0, _stepper(client), 2000)
    assert (ok, reason) == (False, "unreachable")
    np.testing.assert_allclose(robot.q(), q0)


@pytest.mark.slow
def test_move_linear_stops_on_excessive_force(ur5_world, robot):
    client, _ = ur5_world
    top = BELT_Z + 0.05
    xy = np.asarray(WS.origin_world[:2]) + [0.05, 0.0]
    block = p.createMultiBody(
        0,
        p.createCollisionShape(p.GEOM_BOX, halfExtents=[0.04, 0.04, 0.025], physicsClientId=client),
        basePosition=[xy[0], xy[1], top - 0.025],
        physicsClientId=client,
    )
    try:
        robot.gripper.set_opening(0.0)
        robot.reset_q(robot.ik_tool([xy[0], xy[1], top + 0.05], 0.0))
        ok, reason = robot.move_linear(
            [xy[0], xy[1], top - 0.03], 0.0, _stepper(client), 3000, force_limit=30.0
        )
        assert (ok, reason) == (False, "excessive force")
        assert robot.tool_position()[2] > top - 0.005
    finally:
        p.removeBody(block, physicsClientId=client)
        robot.gripper.set_opening(0.11)


def test_urdf_is_generated_from_the_dh_parameters(tmp_path):
    text = robot_urdf(BELT_Z, SIM)
    assert text.count('type="revolute"') == 6
    assert text.count('type="prismatic"') == 2
    assert f"{DH.a[1]:.9g}" in text and f"{DH.d[0]:.9g}" in text
    first = write_robot_urdf(BELT_Z, SIM, tmp_path)
    again = write_robot_urdf(BELT_Z, SIM, tmp_path)
    assert first == again and first.read_text() == text
    other = write_robot_urdf(0.5, SIM, tmp_path)
    assert other != first
    with pytest.raises(ValueError, match="pedestal"):
        robot_urdf(-0.1, SIM)


def test_kinematics_module_does_not_import_pybullet():
    # A fresh interpreter: this test process has pybullet loaded already.
    code = "import gsctl.sim.kinematics, sys; print('pybullet' in sys.modules)"
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=60
    )
    assert result.stdout.strip() == "False"
