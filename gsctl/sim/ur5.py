"""UR5 arm: published DH kinematics, closed-form IK, its URDF, and joint / Cartesian motion.

Kinematics use the UR5's standard Denavit-Hartenberg parameters (`DH`): the flange pose in
the base frame is `A_1(q_1) ... A_6(q_6)` with `A_i = Rz(q_i) Tz(d_i) Tx(a_i) Rx(alpha_i)`.
The base frame is DH frame 0: origin on the base's mounting surface, z up along joint 1. At
q = 0 the arm lies stretched along the base's -x axis.

The URDF is written by `robot_urdf` from the same parameters, so PyBullet's link frames
reproduce `fk` exactly: URDF link i (i = 1..6) is DH frame i-1 turned by q_i about its z axis,
and the fixed transform `Tz(d_i) Tx(a_i) Rx(alpha_i)` is the origin of the next joint. The root
link holds the pedestal (from the floor up to the base) and the UR5's fixed base housing; the
RG2-like gripper of `gsctl.sim.gripper` hangs from the flange. Link geometry is simple
cylinders along the real arm's offsets (upper arm 0.136 m and forearm 0.016 m along the
shoulder axis); masses and centres of mass are the published UR5 dynamics parameters,
inertias those of solid cylinders of that mass.

Joint data (UR5 data sheet): every joint turns +/- 360 degrees (`JOINT_LIMITS`) at up to
180 deg/s (`JOINT_SPEEDS`); torques 150 N m (base, shoulder, elbow) and 28 N m (wrists)
(`JOINT_EFFORTS`). For choosing among IK solutions the robot uses `PRACTICAL_LIMITS`, a subset
of the real range: the shoulder stays in [-pi, 0] (the elbow above the shoulder, never swung
down toward the belt or the pedestal) and the elbow in [-pi, pi].
"""

from __future__ import annotations

import hashlib
import math
import os
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pybullet as p

from gsctl.config import SimConfig, WorkspaceConfig
from gsctl.sim.gripper import (
    FINGER_JOINTS,
    FINGER_LINKS,
    GRIPPER_BASE_LINK,
    MAX_OPENING,
    TOOL_LENGTH,
    TOOL_LINK,
    Gripper,
    cylinder_inertia,
    frame_link,
    gripper_urdf,
    urdf_joint,
    urdf_link,
    urdf_shape,
)


@dataclass(frozen=True)
class DHParameters:
    """Standard Denavit-Hartenberg parameters of a 6-joint arm (metres, radians)."""

    d: tuple[float, ...]
    """Offsets along the previous z axis, metres."""
    a: tuple[float, ...]
    """Lengths along the new x axis, metres."""
    alpha: tuple[float, ...]
    """Twists about the new x axis, radians."""


DH = DHParameters(
    d=(0.089159, 0.0, 0.0, 0.10915, 0.09465, 0.0823),
    a=(0.0, -0.425, -0.39225, 0.0, 0.0, 0.0),
    alpha=(math.pi / 2.0, 0.0, 0.0, math.pi / 2.0, -math.pi / 2.0, 0.0),
)
"""The UR5's published DH parameters."""


def _frozen(values) -> np.ndarray:
    array = np.array(values, dtype=float)
    array.setflags(write=False)
    return array


