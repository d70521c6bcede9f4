"""How big a novel object is made: rest orientations, the grasp it needs, and its scale.

A mesh brought in from elsewhere (gsctl.scenes.novel_objects) has its own size: 1 m for
pybullet_data's soccer ball, 10 to 15 cm for its procedural objects. `fit_scale` chooses
one uniform scale that makes it as big as the blocks and leaves a top-down grasp in
every orientation it can come to rest in. Its extents are the sides of its snug box
(`snug_axes`): thinnest, middle and longest.

- Its middle extent becomes `TARGET_MIDDLE_M` (50 mm, the width of the cube, cuboid,
  plank, pillar and arch), unless that makes its longest more than `MAX_LONGEST_M`
  (100 mm, the longest block) or its thinnest less than `MIN_THINNEST_M` (15 mm).
- Then, in each of its rest orientations, its footprint must be at most
  `MAX_GRASP_WIDTH_M` (80 mm) across in some direction (the jaws open to 110 mm; the
  rest leaves 15 mm on each side for the fingers' aim) and it must stand at least
  `MIN_THINNEST_M` tall (the fingertips stop 8 mm above the belt, so a flatter object
  gives the pads almost nothing to close on).

A mesh that no scale fits is refused (`GraspFitError`). The rest orientations are taken
as those of the snug box: lying on its broad side (its thinnest direction up), on its
narrow side, or standing on its end, as a block, a cylinder or a blob would.

Pure numpy: the scenes are drawn without PyBullet.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from gsctl.core.config import GRIPPER_MAX_OPENING_M
from gsctl.scenes.mesh_geometry import MeshError

TARGET_MIDDLE_M = 0.05
"""Middle extent a novel object is scaled to, metres (most blocks are 50 mm wide)."""
MAX_LONGEST_M = 0.10
"""Largest longest extent of a novel object, metres (the longest block's)."""
MIN_THINNEST_M = 0.015
"""Least thinnest extent, and least height in any rest orientation, metres: the
fingertips stop 8 mm above the belt and need some of the object above that to close on."""
MAX_GRASP_WIDTH_M = GRIPPER_MAX_OPENING_M - 0.03
"""Widest an object's footprint may be in the direction where it is narrowest, in every
rest orientation, metres: the 110 mm jaw opening less 15 mm on each side."""
MAX_DIRECTIONS = 4096
"""Most face normals tried as the direction in which a mesh is thinnest (evenly taken
from a finer mesh's)."""
WIDTH_DIRECTIONS = 180
"""Horizontal directions (every 1 degree over half a turn) in which a footprint's width is
measured; its narrowest is the width a grasp across it needs."""
PLANE_TOLERANCE = 1e-6
"""A face normal within this (a cosine) of lying in a plane counts as lying in it."""
SCALE_TOLERANCE = 1e-9
"""Relative slack of the scale bounds' comparisons, so a bound met exactly still fits."""


class GraspFitError(MeshError):
    """A mesh that no uniform scale makes graspable within the size limits; the message
    names it and the limits that conflict."""


@dataclass(frozen=True)
class RestPose:
    """One orientation an object can rest in, with the grasp it needs there."""

    up: tuple[float, float, float]
    """The axis that points up, in the mesh's frame (unit vector)."""
    height: float
    """Extent along `up`, metres."""
    width: float
    """The footprint's width in its narrowest horizontal direction, metres."""
    length: float
    """The footprint's width in its widest horizontal direction, metres."""


@dataclass(frozen=True)
class Fit:
    """The scale chosen for a mesh and the object it makes."""

    scale: float
    """Uniform factor applied to the mesh's coordinates (metres)."""
    extents: tuple[float, float, float]
    """The snug box's sides after scaling, longest first, metres."""
    poses: tuple[RestPose, ...]
    """The rest orientations, measured after scaling."""

    @property
    def grasp_width(self) -> float:
        """The widest of the narrowest footprint widths over the rest poses, metres: the
        opening a top-down grasp needs in the worst rest orientation."""
        return max(pose.width for pose in self.poses)


def _normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(N, 3) unit normals of a mesh's faces, a normal and its opposite counted once, at
    most MAX_DIRECTIONS of them (evenly taken from a finer mesh's)."""
    a, b, c = vertices[faces[:, 0]], vertices[faces[:, 1]], vertices[faces[:, 2]]
    normals = np.cross(b - a, c - a)
    lengths = np.linalg.norm(normals, axis=1)
    normals = normals[lengths > 0.0] / lengths[lengths > 0.0, None]
    # A normal and its opposite measure the same width.
    normals *= np.where(normals[:, :1] < 0.0, -1.0, 1.0)
    normals = np.unique(np.round(normals, 6), axis=0)
    step = max(1, math.ceil(len(normals) / MAX_DIRECTIONS))
    return normals[::step]


def _widths(points: np.ndarray, extra: np.ndarray) -> tuple[float, float, float]:
    """Narrowest width, widest width (metres) and the angle of the narrowest (radians) of
    2-D points, over WIDTH_DIRECTIONS directions and the `extra` angles."""
    angles = np.concatenate([np.arange(WIDTH_DIRECTIONS) * math.pi / WIDTH_DIRECTIONS, extra])
    spans = points @ np.stack([np.cos(angles), np.sin(angles)])
    widths = spans.max(axis=0) - spans.min(axis=0)
    narrowest = int(np.argmin(widths))
    return float(widths[narrowest]), float(widths.max()), float(angles[narrowest])


def _side_angles(normals: np.ndarray, first: np.ndarray, second: np.ndarray) -> np.ndarray:
    """Angles in the plane of `first` and `second` of the normals that lie in it: the faces
    standing upright when the plane is horizontal, across which a footprint is narrowest
    (a polygon is narrowest across one of its edges)."""
    up = np.cross(first, second)
    upright = normals[np.abs(normals @ up) < PLANE_TOLERANCE]
    return np.arctan2(upright @ second, upright @ first) % math.pi


def snug_axes(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(3, 3) the axes of a snug box around a mesh, one per column: the direction in which
    it is thinnest, then the one in which it is narrowest across that, then the third.

    The thinnest direction is sought among the faces' normals (a convex solid is thinnest
    across one of its faces) and the coordinate axes. For a box these are its edges, for a
    cylinder its axis and two diameters; the object rests with one of them up (module
    docstring).
    """
    normals = _normals(vertices, faces)
    directions = np.concatenate([np.eye(3), normals])
    spans = vertices @ directions.T
    thin = directions[int(np.argmin(spans.max(axis=0) - spans.min(axis=0)))]
    # Any two unit vectors square to `thin` and to each other span the plane across it.
    helper = np.eye(3)[int(np.argmin(np.abs(thin)))]
    first = np.cross(thin, helper)
    first /= np.linalg.norm(first)
    second = np.cross(thin, first)
    plane = np.stack([first, second], axis=1)
    _, _, angle = _widths(vertices @ plane, _side_angles(normals, first, second))
    narrow = math.cos(angle) * first + math.sin(angle) * second
    return np.stack([thin, narrow, np.cross(thin, narrow)], axis=1)


def rest_poses(vertices: np.ndarray, faces: np.ndarray) -> tuple[RestPose, ...]:
    """The three rest orientations of a mesh (an axis of `snug_axes` up), measured at its
    size: on its broad side, on its narrow side, on its end."""
    axes = snug_axes(vertices, faces)
    normals = _normals(vertices, faces)
    local = vertices @ axes
    poses = []
    for k in range(3):
        i, j = [m for m in range(3) if m != k]
        extra = _side_angles(normals, axes[:, i], axes[:, j])
        width, length, _ = _widths(local[:, [i, j]], extra)
        height = float(local[:, k].max() - local[:, k].min())
        up = (float(axes[0, k]), float(axes[1, k]), float(axes[2, k]))
        poses.append(RestPose(up=up, height=height, width=width, length=length))
    return tuple(poses)


def _scaled(pose: RestPose, scale: float) -> RestPose:
    return RestPose(pose.up, pose.height * scale, pose.width * scale, pose.length * scale)


def fit_scale(vertices: np.ndarray, faces: np.ndarray, where: str) -> Fit:
    """The uniform scale that makes a mesh a graspable object of the blocks' size.

    Args:
        vertices: (V, 3) the mesh's vertices, metres (its own size).
        faces: (F, 3) its triangles.
        where: how errors name the mesh (its file).

    Returns:
        The scale and the scaled object's extents and rest poses (module docstring).

    Raises:
        GraspFitError: no scale meets the limits: the object is too flat for its length
            (it cannot be both at most MAX_LONGEST_M long and at least MIN_THINNEST_M
            thick), or too wide for the jaws once thick enough.
    """
    poses = rest_poses(vertices, faces)
    longest, middle, thinnest = sorted((pose.height for pose in poses), reverse=True)
    widest = max(pose.width for pose in poses)
    if thinnest <= 0.0:
        raise GraspFitError(f"{where}: the mesh is flat (no thickness); no scale makes it solid")
    # Every limit is linear in the scale: a lower and an upper bound, the target between.
    low = MIN_THINNEST_M / thinnest
    high = min(MAX_LONGEST_M / longest, MAX_GRASP_WIDTH_M / widest)
    if low > high * (1.0 + SCALE_TOLERANCE):
        raise GraspFitError(
            f"{where}: no scale fits a top-down grasp: {MIN_THINNEST_M * 1000:.0f} mm thick, "
            f"the least the fingertips can close on, it would be {longest * low * 1000:.0f} mm "
            f"long (at most {MAX_LONGEST_M * 1000:.0f}) and {widest * low * 1000:.0f} mm across "
            f"where narrowest (at most {MAX_GRASP_WIDTH_M * 1000:.0f})"
        )
    scale = min(max(TARGET_MIDDLE_M / middle, low), high)
    return Fit(
        scale=float(scale),
        extents=(longest * scale, middle * scale, thinnest * scale),
        poses=tuple(_scaled(pose, scale) for pose in poses),
    )
