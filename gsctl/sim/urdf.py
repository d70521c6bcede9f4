"""URDF of the pedestal, the UR5 and its gripper, written from the DH parameters.

`robot_urdf` writes the arm from the same parameters as `gsctl.sim.kinematics`, so
PyBullet's link frames reproduce `fk` exactly: URDF link i (i = 1..6) is DH frame i-1 turned
by q_i about its z axis, and the fixed transform `Tz(d_i) Tx(a_i) Rx(alpha_i)` is the origin of
the next joint. The root link holds the pedestal (from the floor up to the base) and the UR5's
fixed base housing; the RG2-like gripper of `gsctl.sim.gripper` hangs from the flange. Link
geometry is simple cylinders along the real arm's offsets (upper arm 0.136 m and forearm
0.016 m along the shoulder axis); masses and centres of mass are the published UR5 dynamics
parameters, inertias those of solid cylinders of that mass. Joint torques are the data
sheet's 150 N m (base, shoulder, elbow) and 28 N m (wrists) (`JOINT_EFFORTS`).
"""

from __future__ import annotations

import hashlib
import math
import os
import tempfile
from pathlib import Path

import numpy as np

from gsctl.core.config import SimConfig
from gsctl.sim.gripper import (
    cylinder_inertia,
    frame_link,
    gripper_urdf,
    urdf_joint,
    urdf_link,
    urdf_shape,
)
from gsctl.sim.kinematics import DH, JOINT_LIMITS, JOINT_SPEEDS, frozen_array

JOINT_EFFORTS = frozen_array([150.0, 150.0, 150.0, 28.0, 28.0, 28.0])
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
URDF_DIR_NAME = "gsctl-urdf"
"""Folder under the system temp directory where generated URDFs are cached."""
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


def _link_frame_origins() -> list[tuple[tuple[float, float, float], tuple[float, float, float]]]:
    """(xyz, rpy) of the fixed part Tz(d_i) Tx(a_i) Rx(alpha_i) of each DH transform."""
    return [((DH.a[i], 0.0, DH.d[i]), (DH.alpha[i], 0.0, 0.0)) for i in range(6)]


def _com_in_link(i: int) -> tuple[float, float, float]:
    """Centre of mass of link i+1 in its URDF frame (= DH frame i+1 before the fixed offset)."""
    c = np.asarray(LINK_COMS[i])
    ca, sa = math.cos(DH.alpha[i]), math.sin(DH.alpha[i])
    rotated = np.array([c[0], ca * c[1] - sa * c[2], sa * c[1] + ca * c[2]])
    return tuple(float(v) for v in np.array([DH.a[i], 0.0, DH.d[i]]) + rotated)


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