TWO_PI = 2.0 * math.pi
JOINT_LIMITS = _frozen([[-TWO_PI, TWO_PI]] * 6)
"""(6, 2) lower and upper joint limits, radians: the UR5's +/- 360 degrees on every joint."""
PRACTICAL_LIMITS = _frozen(
    [
        [-TWO_PI, TWO_PI],
        [-math.pi, 0.0],
        [-math.pi, math.pi],
        [-TWO_PI, TWO_PI],
        [-TWO_PI, TWO_PI],
        [-TWO_PI, TWO_PI],
    ]
)
"""(6, 2) limits used to choose IK solutions: shoulder in [-pi, 0] keeps the elbow above the
shoulder; elbow in [-pi, pi]; the others as JOINT_LIMITS."""
JOINT_SPEEDS = _frozen([math.radians(180.0)] * 6)
"""(6,) rated joint speeds, rad/s (UR5 data sheet: 180 deg/s on every joint)."""
JOINT_EFFORTS = _frozen([150.0, 150.0, 150.0, 28.0, 28.0, 28.0])
"""(6,) joint torque limits, N m."""
LINK_MASSES = (3.7, 8.393, 2.33, 1.219, 1.219, 0.1879)
"""Masses of links 1..6 (shoulder .. wrist 3), kg (published UR5 dynamics)."""
LINK_COMS = (
    (0.0, -0.02561, 0.00193),
    (0.2125, 0.0, 0.11336),
    (0.15, 0.0, 0.0265),
    (0.0, -0.0018, 0.01634),
    (0.0, 0.0018, 0.01634),
    (0.0, 0.0, -0.001159),
)
"""Centres of mass of links 1..6 in DH frames 1..6, metres (published UR5 dynamics)."""
BASE_MASS = 4.0
"""Mass of the fixed base housing, kg."""
BASE_RADIUS = 0.075
"""Radius of the base housing, metres (the UR5's 149 mm foot)."""
BASE_HEIGHT = 0.04
"""Height of the fixed base housing above the mounting surface, metres."""
PEDESTAL_RADIUS = 0.1
"""Radius of the pedestal cylinder under the base, metres."""
SHOULDER_RADIUS = 0.06
"""Radius of the shoulder housings, metres."""
SHOULDER_SPAN = (0.04, -0.18)
"""Extent of the shoulder-joint housing along the shoulder axis' link-1 y coordinate, metres."""
UPPER_ARM_RADIUS = 0.045
"""Radius of the upper-arm tube, metres."""
UPPER_ARM_OFFSET = 0.13585
"""Offset of the upper-arm tube along the shoulder axis, metres."""
ELBOW_RADIUS = 0.05
"""Radius of the elbow housing, metres."""
ELBOW_SPAN = (-0.025, 0.18)
"""Extent of the elbow housing along the elbow axis, metres."""
FOREARM_RADIUS = 0.035
"""Radius of the forearm tube, metres."""
FOREARM_OFFSET = 0.01615
"""Offset of the forearm tube along the elbow axis (0.13585 - 0.1197), metres."""
WRIST_RADIUS = 0.04
"""Radius of the wrist housings, metres."""
WRIST_OVERHANG = 0.04
"""How far the wrist housings reach past their joint axes, metres."""
FLANGE_RADIUS = 0.0375
"""Radius of the wrist-3 housing and tool flange, metres."""
ARM_COLOR = (0.55, 0.65, 0.75, 1.0)
"""RGBA of the arm links."""
JOINT_COLOR = (0.25, 0.3, 0.4, 1.0)
"""RGBA of the base, shoulder and wrist housings."""
PEDESTAL_COLOR = (0.35, 0.35, 0.38, 1.0)
"""RGBA of the pedestal."""

HOME_Q = _frozen(np.radians([0.0, -90.0, 90.0, -90.0, -90.0, 0.0]))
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
URDF_DIR_NAME = "gsctl-urdf"
"""Folder under the system temp directory where generated URDFs are cached."""


