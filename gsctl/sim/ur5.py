"""UR5 arm in PyBullet: loading its URDF, joint state, IK for the tool, joint / Cartesian motion.

The kinematics (DH parameters, `fk`, closed-form `ik`, `nearest`, limits) live in
`gsctl.sim.kinematics` and the URDF in `gsctl.sim.urdf`; `Robot` loads that URDF into a
client and moves it with position control at the UR5's torques (`JOINT_EFFORTS`) and rated
speeds (`JOINT_SPEEDS`), choosing among IK solutions within `PRACTICAL_LIMITS`.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import numpy as np

from gsctl.core.config import SimConfig, WorkspaceConfig
from gsctl.sim.bullet import p
from gsctl.sim.gripper import (
    FINGER_JOINTS,
    FINGER_LINKS,
    GRIPPER_BASE_LINK,
    MAX_OPENING,
    TOOL_LENGTH,
    TOOL_LINK,
    Gripper,
)
from gsctl.sim.kinematics import (
    JOINT_SPEEDS,
    PRACTICAL_LIMITS,
    fk,
    frozen_array,
    ik,
    invert_pose,
    nearest,
    tool_rotation,
)
from gsctl.sim.urdf import ARM_JOINTS, ARM_LINKS, FLANGE_LINK, JOINT_EFFORTS, write_robot_urdf

HOME_Q = frozen_array(np.radians([0.0, -90.0, 90.0, -90.0, -90.0, 0.0]))
"""Home joints: upper arm vertical, forearm horizontal pointing away from the belt (-x),
fingers down over the floor behind the pedestal; nothing of the arm lies above the workspace."""

POSITION_GAIN = 0.1
"""PyBullet position-control gain (fraction of the position error corrected per step)."""
VELOCITY_GAIN = 1.0
"""PyBullet velocity-control gain of the feed-forward velocity."""
JOINT_TOLERANCE = 2e-3
"""A joint move has arrived when every joint is this close to its target, radians."""
LINEAR_TOLERANCE = 1e-3
"""A straight move has arrived when the tool point is this close to its goal, metres."""
LINEAR_STEP = 0.005
"""Spacing of the IK waypoints along a straight move, metres."""
YAW_STEP = math.radians(2.0)
"""Largest yaw change between IK waypoints of a straight move, radians."""
MAX_WAYPOINT_JUMP = 0.5
"""Largest joint change between neighbouring IK waypoints before a straight move counts as
breaking through a singularity (unreachable), radians."""
TIME_SCALING_PEAK = 1.5
"""Peak / mean velocity ratio of the cubic time scaling of a joint move."""


def _smoothstep(tau: float) -> tuple[float, float]:
    """Cubic time scaling s(tau) = 3 tau^2 - 2 tau^3 and ds/dtau."""
    return tau * tau * (3.0 - 2.0 * tau), 6.0 * tau * (1.0 - tau)


class Robot:
    """The UR5 with its pedestal and gripper, loaded into a PyBullet client.

    The base frame (DH frame 0) sits at world (0, 0, belt height) with the world's axes; the
    pedestal fills the space below it.

    Args:
        client: PyBullet client id.
        sim: cell settings (joint_speed_scale, linear_speed, gripper settings, time_step).
        ws: workspace (its origin's z is the belt height).

    Attributes:
        body: PyBullet body id.
        arm_joints: joint indices of the six arm joints, base to wrist 3.
        finger_joints: joint indices of the +x and -x fingers.
        flange_link, tool_link: link indices of the flange and the tool point.
        home_q: (6,) home joints, radians.
        gripper: the Gripper of this body.
        base_pose: (4, 4) base frame in the world.
    """

    def __init__(self, client: int, sim: SimConfig, ws: WorkspaceConfig) -> None:
        self.client = client
        self.sim = sim
        self.ws = ws
        base_z = float(ws.origin_world[2])
        path = write_robot_urdf(base_z, sim)
        self.body = p.loadURDF(
            str(path),
            basePosition=(0.0, 0.0, base_z),
            useFixedBase=True,
            flags=p.URDF_USE_INERTIA_FROM_FILE,
            physicsClientId=client,
        )
        self.base_pose = np.eye(4)
        self.base_pose[2, 3] = base_z
        self._base_inv = invert_pose(self.base_pose)
        joints, links = {}, {}
        for j in range(p.getNumJoints(self.body, physicsClientId=client)):
            info = p.getJointInfo(self.body, j, physicsClientId=client)
            joints[info[1].decode()] = j
            links[info[12].decode()] = j
        self.arm_joints = [joints[name] for name in ARM_JOINTS]
        self.finger_joints = [joints[name] for name in FINGER_JOINTS]
        self.flange_link = links[FLANGE_LINK]
        self.shoulder_link = links[ARM_LINKS[0]]
        self.tool_link = links[TOOL_LINK]
        self._gripper_links = {links[GRIPPER_BASE_LINK], *(links[name] for name in FINGER_LINKS)}
        self._collision_links = [
            links[name] for name in (*ARM_LINKS, GRIPPER_BASE_LINK, *FINGER_LINKS)
        ]
        self._tool_in_flange = np.eye(4)
        self._tool_in_flange[2, 3] = TOOL_LENGTH
        self._flange_in_tool = invert_pose(self._tool_in_flange)
        self._max_speed = JOINT_SPEEDS * sim.joint_speed_scale
        for j, joint in enumerate(self.arm_joints):
            p.changeDynamics(
                self.body, joint, maxJointVelocity=float(JOINT_SPEEDS[j]), physicsClientId=client
            )
        self.home_q = HOME_Q.copy()
        self.gripper = Gripper(client, self.body, self.finger_joints, sim)
        self.reset_q(self.home_q)
        self.gripper.set_opening(MAX_OPENING)

    @property
    def link_ids_for_collision(self) -> list[int]:
        """Links with collision geometry that move with the arm: six arm links, housing, fingers."""
        return list(self._collision_links)

    # State.

    def q(self) -> np.ndarray:
        """(6,) current arm joint angles, radians."""
        states = p.getJointStates(self.body, self.arm_joints, physicsClientId=self.client)
        return np.array([s[0] for s in states])

    def qd(self) -> np.ndarray:
        """(6,) current arm joint velocities, rad/s."""
        states = p.getJointStates(self.body, self.arm_joints, physicsClientId=self.client)
        return np.array([s[1] for s in states])

    def reset_q(self, q: Sequence[float]) -> None:
        """Teleport the arm to `q` (radians, zero velocity) and hold it there."""
        q = np.asarray(q, dtype=float)
        for joint, value in zip(self.arm_joints, q, strict=True):
            p.resetJointState(self.body, joint, float(value), 0.0, physicsClientId=self.client)
        self._command(q, np.zeros(6))

    def _link_pose(self, link: int) -> tuple[np.ndarray, np.ndarray]:
        state = p.getLinkState(
            self.body, link, computeForwardKinematics=1, physicsClientId=self.client
        )
        rotation = np.array(p.getMatrixFromQuaternion(state[5])).reshape(3, 3)
        return np.asarray(state[4], dtype=float), rotation

    def flange_pose(self) -> np.ndarray:
        """(4, 4) world pose of the flange as PyBullet has it."""
        position, rotation = self._link_pose(self.flange_link)
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = rotation, position
        return T

    def tool_position(self) -> np.ndarray:
        """(3,) world position of the tool point (between the fingertips), metres."""
        return self._link_pose(self.tool_link)[0]

    def tool_yaw(self) -> float:
        """World yaw of the jaw closing axis (the tool's x axis projected on the floor), radians."""
        rotation = self._link_pose(self.tool_link)[1]
        return float(math.atan2(rotation[1, 0], rotation[0, 0]))

    def tool_point(self, q: Sequence[float]) -> np.ndarray:
        """(3,) world position of the tool point at joints `q` (kinematics only), metres."""
        return (self.base_pose @ fk(q) @ self._tool_in_flange)[:3, 3]

    # Kinematics.

    def ik_tool(
        self, pos_world: Sequence[float], yaw: float, q_ref: Sequence[float] | None = None
    ) -> np.ndarray | None:
        """Joints putting the tool point at `pos_world`, fingers straight down, jaws along yaw.

        The jaws are symmetric, so solutions for `yaw` and `yaw + pi` both qualify; the one
        nearest `q_ref` within PRACTICAL_LIMITS wins.

        Args:
            pos_world: (3,) world position of the tool point, metres.
            yaw: world yaw of the jaw closing axis (cos yaw, sin yaw), radians.
            q_ref: (6,) reference joints; default the current joints.

        Returns:
            (6,) joints, radians, or None when out of reach or out of limits.
        """
        q_ref = self.q() if q_ref is None else np.asarray(q_ref, dtype=float)
        candidates: list[np.ndarray] = []
        for turn in (0.0, math.pi):
            target = np.eye(4)
            target[:3, :3] = tool_rotation(yaw + turn)
            target[:3, 3] = np.asarray(pos_world, dtype=float)
            candidates.extend(ik(self._base_inv @ target @ self._flange_in_tool))
        return nearest(candidates, q_ref, PRACTICAL_LIMITS)

    # Motion.

    def _command(self, q: np.ndarray, qd: np.ndarray) -> None:
        for j, joint in enumerate(self.arm_joints):
            p.setJointMotorControl2(
                self.body,
                joint,
                p.POSITION_CONTROL,
                targetPosition=float(q[j]),
                targetVelocity=float(qd[j]),
                force=float(JOINT_EFFORTS[j]),
                maxVelocity=float(self._max_speed[j]),
                positionGain=POSITION_GAIN,
                velocityGain=VELOCITY_GAIN,
                physicsClientId=self.client,
            )

    def _settle(self, q_target: np.ndarray, step: Callable[[], None], steps_left: int) -> bool:
        self._command(q_target, np.zeros(6))
        for _ in range(steps_left):
            if np.max(np.abs(self.q() - q_target)) < JOINT_TOLERANCE:
                return True
            step()
        return bool(np.max(np.abs(self.q() - q_target)) < JOINT_TOLERANCE)

    def move_joints(
        self, q_target: Sequence[float], step: Callable[[], None], max_steps: int
    ) -> bool:
        """Move the arm to `q_target` along the straight joint-space line, with physics.

        All joints start and stop together (cubic time scaling) and the slowest joint peaks at
        `sim.joint_speed_scale` x its rated speed; position control at the UR5's torques.

        Args:
            q_target: (6,) goal joints, radians.
            step: advances the simulation by one physics step.
            max_steps: cap on physics steps.

        Returns:
            True when every joint is within JOINT_TOLERANCE of its goal.
        """
        q_target = np.asarray(q_target, dtype=float)
        q_start = self.q()
        delta = q_target - q_start
        duration = TIME_SCALING_PEAK * float(np.max(np.abs(delta) / self._max_speed))
        n = min(int(math.ceil(duration / self.sim.time_step)), max_steps)
        for k in range(1, n + 1):
            t = k * self.sim.time_step
            s, ds = _smoothstep(min(1.0, t / duration))
            self._command(q_start + s * delta, ds * delta / duration)
            step()
        return self._settle(q_target, step, max_steps - n)

    def _contact_force(self) -> float:
        total = 0.0
        for c in p.getContactPoints(bodyA=self.body, physicsClientId=self.client):
            if c[3] in self._gripper_links and c[2] != self.body:
                total += c[9]
        return total

    def move_linear(
        self,
        pos_world: Sequence[float],
        yaw: float,
        step: Callable[[], None],
        max_steps: int,
        force_limit: float | None = None,
    ) -> tuple[bool, str]:
        """Move the tool point in a straight line to `pos_world`, fingers down, with physics.

        The line is cut into IK waypoints every LINEAR_STEP (the jaw yaw turns from the
        current one to `yaw`, the shorter way modulo a half turn) and tracked at
        `sim.linear_speed`, slower where a joint would exceed its speed limit. The whole line
        is solved before moving: an unreachable line does not move the arm.

        Args:
            pos_world: (3,) world goal of the tool point, metres.
            yaw: jaw yaw at the goal, radians.
            step: advances the simulation by one physics step.
            max_steps: cap on physics steps.
            force_limit: stop when the contact normal force on the gripper (fingers and
                housing, summed over contacts with other bodies) exceeds this, newtons.

        Returns:
            (True, "reached"); (False, "unreachable") when IK fails or jumps along the line;
            (False, "excessive force") when stopped by `force_limit` (the arm holds where it
            is); (False, "timeout") when not arrived within `max_steps`.
        """
        goal = np.asarray(pos_world, dtype=float)
        start = self.tool_position()
        yaw0 = self.tool_yaw()
        turn = (yaw - yaw0 + math.pi / 2.0) % math.pi - math.pi / 2.0
        length = float(np.linalg.norm(goal - start))
        n = max(1, math.ceil(length / LINEAR_STEP), math.ceil(abs(turn) / YAW_STEP))
        path = [self.q()]
        for i in range(1, n + 1):
            f = i / n
            q = self.ik_tool(start + f * (goal - start), yaw0 + f * turn, q_ref=path[-1])
            if q is None or np.max(np.abs(q - path[-1])) > MAX_WAYPOINT_JUMP:
                return False, "unreachable"
            path.append(q)
        seg_time = length / n / self.sim.linear_speed
        durations = [
            max(seg_time, float(np.max(np.abs(b - a) / self._max_speed)), self.sim.time_step)
            for a, b in zip(path[:-1], path[1:], strict=True)
        ]
        dt = self.sim.time_step
        steps = 0
        segment, t_in = 0, 0.0
        while segment < len(durations):
            if steps >= max_steps:
                return False, "timeout"
            t_in += dt
            while segment < len(durations) and t_in > durations[segment]:
                t_in -= durations[segment]
                segment += 1
            if segment == len(durations):
                break
            a, b = path[segment], path[segment + 1]
            f = t_in / durations[segment]
            self._command(a + f * (b - a), (b - a) / durations[segment])
            step()
            steps += 1
            if force_limit is not None and self._contact_force() > force_limit:
                self._command(self.q(), np.zeros(6))
                return False, "excessive force"
        self._command(path[-1], np.zeros(6))
        while steps < max_steps:
            if np.linalg.norm(self.tool_position() - goal) < LINEAR_TOLERANCE:
                return True, "reached"
            step()
            steps += 1
            if force_limit is not None and self._contact_force() > force_limit:
                self._command(self.q(), np.zeros(6))
                return False, "excessive force"
        if np.linalg.norm(self.tool_position() - goal) < LINEAR_TOLERANCE:
            return True, "reached"
        return False, "timeout"
