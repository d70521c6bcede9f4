"""RG2-like gripper: opening range, closing force, friction grasp of a cube, the IR beam."""

from __future__ import annotations

import math

import numpy as np
import pybullet as p
import pytest

from gsctl.core.config import SimConfig, WorkspaceConfig
from gsctl.sim.gripper import MAX_OPENING, TOOL_LENGTH

SIM = SimConfig()
WS = WorkspaceConfig()
BELT_Z = WS.origin_world[2]
CUBE = 0.05
CUBE_MASS = 0.15
CUBE_FRICTION = 0.6
MAX_STEPS = 4000

pytestmark = pytest.mark.slow  # every test drives the gripper in a PyBullet world


@pytest.fixture(scope="module")
def world(ur5_world):
    """(client, robot, plane): the UR5 world with a box under the workspace to grasp on."""
    client, robot = ur5_world
    ox, oy, _ = WS.origin_world
    plane = p.createMultiBody(
        0,
        p.createCollisionShape(
            p.GEOM_BOX, halfExtents=[WS.half + 0.1, WS.half + 0.1, 0.05], physicsClientId=client
        ),
        basePosition=[ox, oy, BELT_Z - 0.05],
        physicsClientId=client,
    )
    return client, robot, plane


def _step(client: int):
    def step() -> None:
        p.stepSimulation(physicsClientId=client)

    return step


def _cube(client: int, xy, yaw: float) -> int:
    body = p.createMultiBody(
        CUBE_MASS,
        p.createCollisionShape(p.GEOM_BOX, halfExtents=[CUBE / 2] * 3, physicsClientId=client),
        basePosition=[xy[0], xy[1], BELT_Z + CUBE / 2],
        baseOrientation=p.getQuaternionFromEuler([0, 0, yaw]),
        physicsClientId=client,
    )
    p.changeDynamics(body, -1, lateralFriction=CUBE_FRICTION, physicsClientId=client)
    return body


def _position(client: int, body: int) -> np.ndarray:
    return np.asarray(p.getBasePositionAndOrientation(body, physicsClientId=client)[0])


def test_tool_point_lies_between_the_fingertips(robot):
    client = robot.client
    for opening in (0.0, 0.04, MAX_OPENING):
        robot.gripper.set_opening(opening)
        assert robot.gripper.opening() == pytest.approx(opening, abs=1e-9)
        tips = [
            np.asarray(p.getLinkState(robot.body, j, 1, 1, physicsClientId=client)[4])
            for j in robot.finger_joints
        ]
        np.testing.assert_allclose((tips[0] + tips[1]) / 2, robot.tool_position(), atol=1e-6)
        assert np.linalg.norm(tips[0] - tips[1]) == pytest.approx(opening, abs=1e-6)
    flange = robot.flange_pose()[:3, 3]
    assert np.linalg.norm(robot.tool_position() - flange) == pytest.approx(TOOL_LENGTH)
    assert 0.15 <= TOOL_LENGTH <= 0.22


def test_finger_pads_grip_with_friction_anchor(robot):
    for joint in robot.finger_joints:
        info = p.getDynamicsInfo(robot.body, joint, physicsClientId=robot.client)
        assert info[1] == pytest.approx(SIM.finger_friction)
        assert 0.8 <= SIM.finger_friction <= 1.0


def test_close_on_nothing_and_open_again(world, robot):
    client = world[0]
    step = _step(client)
    robot.reset_q(robot.ik_tool(np.asarray(WS.origin_world) + [0.0, 0.0, 0.15], 0.0))
    opening = robot.gripper.close(step)
    assert opening < 0.002
    assert not robot.gripper.beam_broken()
    assert robot.gripper.held_body() is None
    robot.gripper.open(step)
    assert robot.gripper.opening() == pytest.approx(MAX_OPENING, abs=0.002)
    assert not robot.gripper.beam_broken()


@pytest.mark.parametrize(
    ("offset", "yaw"),
    [((0.05, 0.05), 0.4), ((-0.15, -0.12), -1.2), ((0.18, 0.15), math.pi / 2)],
)
def test_grasp_lift_and_carry_a_cube(world, robot, offset, yaw):
    client = world[0]
    step = _step(client)
    xy = np.asarray(WS.origin_world[:2]) + offset
    cube = _cube(client, xy, yaw)
    try:
        above = np.array([xy[0], xy[1], BELT_Z + 0.15])
        assert robot.move_joints(robot.ik_tool(above, yaw), step, MAX_STEPS)
        robot.gripper.open(step)
        assert not robot.gripper.beam_broken()
        grip = np.array([xy[0], xy[1], BELT_Z + CUBE - 0.02])
        assert robot.move_linear(grip, yaw, step, MAX_STEPS, force_limit=30.0) == (True, "reached")
        # Open jaws around the cube already interrupt the beam, as a real IR sensor would.
        assert robot.gripper.beam_broken()

        opening = robot.gripper.close(step)
        assert opening == pytest.approx(CUBE, abs=0.003)
        assert robot.gripper.beam_broken()
        assert robot.gripper.held_body() == cube

        z0 = _position(client, cube)[2]
        grip_offset = _position(client, cube) - robot.tool_position()
        lifted = grip + [0.0, 0.0, 0.2]
        assert robot.move_linear(lifted, yaw, step, MAX_STEPS) == (True, "reached")
        assert _position(client, cube)[2] - z0 == pytest.approx(0.2, abs=0.01)

        away = robot.ik_tool(np.asarray(WS.origin_world) + [-0.1, -0.2, 0.3], yaw + 1.0)
        assert robot.move_joints(away, step, MAX_STEPS)
        for _ in range(60):
            step()
        offset = _position(client, cube) - robot.tool_position()
        # Still between the fingers where it was gripped: on the tool axis, its top 2 cm
        # between the pads (the cube's centre just below the fingertips).
        assert np.linalg.norm(offset[:2]) < 0.005
        assert np.linalg.norm(offset - grip_offset) < 0.003
        assert robot.gripper.beam_broken()
        assert robot.gripper.opening() == pytest.approx(CUBE, abs=0.003)

        robot.gripper.open(step)
        for _ in range(120):
            step()
        assert not robot.gripper.beam_broken()
        assert robot.gripper.held_body() is None
        assert _position(client, cube)[2] < BELT_Z + CUBE
    finally:
        p.removeBody(cube, physicsClientId=client)