def _dh_matrix(i: int, theta: float) -> np.ndarray:
    ct, st = math.cos(theta), math.sin(theta)
    ca, sa = math.cos(DH.alpha[i]), math.sin(DH.alpha[i])
    a, d = DH.a[i], DH.d[i]
    return np.array(
        [
            [ct, -st * ca, st * sa, a * ct],
            [st, ct * ca, -ct * sa, a * st],
            [0.0, sa, ca, d],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )


def _inverse(pose: np.ndarray) -> np.ndarray:
    rotation = pose[:3, :3]
    out = np.eye(4)
    out[:3, :3] = rotation.T
    out[:3, 3] = -rotation.T @ pose[:3, 3]
    return out


def fk(q: Sequence[float]) -> np.ndarray:
    """Flange pose in the base frame.

    Args:
        q: (6,) joint angles, radians.

    Returns:
        (4, 4) homogeneous transform of the flange (DH frame 6) in the base frame, metres.
    """
    q = np.asarray(q, dtype=float)
    if q.shape != (6,):
        raise ValueError(f"fk needs 6 joint angles, got shape {q.shape}")
    T = np.eye(4)
    for i in range(6):
        T = T @ _dh_matrix(i, q[i])
    return T


def _wrap(angle: float) -> float:
    return (angle + math.pi) % TWO_PI - math.pi


def ik(T: np.ndarray) -> list[np.ndarray]:  # noqa: N803 (the agreed name)
    """All closed-form inverse-kinematics solutions for a flange pose.

    Up to 8 solutions: shoulder left/right x wrist up/down x elbow up/down. At the wrist
    singularity (sin q5 = 0) q6 is free and set to 0.

    Args:
        T: (4, 4) flange pose in the base frame, metres.

    Returns:
        (6,) joint vectors in (-pi, pi], radians; empty when the pose is out of reach.
    """
    T = np.asarray(T, dtype=float)
    if T.shape != (4, 4):
        raise ValueError(f"ik needs a (4, 4) pose, got shape {T.shape}")
    d1, _, _, d4, d5, d6 = DH.d
    a2, a3 = DH.a[1], DH.a[2]
    (xx, yx, zx, px_), (xy, yy, zy, py_), (xz, yz, zz, pz_), _ = T.tolist()
    # Wrist centre (frame 5 origin): back from the flange along its z axis.
    p5x, p5y = px_ - d6 * zx, py_ - d6 * zy
    r = math.hypot(p5x, p5y)
    if r < abs(d4):
        return []
    phi = math.atan2(p5y, p5x)
    psi = math.acos(min(1.0, d4 / r))
    solutions = []
    for shoulder in (1.0, -1.0):
        t1 = phi + shoulder * psi + math.pi / 2.0
        s1, c1 = math.sin(t1), math.cos(t1)
        # The flange's offset along the shoulder axis z1 = (s1, -c1, 0) fixes q5.
        c5 = (px_ * s1 - py_ * c1 - d4) / d6
        if abs(c5) > 1.0 + 1e-9:
            continue
        for wrist in (1.0, -1.0):
            t5 = wrist * math.acos(max(-1.0, min(1.0, c5)))
            s5 = math.sin(t5)
            if abs(s5) < 1e-12:
                t6 = 0.0
            else:
                # z1 seen from the flange frame is (s5 c6, -s5 s6, c5).
                wx = xx * s1 - xy * c1
                wy = yx * s1 - yy * c1
                t6 = math.atan2(-wy / s5, wx / s5)
            s6, c6 = math.sin(t6), math.cos(t6)
            # Frame 4: origin p4 = p6 - d6 z6 - d5 z4 with z4 = -(s6 x6 + c6 y6), and
            # x4 = c5 (c6 x6 - s6 y6) - s5 z6; both expressed in frame 1 below.
            p4x = px_ - d6 * zx + d5 * (s6 * xx + c6 * yx)
            p4y = py_ - d6 * zy + d5 * (s6 * xy + c6 * yy)
            p4z = pz_ - d6 * zz + d5 * (s6 * xz + c6 * yz)
            x4x = c5 * (c6 * xx - s6 * yx) - s5 * zx
            x4y = c5 * (c6 * xy - s6 * yy) - s5 * zy
            x4z = c5 * (c6 * xz - s6 * yz) - s5 * zz
            px, py = c1 * p4x + s1 * p4y, p4z - d1
            c3 = (px * px + py * py - a2 * a2 - a3 * a3) / (2.0 * a2 * a3)
            if abs(c3) > 1.0 + 1e-9:
                continue
            t234 = math.atan2(x4z, c1 * x4x + s1 * x4y)
            for elbow in (1.0, -1.0):
                t3 = elbow * math.acos(max(-1.0, min(1.0, c3)))
                t2 = math.atan2(py, px) - math.atan2(a3 * math.sin(t3), a2 + a3 * math.cos(t3))
                t4 = t234 - t2 - t3
                solutions.append(np.array([_wrap(t) for t in (t1, t2, t3, t4, t5, t6)]))
    return solutions


def nearest(
    solutions: Sequence[np.ndarray], q_ref: Sequence[float], limits: np.ndarray = JOINT_LIMITS
) -> np.ndarray | None:
    """The solution closest to `q_ref` after wrapping each joint by 2 pi toward it.

    Each joint takes the value `q_i + 2 pi k` within `limits` nearest to `q_ref_i`; a solution
    with a joint that fits no such value is dropped. Distance is Euclidean in joint space.

    Args:
        solutions: candidate (6,) joint vectors, radians.
        q_ref: (6,) reference joints, radians.
        limits: (6, 2) lower / upper limits, radians.

    Returns:
        (6,) joints, or None when no solution fits the limits.
    """
    if len(solutions) == 0:
        return None
    q_ref = np.asarray(q_ref, dtype=float)
    limits = np.asarray(limits, dtype=float)
    lower, upper = limits[:, 0], limits[:, 1]
    q = np.asarray(solutions, dtype=float).reshape(-1, 6)
    # |q + 2 pi k - q_ref| is convex in k: the nearest feasible k is the clamped nearest k.
    k_low = np.ceil((lower - q) / TWO_PI - 1e-12)
    k_high = np.floor((upper - q) / TWO_PI + 1e-12)
    feasible = np.all(k_low <= k_high, axis=1)
    if not np.any(feasible):
        return None
    k = np.clip(np.round((q_ref - q) / TWO_PI), k_low, k_high)
    wrapped = np.clip(q + TWO_PI * k, lower, upper)
    dist = np.where(feasible, np.linalg.norm(wrapped - q_ref, axis=1), np.inf)
    return wrapped[int(np.argmin(dist))].copy()


def tool_rotation(yaw: float) -> np.ndarray:
    """(3, 3) world orientation of the tool: fingers down, jaws along (cos yaw, sin yaw)."""
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, s, 0.0], [s, -c, 0.0], [0.0, 0.0, -1.0]])


