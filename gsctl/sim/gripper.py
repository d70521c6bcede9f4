"""RG2-like parallel-jaw gripper: geometry (URDF text), open/close, the IR beam between the jaws.

The gripper hangs from the UR5's flange inside the robot's own URDF (see
`gsctl.sim.ur5.Robot`). Its frame is the flange frame: z points out of the flange toward
the fingertips, x is the jaw closing axis. Two box fingers ride on two prismatic joints, one
each side of the tool axis, driven symmetrically (position control at `sim.gripper_force`)
and coupled by a gear constraint that keeps their positions equal, as the RG2's linkage does;
joint position s is the distance of a finger's inner face (its pad) from the tool axis, so the
opening between the pads is the sum of the two joint positions, 0 to `MAX_OPENING`.

The tool point lies on the tool axis at the fingertips' level, `TOOL_LENGTH` from the
flange. The RG2 measures about 0.2 m from flange to fingertips; this gripper keeps that length
(coupling + housing + fingers = 0.2 m), which still lets the UR5 reach the far corners of the
workspace at 0.3 m above the belt.

The IR beam is a ray across the gap between the two pads, `BEAM_HEIGHT` above the
fingertips; it is broken when it hits any body other than the robot. Bullet's rays skip a body
they start inside, so the ray runs from inside one pad to inside the other and leaves the
fingers out of its collision mask: an object clamped between the pads breaks it.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from gsctl.core.config import (
    FINGER_THICKNESS_M,
    FINGER_TRAVEL_M,
    FINGER_WIDTH_M,
    GRIPPER_MAX_OPENING_M,
    SimConfig,
)
from gsctl.sim.bullet import p

COUPLING_RADIUS = 0.0375
"""Radius of the flange coupling disc, metres."""
COUPLING_LENGTH = 0.012
"""Thickness of the flange coupling disc, metres."""
HOUSING_SIZE = (0.15, 0.05, 0.108)
"""Housing box (x along the jaw axis, y, z along the tool axis), metres; wide enough to cover
the fingers at full opening."""
HOUSING_MASS = 0.68
"""Housing mass, kg (the RG2 weighs 0.78 kg in all)."""
FINGER_LENGTH = 0.08
"""Finger length along the tool axis, from the housing to the fingertip, metres."""
FINGER_THICKNESS = FINGER_THICKNESS_M
"""Finger thickness along the jaw axis, metres."""
FINGER_WIDTH = FINGER_WIDTH_M
"""Finger (pad) width across the jaw axis, metres."""
FINGER_MASS = 0.05
"""Mass of one finger, kg."""
FINGER_TRAVEL = FINGER_TRAVEL_M
"""Stroke of one finger from the tool axis, metres."""
MAX_OPENING = GRIPPER_MAX_OPENING_M
"""Largest opening between the pads, metres (the RG2's 110 mm)."""
TOOL_LENGTH = COUPLING_LENGTH + HOUSING_SIZE[2] + FINGER_LENGTH
"""Distance from the flange to the tool point (fingertip level), metres."""
BEAM_HEIGHT = 0.01
"""Height of the IR beam above the fingertips, metres."""
BEAM_INSET = FINGER_THICKNESS / 2.0
"""The beam's ends lie this far behind the pads' inner faces, inside the pads, metres; an object
pressed against the pads (even sunk into them a little) then lies wholly between the ends."""
GEAR_MAX_FORCE = 100.0
"""Largest force of the coupling that keeps the two fingers symmetric (the RG2's linkage), N."""
GEAR_ERP = 0.2
"""Error reduction of the finger coupling (fraction of an asymmetry corrected per step)."""
FINGER_COLLISION_GROUP = 1 << 6
"""Collision-filter group of the fingers (they still collide with everything); the beam's ray
mask leaves this group out, so the ray passes through the pads it starts and ends in."""
SETTLED_SPEED = 1e-3
"""A finger moving slower than this has stopped (closed on something or at its target), m/s."""
SETTLED_STEPS = 5
"""Consecutive slow steps after which closing is over."""
MIN_MOTION_STEPS = 10
"""Steps always simulated before the fingers may count as stopped (they start at rest)."""
FINGER_TIMEOUT_FACTOR = 3.0
"""Step cap of open/close, as a multiple of the full stroke's nominal duration."""
OPEN_TOLERANCE = 1e-3
"""Opening within this of the target counts as open, metres."""
HOUSING_COLOR = (0.15, 0.15, 0.15, 1.0)
"""RGBA of the coupling and housing."""
FINGER_COLOR = (0.7, 0.7, 0.72, 1.0)
"""RGBA of the fingers."""
MIN_LINK_MASS = 0.01
"""Mass given to frame-only links (flange, tool point), kg; PyBullet needs a non-zero mass."""
MIN_LINK_INERTIA = 1e-6
"""Diagonal inertia of frame-only links, kg m^2."""


# URDF text helpers, shared with gsctl.sim.urdf.


def _fmt(values: Sequence[float]) -> str:
    return " ".join(f"{float(v):.9g}" for v in values)


def urdf_origin(
    xyz: Sequence[float] = (0.0, 0.0, 0.0), rpy: Sequence[float] = (0.0, 0.0, 0.0)
) -> str:
    """An `<origin>` element."""
    return f'<origin xyz="{_fmt(xyz)}" rpy="{_fmt(rpy)}"/>'


def box_inertia(mass: float, size: Sequence[float]) -> tuple[float, float, float]:
    """Principal inertias (ixx, iyy, izz) of a solid box of `size` (x, y, z) metres, kg m^2."""
    x, y, z = size
    k = mass / 12.0
    return (k * (y * y + z * z), k * (x * x + z * z), k * (x * x + y * y))


def cylinder_inertia(
    mass: float, radius: float, length: float, axis: str
) -> tuple[float, float, float]:
    """Principal inertias of a solid cylinder whose axis is `axis` ('x', 'y' or 'z'), kg m^2."""
    along = 0.5 * mass * radius * radius
    across = mass * (3.0 * radius * radius + length * length) / 12.0
    return {
        "x": (along, across, across),
        "y": (across, along, across),
        "z": (across, across, along),
    }[axis]


def urdf_shape(
    kind: str, dims: Sequence[float], xyz: Sequence[float], rpy: Sequence[float]
) -> dict:
    """One primitive shape of a link: kind 'box' (dims x y z) or 'cylinder' (dims radius length)."""
    return {"kind": kind, "dims": tuple(dims), "xyz": tuple(xyz), "rpy": tuple(rpy)}


def _geometry(shape: dict) -> str:
    dims = shape["dims"]
    if shape["kind"] == "box":
        return f'<geometry><box size="{_fmt(dims)}"/></geometry>'
    if shape["kind"] == "cylinder":
        return f'<geometry><cylinder radius="{dims[0]:.9g}" length="{dims[1]:.9g}"/></geometry>'
    raise ValueError(f"unknown URDF shape kind {shape['kind']!r}")


def urdf_link(
    name: str,
    mass: float,
    com: Sequence[float],
    inertia: Sequence[float],
    shapes: Sequence[dict] = (),
    color: Sequence[float] = (0.6, 0.6, 0.6, 1.0),
) -> str:
    """A `<link>` with an inertial at `com` (principal axes along the link frame) and the
    given shapes as both visual and collision geometry."""
    ixx, iyy, izz = inertia
    parts = [
        f'<link name="{name}">',
        f'<inertial>{urdf_origin(com)}<mass value="{mass:.9g}"/>'
        f'<inertia ixx="{ixx:.9g}" ixy="0" ixz="0" iyy="{iyy:.9g}" iyz="0" izz="{izz:.9g}"/>'
        "</inertial>",
    ]
    for shape in shapes:
        origin = urdf_origin(shape["xyz"], shape["rpy"])
        geometry = _geometry(shape)
        parts.append(
            f"<visual>{origin}{geometry}"
            f'<material name="{name}_color"><color rgba="{_fmt(color)}"/></material></visual>'
        )
        parts.append(f"<collision>{origin}{geometry}</collision>")
    parts.append("</link>")
    return "\n".join(parts)


def urdf_joint(
    name: str,
    kind: str,
    parent: str,
    child: str,
    xyz: Sequence[float] = (0.0, 0.0, 0.0),
    rpy: Sequence[float] = (0.0, 0.0, 0.0),
    axis: Sequence[float] = (0.0, 0.0, 1.0),
    limits: tuple[float, float, float, float] | None = None,
) -> str:
    """A `<joint>`; `limits` = (lower, upper, effort, velocity) for revolute/prismatic joints."""
    parts = [
        f'<joint name="{name}" type="{kind}">',
        f'<parent link="{parent}"/><child link="{child}"/>',
        urdf_origin(xyz, rpy),
    ]
    if kind != "fixed":
        parts.append(f'<axis xyz="{_fmt(axis)}"/>')
    if limits is not None:
        lower, upper, effort, velocity = limits
        parts.append(
            f'<limit lower="{lower:.9g}" upper="{upper:.9g}" effort="{effort:.9g}" '
            f'velocity="{velocity:.9g}"/>'
        )
    parts.append("</joint>")
    return "\n".join(parts)


def frame_link(name: str) -> str:
    """A link without geometry that only marks a frame."""
    return urdf_link(name, MIN_LINK_MASS, (0.0, 0.0, 0.0), (MIN_LINK_INERTIA,) * 3)


GRIPPER_BASE_LINK = "gripper_base"
"""URDF name of the coupling + housing link."""
FINGER_LINKS = ("finger_pos", "finger_neg")
"""URDF names of the finger on the +x side and the finger on the -x side of the jaw axis."""
FINGER_JOINTS = ("finger_pos_joint", "finger_neg_joint")
"""URDF names of the two prismatic finger joints, in the order of FINGER_LINKS."""
TOOL_LINK = "tool"
"""URDF name of the frame-only link at the tool point."""


def gripper_urdf(parent: str, sim: SimConfig) -> str:
    """URDF links and joints of the gripper, attached rigidly to the link `parent` (the flange).

    Joint order (hence PyBullet link order): gripper base, +x finger, -x finger, tool point.
    """
    housing_z = COUPLING_LENGTH + HOUSING_SIZE[2] / 2.0
    base_shapes = [
        urdf_shape(
            "cylinder", (COUPLING_RADIUS, COUPLING_LENGTH), (0, 0, COUPLING_LENGTH / 2.0), (0, 0, 0)
        ),
        urdf_shape("box", HOUSING_SIZE, (0, 0, housing_z), (0, 0, 0)),
    ]
    finger_size = (FINGER_THICKNESS, FINGER_WIDTH, FINGER_LENGTH)
    finger_limits = (0.0, FINGER_TRAVEL, sim.gripper_force, sim.gripper_speed / 2.0)
    parts = [
        urdf_link(
            GRIPPER_BASE_LINK,
            HOUSING_MASS,
            (0.0, 0.0, housing_z),
            box_inertia(HOUSING_MASS, HOUSING_SIZE),
            base_shapes,
            HOUSING_COLOR,
        ),
        urdf_joint("gripper_mount", "fixed", parent, GRIPPER_BASE_LINK),
    ]
    # Finger frames sit on the pad's inner face at the fingertip level, so a joint position
    # is directly the pad's distance from the tool axis.
    for name, joint, sign in zip(FINGER_LINKS, FINGER_JOINTS, (1.0, -1.0), strict=True):
        centre = (sign * FINGER_THICKNESS / 2.0, 0.0, -FINGER_LENGTH / 2.0)
        parts.append(
            urdf_link(
                name,
                FINGER_MASS,
                centre,
                box_inertia(FINGER_MASS, finger_size),
                [urdf_shape("box", finger_size, centre, (0, 0, 0))],
                FINGER_COLOR,
            )
        )
        parts.append(
            urdf_joint(
                joint,
                "prismatic",
                GRIPPER_BASE_LINK,
                name,
                xyz=(0.0, 0.0, TOOL_LENGTH),
                axis=(sign, 0.0, 0.0),
                limits=finger_limits,
            )
        )
    parts.append(frame_link(TOOL_LINK))
    parts.append(
        urdf_joint("tool_joint", "fixed", GRIPPER_BASE_LINK, TOOL_LINK, xyz=(0, 0, TOOL_LENGTH))
    )
    return "\n".join(parts)


class Gripper:
    """The two fingers of a loaded robot body: open, close, opening, IR beam.

    Args:
        client: PyBullet client id.
        body: the robot's body id.
        finger_joints: joint indices of the +x finger and the -x finger.
        sim: cell settings (gripper_force, gripper_speed, finger_friction, time_step).
    """

    def __init__(
        self, client: int, body: int, finger_joints: Sequence[int], sim: SimConfig
    ) -> None:
        if len(finger_joints) != 2:
            raise ValueError(f"a parallel gripper has 2 finger joints, got {list(finger_joints)}")
        self.client = client
        self.body = body
        self.finger_joints = [int(j) for j in finger_joints]
        self.sim = sim
        self._speed = sim.gripper_speed / 2.0
        stroke_steps = FINGER_TRAVEL / self._speed / sim.time_step
        self._max_steps = int(FINGER_TIMEOUT_FACTOR * stroke_steps) + MIN_MOTION_STEPS
        for joint in self.finger_joints:
            p.changeDynamics(
                body,
                joint,
                lateralFriction=sim.finger_friction,
                frictionAnchor=1,
                physicsClientId=client,
            )
            p.setCollisionFilterGroupMask(
                body, joint, FINGER_COLLISION_GROUP, -1, physicsClientId=client
            )
        # Without a coupling the two force-limited fingers could drift together along the jaw
        # axis with a held object; the gear keeps their joint positions equal, like a linkage.
        self._coupling = p.createConstraint(
            body,
            self.finger_joints[0],
            body,
            self.finger_joints[1],
            jointType=p.JOINT_GEAR,
            jointAxis=[1.0, 0.0, 0.0],
            parentFramePosition=[0.0, 0.0, 0.0],
            childFramePosition=[0.0, 0.0, 0.0],
            physicsClientId=client,
        )
        p.changeConstraint(
            self._coupling,
            gearRatio=-1.0,
            maxForce=GEAR_MAX_FORCE,
            erp=GEAR_ERP,
            physicsClientId=client,
        )

    def _command(self, position: float) -> None:
        for joint in self.finger_joints:
            p.setJointMotorControl2(
                self.body,
                joint,
                p.POSITION_CONTROL,
                targetPosition=position,
                force=self.sim.gripper_force,
                maxVelocity=self._speed,
                physicsClientId=self.client,
            )

    def set_opening(self, opening: float) -> None:
        """Teleport the fingers to `opening` (metres, clipped to 0..MAX_OPENING) and hold it."""
        s = float(np.clip(opening, 0.0, MAX_OPENING)) / 2.0
        for joint in self.finger_joints:
            p.resetJointState(self.body, joint, s, 0.0, physicsClientId=self.client)
        self._command(s)

    def open(self, step: Callable[[], None]) -> None:
        """Open fully, stepping physics with `step()` until open (or a step cap)."""
        self._command(FINGER_TRAVEL)
        for _ in range(self._max_steps):
            if self.opening() >= MAX_OPENING - OPEN_TOLERANCE:
                return
            step()

    def close(self, step: Callable[[], None]) -> float:
        """Close at `sim.gripper_force` until the fingers stop; the force stays applied.

        Returns:
            The opening between the pads after closing, metres (near 0 on nothing).
        """
        self._command(0.0)
        slow = 0
        for n in range(self._max_steps):
            step()
            speeds = [
                abs(state[1])
                for state in p.getJointStates(
                    self.body, self.finger_joints, physicsClientId=self.client
                )
            ]
            slow = slow + 1 if max(speeds) < SETTLED_SPEED else 0
            if n >= MIN_MOTION_STEPS and slow >= SETTLED_STEPS:
                break
        return self.opening()

    def opening(self) -> float:
        """Distance between the two pads, metres (0..MAX_OPENING)."""
        states = p.getJointStates(self.body, self.finger_joints, physicsClientId=self.client)
        return float(sum(state[0] for state in states))

    def _beam_ends(self) -> tuple[np.ndarray, np.ndarray]:
        states = p.getLinkStates(
            self.body, self.finger_joints, computeForwardKinematics=1, physicsClientId=self.client
        )
        ends = []
        # Outward along the jaw axis, into the pad: +x in the +x finger, -x in the -x finger.
        for state, outward in zip(states, (1.0, -1.0), strict=True):
            rotation = np.array(p.getMatrixFromQuaternion(state[5])).reshape(3, 3)
            local = np.array([outward * BEAM_INSET, 0.0, -BEAM_HEIGHT])
            ends.append(np.asarray(state[4]) + rotation @ local)
        return ends[0], ends[1]

    def _beam_hit(self) -> int | None:
        ends = self._beam_ends()
        hit = p.rayTest(
            ends[0].tolist(),
            ends[1].tolist(),
            collisionFilterMask=~FINGER_COLLISION_GROUP,
            physicsClientId=self.client,
        )[0]
        body = hit[0]
        if body < 0 or body == self.body:
            return None
        return int(body)

    def beam_broken(self) -> bool:
        """Whether the IR beam between the pads hits a body other than the robot."""
        return self._beam_hit() is not None

    def held_body(self) -> int | None:
        """The body between the jaws: the one breaking the beam, else one touching both pads."""
        hit = self._beam_hit()
        if hit is not None:
            return hit
        touching = [
            {
                c[2]
                for c in p.getContactPoints(
                    bodyA=self.body, linkIndexA=joint, physicsClientId=self.client
                )
                if c[2] != self.body
            }
            for joint in self.finger_joints
        ]
        both = touching[0] & touching[1]
        return int(min(both)) if both else None

    def contact_force(self) -> float:
        """Total contact normal force on the fingers from bodies other than the robot, newtons."""
        total = 0.0
        for joint in self.finger_joints:
            for c in p.getContactPoints(
                bodyA=self.body, linkIndexA=joint, physicsClientId=self.client
            ):
                if c[2] != self.body:
                    total += c[9]
        return total
