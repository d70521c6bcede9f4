"""UR5 kinematics: published DH parameters, forward kinematics, closed-form IK (pure numpy).

Kinematics use the UR5's standard Denavit-Hartenberg parameters (`DH`): the flange pose in
the base frame is `A_1(q_1) ... A_6(q_6)` with `A_i = Rz(q_i) Tz(d_i) Tx(a_i) Rx(alpha_i)`.
The base frame is DH frame 0: origin on the base's mounting surface, z up along joint 1. At
q = 0 the arm lies stretched along the base's -x axis (docs/method.md).

Joint data (UR5 data sheet): every joint turns +/- 360 degrees (`JOINT_LIMITS`) at up to
180 deg/s (`JOINT_SPEEDS`). For choosing among IK solutions the robot uses
`PRACTICAL_LIMITS`, a subset of the real range: the shoulder stays in [-pi, 0] (the elbow
above the shoulder, never swung down toward the belt or the pedestal) and the elbow in
[-pi, pi].

Nothing here imports PyBullet: the URDF (`gsctl.sim.urdf`) and the robot control
(`gsctl.sim.ur5`) build on these functions.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np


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


def frozen_array(values: Sequence) -> np.ndarray:
    """A read-only float array of `values` (module constants must not be changed in place)."""
    array = np.array(values, dtype=float)
    array.setflags(write=False)
    return array


TWO_PI = 2.0 * math.pi
JOINT_LIMITS = frozen_array([[-TWO_PI, TWO_PI]] * 6)
"""(6, 2) lower and upper joint limits, radians: the UR5's +/- 360 degrees on every joint."""
PRACTICAL_LIMITS = frozen_array(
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
JOINT_SPEEDS = frozen_array([math.radians(180.0)] * 6)
"""(6,) rated joint speeds, rad/s (UR5 data sheet: 180 deg/s on every joint)."""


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


def invert_pose(pose: np.ndarray) -> np.ndarray:
    """Inverse of a (4, 4) rigid transform (rotation transposed, translation rotated back)."""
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
    return dh_frame(q, 6)


def dh_frame(q: Sequence[float], frames: int) -> np.ndarray:
    """Pose of DH frame `frames` in the arm's base frame.

    Args:
        q: joint angles, radians (at least `frames` of them).
        frames: how many joint transforms to chain: 0 = base, 2 = elbow, 6 = flange.

    Returns:
        (4, 4) homogeneous transform of the frame in the base frame, metres.
    """
    pose = np.eye(4)
    for i in range(frames):
        pose = pose @ _dh_matrix(i, q[i])
    return pose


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