def _link_frame_origins() -> list[tuple[tuple[float, float, float], tuple[float, float, float]]]:
    """(xyz, rpy) of the fixed part Tz(d_i) Tx(a_i) Rx(alpha_i) of each DH transform."""
    return [((DH.a[i], 0.0, DH.d[i]), (DH.alpha[i], 0.0, 0.0)) for i in range(6)]


def _com_in_link(i: int) -> tuple[float, float, float]:
    """Centre of mass of link i+1 in its URDF frame (= DH frame i+1 before the fixed offset)."""
    c = np.asarray(LINK_COMS[i])
    ca, sa = math.cos(DH.alpha[i]), math.sin(DH.alpha[i])
    rotated = np.array([c[0], ca * c[1] - sa * c[2], sa * c[1] + ca * c[2]])
    return tuple(float(v) for v in np.array([DH.a[i], 0.0, DH.d[i]]) + rotated)


ARM_LINKS = ("shoulder", "upper_arm", "forearm", "wrist_1", "wrist_2", "wrist_3")
"""URDF names of the six moving arm links."""
ARM_JOINTS = (
    "shoulder_pan_joint",
    "shoulder_lift_joint",
    "elbow_joint",
    "wrist_1_joint",
    "wrist_2_joint",
    "wrist_3_joint",
)
"""URDF names of the six arm joints."""
ROOT_LINK = "pedestal"
"""URDF name of the root link (pedestal + fixed base housing)."""
FLANGE_LINK = "flange"
"""URDF name of the frame-only flange link (DH frame 6)."""


def _arm_link_shapes() -> list[
    tuple[list[dict], tuple[float, float, float], tuple[float, float, float]]
]:
    """(shapes, inertia, color) of links 1..6 in their URDF frames."""
    d1, _, _, d4, d5, d6 = DH.d
    a2, a3 = DH.a[1], DH.a[2]
    along_x = (0.0, math.pi / 2.0, 0.0)
    along_y = (math.pi / 2.0, 0.0, 0.0)
    flat = (0.0, 0.0, 0.0)
    shoulder_len = SHOULDER_SPAN[0] - SHOULDER_SPAN[1]
    elbow_len = ELBOW_SPAN[1] - ELBOW_SPAN[0]
    wrist1_len = d4 + 2.0 * WRIST_OVERHANG
    wrist2_len = d5 + 2.0 * WRIST_OVERHANG
    wrist3_len = d6 + WRIST_OVERHANG
    m = LINK_MASSES
    return [
        (
            [
                urdf_shape(
                    "cylinder",
                    (SHOULDER_RADIUS, d1 - BASE_HEIGHT),
                    (0, 0, (d1 + BASE_HEIGHT) / 2),
                    flat,
                ),
                urdf_shape(
                    "cylinder",
                    (SHOULDER_RADIUS, shoulder_len),
                    (0, sum(SHOULDER_SPAN) / 2.0, d1),
                    along_y,
                ),
            ],
            cylinder_inertia(m[0], SHOULDER_RADIUS, shoulder_len, "y"),
            JOINT_COLOR,
        ),
        (
            [
                urdf_shape(
                    "cylinder",
                    (UPPER_ARM_RADIUS, abs(a2)),
                    (a2 / 2.0, 0, UPPER_ARM_OFFSET),
                    along_x,
                ),
                urdf_shape(
                    "cylinder", (ELBOW_RADIUS, elbow_len), (a2, 0, sum(ELBOW_SPAN) / 2.0), flat
                ),
            ],
            cylinder_inertia(m[1], UPPER_ARM_RADIUS, abs(a2), "x"),
            ARM_COLOR,
        ),
        (
            [
                urdf_shape(
                    "cylinder", (FOREARM_RADIUS, abs(a3)), (a3 / 2.0, 0, FOREARM_OFFSET), along_x
                )
            ],
            cylinder_inertia(m[2], FOREARM_RADIUS, abs(a3), "x"),
            ARM_COLOR,
        ),
        (
            [urdf_shape("cylinder", (WRIST_RADIUS, wrist1_len), (0, 0, d4 / 2.0), flat)],
            cylinder_inertia(m[3], WRIST_RADIUS, wrist1_len, "z"),
            JOINT_COLOR,
        ),
        (
            [urdf_shape("cylinder", (WRIST_RADIUS, wrist2_len), (0, 0, d5 / 2.0), flat)],
            cylinder_inertia(m[4], WRIST_RADIUS, wrist2_len, "z"),
            JOINT_COLOR,
        ),
        (
            [
                urdf_shape(
                    "cylinder",
                    (FLANGE_RADIUS, wrist3_len),
                    (0, 0, (d6 - WRIST_OVERHANG) / 2.0),
                    flat,
                )
            ],
            cylinder_inertia(m[5], FLANGE_RADIUS, wrist3_len, "z"),
            JOINT_COLOR,
        ),
    ]


