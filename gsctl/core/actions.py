"""Actions, outcomes and rewards: the vocabulary shared by sim/, agents/ and the loops.

Pure Python and numpy: importable from sim/ (no torch) and from agents/ (no pybullet).

Geometry of an action (docs/method.md): pixel `(row, col)` maps to the workspace point
whose x grows with `col` and y with `row`; rotation `i` of `R` is the yaw
`theta_i = i * 360 / R` degrees. At yaw theta the jaws close along
`(cos theta, sin theta)`; a right slide pushes along that direction and a left
slide along its opposite, so the gripper's left and right are the two ends of
its jaw axis.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from gsctl.core.config import ACTION_NAMES, RewardConfig, WorkspaceConfig, rotation_yaw_rad

GRASP, LEFT_SLIDE, RIGHT_SLIDE = 0, 1, 2


@dataclass(frozen=True)
class Action:
    """One discrete action: primitive, rotation and heightmap pixel."""

    kind: int
    """Index into ACTION_NAMES (0 grasp, 1 left_slide, 2 right_slide)."""
    rotation: int
    """Rotation index i of R; yaw i * 360 / R degrees."""
    row: int
    """Heightmap row (grows with +y)."""
    col: int
    """Heightmap column (grows with +x)."""

    @property
    def name(self) -> str:
        """The primitive's name."""
        return ACTION_NAMES[self.kind]


@dataclass(frozen=True)
class Outcome:
    """What one primitive did in the cell."""

    kind: int
    """The primitive that ran."""
    grasped: bool = False
    """The jaw IR beam was broken after the lift (something was held)."""
    placed: bool = False
    """The held object came to rest in the basket."""
    dropped: bool = False
    """Grasped, but lost before it reached the basket."""
    changed: bool = False
    """The heightmap changed by more than the change threshold."""
    reason: str = ""
    """Why the primitive failed or stopped early; empty when it ran as planned."""
    lost: int = 0
    """Objects that left the workspace during the primitive (removed from the scene)."""


def reward(outcome: Outcome, rewards: RewardConfig, slide_rewards: bool = True) -> float:
    """The paper's reward for one outcome: 1 placed, 0.8 grasped, 0.5 changing slide, else 0.

    With `rewards.lost_fails`, an action that lost an object out of the workspace earns
    `failed` whatever else it did.
    """
    if outcome.lost and rewards.lost_fails:
        return rewards.failed
    if outcome.kind == GRASP:
        if outcome.placed:
            return rewards.placed
        if outcome.grasped:
            return rewards.grasped
        return rewards.failed
    if outcome.changed and slide_rewards:
        return rewards.slide_changed
    return rewards.failed


def succeeded(outcome: Outcome, rewards: RewardConfig) -> bool:
    """Whether the primitive did its job: a grasp placed its object, a slide changed the
    scene, and (with `rewards.lost_fails`) no object left the workspace."""
    if outcome.lost and rewards.lost_fails:
        return False
    return outcome.placed if outcome.kind == GRASP else outcome.changed


UNREACHABLE = "unreachable"
"""Start of a failure reason: no IK solution for a pose the primitive needs."""
NO_PATH = "no collision-free path"
"""Failure reason: the planner found no verified path to the pre-action pose."""
DESCENT_COLLISION = "collision on the way down"
"""Start of a failure reason: a contact force spike stopped the descent onto p."""
NOTHING_GRASPED = "nothing grasped"
"""Failure reason: the jaws closed and the IR beam saw nothing after the lift."""
DROPPED = "dropped before the basket"
"""Failure reason: a held object slipped out on the way to the basket."""
SIM_FAULT = "sim fault"
"""Start of a failure reason: the simulator raised; the action failed and the run goes on."""

OUTCOME_LABELS: tuple[str, ...] = (
    "placed",
    "dropped",
    "closed_on_nothing",
    "stopped_descending",
    "no_plan",
    "slide_changed",
    "slide_unchanged",
    "lost_object",
    "sim_fault",
)
"""What an action did, one word each (steps.csv's `outcome`, docs/formats.md)."""


def outcome_label(outcome: Outcome) -> str:
    """The OUTCOME_LABELS word of an outcome: what happened, from its flags and reason.

    A simulator fault and an object lost out of the workspace come first (the action
    failed whatever else it did); then a grasp placed, dropped, closed on nothing,
    stopped on the way down or had no plan; a slide that had no plan or was stopped on
    the way down, else changed or did not change the scene.
    """
    reason = outcome.reason
    if SIM_FAULT in reason:
        return "sim_fault"
    if outcome.lost:
        return "lost_object"
    if outcome.kind == GRASP:
        if outcome.placed:
            return "placed"
        if outcome.grasped:
            return "dropped"
    if reason.startswith((UNREACHABLE, NO_PATH)):
        return "no_plan"
    if reason.startswith(DESCENT_COLLISION):
        return "stopped_descending"
    if outcome.kind == GRASP:
        return "closed_on_nothing"
    return "slide_changed" if outcome.changed else "slide_unchanged"


def pixel_to_xy(row: float, col: float, ws: WorkspaceConfig) -> tuple[float, float]:
    """Centre of heightmap pixel (row, col) in the workspace frame, metres."""
    x = -ws.half + (col + 0.5) * ws.pixel_size
    y = -ws.half + (row + 0.5) * ws.pixel_size
    return x, y


def xy_to_pixel(x: float, y: float, ws: WorkspaceConfig) -> tuple[int, int]:
    """Heightmap pixel (row, col) containing workspace point (x, y); may lie outside the grid."""
    col = math.floor((x + ws.half) / ws.pixel_size)
    row = math.floor((y + ws.half) / ws.pixel_size)
    return row, col


def in_workspace(x: float, y: float, ws: WorkspaceConfig) -> bool:
    """Whether workspace point (x, y) lies inside the square workspace."""
    return abs(x) <= ws.half and abs(y) <= ws.half


def action_direction(action: Action, rotations: int) -> tuple[float, float]:
    """Unit vector (x, y) of the jaw axis at the action's yaw; slides move along +/- it."""
    theta = rotation_yaw_rad(action.rotation, rotations)
    return math.cos(theta), math.sin(theta)


def slide_direction(action: Action, rotations: int) -> tuple[float, float]:
    """Unit push direction (x, y) of a slide: +jaw axis for right, -jaw axis for left."""
    dx, dy = action_direction(action, rotations)
    sign = 1.0 if action.kind == RIGHT_SLIDE else -1.0
    return sign * dx, sign * dy


def changed_area_m2(
    before: np.ndarray, after: np.ndarray, ws: WorkspaceConfig, threshold_m: float
) -> float:
    """Area whose height changed by more than `threshold_m` between two (H, W) heightmaps, m^2."""
    changed = np.abs(after.astype(np.float32) - before.astype(np.float32)) > threshold_m
    return float(changed.sum()) * ws.pixel_size**2