def robot_urdf(pedestal_height: float, sim: SimConfig) -> str:
    """URDF text of the pedestal, the UR5 and the RG2-like gripper.

    Args:
        pedestal_height: height of the base's mounting surface above the floor, metres.
        sim: cell settings (gripper force and speed).
    """
    if pedestal_height < 0.0:
        raise ValueError(f"pedestal height must be >= 0, got {pedestal_height}")
    root_shapes = [
        urdf_shape("cylinder", (BASE_RADIUS, BASE_HEIGHT), (0, 0, BASE_HEIGHT / 2.0), (0, 0, 0)),
    ]
    if pedestal_height > 0.0:
        root_shapes.append(
            urdf_shape(
                "cylinder",
                (PEDESTAL_RADIUS, pedestal_height),
                (0, 0, -pedestal_height / 2.0),
                (0, 0, 0),
            )
        )
    parts = [
        '<?xml version="1.0"?>',
        '<robot name="ur5_rg2">',
        urdf_link(
            ROOT_LINK,
            BASE_MASS,
            (0.0, 0.0, 0.0),
            cylinder_inertia(BASE_MASS, BASE_RADIUS, BASE_HEIGHT, "z"),
            root_shapes,
            PEDESTAL_COLOR,
        ),
    ]
    origins = _link_frame_origins()
    parent = ROOT_LINK
    parent_origin = ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    for i, (shapes, inertia, color) in enumerate(_arm_link_shapes()):
        parts.append(
            urdf_link(ARM_LINKS[i], LINK_MASSES[i], _com_in_link(i), inertia, shapes, color)
        )
        limits = (JOINT_LIMITS[i, 0], JOINT_LIMITS[i, 1], JOINT_EFFORTS[i], JOINT_SPEEDS[i])
        parts.append(
            urdf_joint(
                ARM_JOINTS[i], "revolute", parent, ARM_LINKS[i], *parent_origin, limits=limits
            )
        )
        parent, parent_origin = ARM_LINKS[i], origins[i]
    parts.append(frame_link(FLANGE_LINK))
    parts.append(urdf_joint("flange_joint", "fixed", parent, FLANGE_LINK, *parent_origin))
    parts.append(gripper_urdf(FLANGE_LINK, sim))
    parts.append("</robot>")
    return "\n".join(parts) + "\n"


def write_robot_urdf(pedestal_height: float, sim: SimConfig, directory: Path | None = None) -> Path:
    """Write `robot_urdf` to a cache file named by its content hash; returns its path.

    Args:
        pedestal_height: see `robot_urdf`, metres.
        sim: cell settings.
        directory: cache folder; default `<system temp>/gsctl-urdf`.
    """
    text = robot_urdf(pedestal_height, sim)
    folder = (
        Path(directory) if directory is not None else Path(tempfile.gettempdir()) / URDF_DIR_NAME
    )
    folder.mkdir(parents=True, exist_ok=True)
    digest = hashlib.sha1(text.encode()).hexdigest()[:16]
    path = folder / f"ur5_rg2_{digest}.urdf"
    if not path.exists() or path.read_text() != text:
        # Write then rename, so a parallel process never loads a half-written file.
        fd, tmp = tempfile.mkstemp(dir=folder, suffix=".urdf.tmp")
        with os.fdopen(fd, "w") as handle:
            handle.write(text)
        os.replace(tmp, path)
    return path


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
        self._base_inv = _inverse(self.base_pose)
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
        self._flange_in_tool = _inverse(self._tool_in_flange)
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
