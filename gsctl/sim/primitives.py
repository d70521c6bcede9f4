"""The two motion primitives of the paper's section 3: a top-down grasp and a straight slide.

grasp(p', theta): fingers open, the arm moves above p' with the jaws closing along
(cos theta, sin theta), descends so the fingertips end `grasp_depth` (about 2 cm) below the
surface at p' (never lower than `min_grasp_height` above the belt), closes, lifts back to the
approach pose, reads the jaw IR beam (grasped), carries the object over the basket and lets
go; placed = an object came to rest in the basket; dropped = grasped but not placed.

slide(p', theta, side): fingers closed, the fingertip descends onto p' and pushes
`slide_length` (about 8 cm) toward the gripper's right (+jaw axis) or left (-jaw axis),
stopping early when the contact force exceeds `max_push_force`. The fingertip's height at p'
is the highest surface under the closed fingertips' footprint (the heightmap's maximum within
the fingertips' half extent of p', at least `surface_window`), but at least `slide_height`
above the belt: beside an object that is just above the belt, so the push catches the
object's side; on top of an object it rests on that object and pushes whatever stands taller
beside it.

The surface height at p' is always read from the latest heightmap, the action's state; the
z of the given point is not used.

Both primitives judge change the same way: the heightmap after the action differs from the
one before by more than `change_height_m` on at least `change_area_m2`.

Motion. Free-space moves follow planner paths checked collision-free (with
`collision_margin`) against the belt, its rail, the basket and the objects: home -> above p',
and the part of the descent above the highest obstacle under the gripper (probed along the
vertical line), and the way home; a goal no path reaches is also tried with the base joint a
turn the other way (`_Motion.plan`). With `sim.teleport_free_space` the arm jumps to the end
of such a verified move without stepping physics: nothing can touch along a collision-free
path, so only time is skipped; likewise the fingers open or close instantly while they touch
nothing (at home, and when letting an object go). The contact phases are simulated: the last
`contact_clearance` of the descent and below, closing on the object, the lift, the carry to
the basket (so a weak grasp can slip on the way), the push, and the retreat from the scene.

Any failure (no IK solution, no path within `planning_checks`, a contact force spike on the
way down, a fault in the simulator) ends the action with a reason in the Outcome and brings
the arm home; a primitive never raises.
"""

from __future__ import annotations

import math

import numpy as np

from gsctl.core.actions import (
    DESCENT_COLLISION,
    DROPPED,
    GRASP,
    LEFT_SLIDE,
    NO_PATH,
    NOTHING_GRASPED,
    RIGHT_SLIDE,
    SIM_FAULT,
    UNREACHABLE,
    Outcome,
    changed_area_m2,
)
from gsctl.sim.cell import Cell
from gsctl.sim.gripper import FINGER_THICKNESS, FINGER_WIDTH, MAX_OPENING
from gsctl.sim.kinematics import JOINT_SPEEDS, PRACTICAL_LIMITS
from gsctl.sim.planner import CollisionChecker, make_planner

MOVE_SECONDS_LIMIT = 8.0
"""Simulated-time cap of one arm motion, seconds."""
CORNER_TOLERANCE = 1e-6
"""1 - cos(turn angle) above which a path waypoint is a corner a simulated move stops at."""
HOME_TOLERANCE = 1e-3
"""Joint distance below which the arm counts as at home, radians."""
STALL_STEPS = 12
"""Window of physics steps over which closing fingers must move to count as still closing."""
STALL_TOLERANCE = 3e-4
"""Opening change within STALL_STEPS below which the closing fingers have stalled, metres."""
DESCENT_PROBE_STEP = 0.01
"""Spacing of the collision probes along a descent's vertical line, metres."""
CLOSED_TIP_HALF_EXTENT = max(FINGER_THICKNESS, FINGER_WIDTH / 2.0)
"""Half extent of the two closed fingertips side by side, metres (the slide's footprint)."""
RELEASE_YAWS = (0.0, math.pi / 2.0, math.pi, -math.pi / 2.0)
"""Yaw offsets tried for the release pose above the basket (any yaw drops the object)."""


class _Abort(Exception):
    """Ends a primitive early; the message is the Outcome's reason."""


class _Motion:
    """Planning and moving for one primitive call on a cell."""

    def __init__(self, cell: Cell) -> None:
        self.cell = cell
        self.sim = cell.sim
        self.robot = cell.robot
        self.max_steps = int(MOVE_SECONDS_LIMIT / cell.sim.time_step)
        self.yaw = 0.0

    def step(self) -> None:
        self.cell.step()

    def ik(
        self,
        position: np.ndarray,
        yaw: float,
        q_ref: np.ndarray,
        offsets: tuple[float, ...] = (0.0,),
    ) -> tuple[np.ndarray, float]:
        """Joints nearest `q_ref` putting the tool at `position` with jaw yaw `yaw` (+ offset)."""
        for offset in offsets:
            q = self.robot.ik_tool(np.asarray(position, dtype=float), yaw + offset, q_ref=q_ref)
            if q is not None:
                return q, yaw + offset
        raise _Abort(f"{UNREACHABLE}: no IK solution for the tool pose")

    def checker(self, exclude: tuple[int, ...] = ()) -> CollisionChecker:
        """Collision checker of the arm against the cell's obstacles (minus `exclude`)."""
        robot = self.robot
        return CollisionChecker(
            self.cell.client,
            robot.body,
            robot.arm_joints,
            self.cell.obstacles(exclude),
            self.sim.collision_margin,
            links=robot.link_ids_for_collision,
            self_pairs=self.cell.self_pairs,
        )

    def plan(
        self, goal: np.ndarray, exclude: tuple[int, ...] = (), turn_around: bool = True
    ) -> list[np.ndarray]:
        """A collision-free joint path from the current configuration to `goal`.

        The base joint turns a full circle either way, so the same tool pose is also
        reached with the base a turn (2 pi) the other way: an object next to the shoulder
        can block the swing one way and not the other. With `turn_around` that goal is
        planned for when the first finds no path.
        """
        start = self.robot.q()
        goals = [np.asarray(goal, dtype=float)]
        if turn_around:
            other = goals[0].copy()
            other[0] -= math.copysign(2.0 * math.pi, other[0] - start[0])
            if PRACTICAL_LIMITS[0, 0] <= other[0] <= PRACTICAL_LIMITS[0, 1]:
                goals.append(other)
        checker = self.checker(exclude)
        planner = make_planner(
            self.sim.planner,
            PRACTICAL_LIMITS[:, 0],
            PRACTICAL_LIMITS[:, 1],
            checker.is_valid,
            seed=self.cell.next_plan_seed(),
            resolution=self.sim.plan_resolution,
        )
        try:
            for candidate in goals:
                path = planner.plan(
                    start, candidate, self.sim.planning_time, self.sim.planning_checks
                )
                if path is not None:
                    return path
        finally:
            checker.set_joints(start)
        raise _Abort(NO_PATH)

    def follow(self, path: list[np.ndarray], simulate: bool = False) -> None:
        """Execute a planned path: teleport to its end, or track it with physics."""
        if self.sim.teleport_free_space and not simulate:
            self.robot.reset_q(path[-1])
            return
        for target in _corners(path)[1:]:
            self.robot.move_joints(target, self.step, self.max_steps)

    def linear(
        self, position: np.ndarray, yaw: float, force_limit: float | None = None
    ) -> tuple[bool, str]:
        """Simulated straight tool motion to `position`."""
        self.yaw = yaw
        return self.robot.move_linear(
            np.asarray(position, dtype=float),
            yaw,
            self.step,
            self.max_steps,
            force_limit=force_limit,
        )

    def descend(
        self, q_above: np.ndarray, target: np.ndarray, yaw: float, force_limit: float
    ) -> None:
        """From the approach pose straight down to `target`: free part skipped, rest simulated.

        The vertical line is probed every DESCENT_PROBE_STEP with the collision checker; the
        simulated descent starts `contact_clearance` above the lowest pose of the unbroken
        collision-free run from the top (or at the approach pose without teleporting).

        Raises:
            _Abort: IK fails on the line, or the contact force exceeds `force_limit` first.
        """
        above = self.robot.tool_point(q_above)
        start_z = above[2]
        if self.sim.teleport_free_space:
            checker = self.checker()
            q_free, q_ref = q_above, q_above
            z = above[2] - DESCENT_PROBE_STEP
            while z > target[2]:
                q, _ = self.ik(np.array([target[0], target[1], z]), yaw, q_ref)
                if not checker.is_valid(q):
                    break
                q_free, q_ref, start_z = q, q, z
                z -= DESCENT_PROBE_STEP
            checker.set_joints(self.robot.q())
            start_z = min(above[2], max(start_z, target[2]) + self.sim.contact_clearance)
            q_start, _ = self.ik(np.array([target[0], target[1], start_z]), yaw, q_free)
            self.robot.reset_q(q_start)
        ok, why = self.linear(target, yaw, force_limit=force_limit)
        if not ok:
            raise _Abort(f"{DESCENT_COLLISION}: {why}")

    def close_on_object(self) -> float:
        """Close the fingers with physics until they stall; returns the opening, metres.

        The fingers keep squeezing; physics stops being stepped once the opening has changed
        by less than STALL_TOLERANCE over STALL_STEPS steps (contact jitter keeps the finger
        speeds from ever reading exactly zero).
        """
        gripper = self.robot.gripper
        history: list[float] = []

        def step() -> None:
            stalled = (
                len(history) > STALL_STEPS
                and history[-STALL_STEPS - 1] - history[-1] < STALL_TOLERANCE
            )
            if not stalled:
                self.step()
                history.append(gripper.opening())

        return gripper.close(step)

    def release_q(self) -> np.ndarray:
        """Joints over the basket's release point that the arm reaches soonest from here."""
        q_now = self.robot.q()
        target = self.cell.release_point()
        best, best_time = None, math.inf
        for offset in RELEASE_YAWS:
            for q_ref in (q_now, self.cell.basket_q):
                q = self.robot.ik_tool(target, self.yaw + offset, q_ref=q_ref)
                if q is None:
                    continue
                duration = float(np.max(np.abs(q - q_now) / JOINT_SPEEDS))
                if duration < best_time:
                    best, best_time = q, duration
        if best is None:
            raise _Abort(f"{UNREACHABLE}: no IK solution over the basket")
        return best

    def set_opening(self, opening: float) -> None:
        """Fingers to `opening` (metres): instantly when teleporting free space, else simulated."""
        gripper = self.robot.gripper
        if self.sim.teleport_free_space:
            gripper.set_opening(opening)
        elif opening >= MAX_OPENING:
            gripper.open(self.step)
        else:
            gripper.close(self.step)

    def at_home(self) -> bool:
        return bool(np.max(np.abs(self.robot.q() - self.robot.home_q)) < HOME_TOLERANCE)

    def ascend(self) -> None:
        """Straight up by `approach_height` when that vertical line is verified collision-free.

        Leaving the scene vertically first keeps the way home an easy planning query.
        """
        robot = self.robot
        tool = robot.tool_position()
        checker = self.checker()
        q_now = robot.q()
        q_top, q_ref = None, q_now
        for k in range(1, int(round(self.sim.approach_height / DESCENT_PROBE_STEP)) + 1):
            point = tool + np.array([0.0, 0.0, k * DESCENT_PROBE_STEP])
            q = robot.ik_tool(point, self.yaw, q_ref=q_ref)
            if q is None or not checker.is_valid(q):
                break
            q_top, q_ref = q, q
        checker.set_joints(q_now)
        if q_top is None:
            return
        if self.sim.teleport_free_space:
            robot.reset_q(q_top)
        else:
            self.linear(robot.tool_point(q_top), self.yaw)

    def go_home(self) -> None:
        """Back to the home pose along a verified path, or by a teleport when none exists."""
        if self.at_home():
            return
        if self.cell.belt_box.contains_xy(self.robot.tool_position()):
            self.ascend()
        try:
            self.follow(self.plan(self.robot.home_q, turn_around=False))
        except _Abort:
            # No verified path (the arm may still touch something): jump home without
            # stepping, so nothing gets pushed on the way.
            self.robot.reset_q(self.robot.home_q)
        if not self.at_home():
            self.robot.reset_q(self.robot.home_q)


def _corners(path: list[np.ndarray]) -> list[np.ndarray]:
    """The vertices of a piecewise-linear joint path: its ends and where its direction turns."""
    kept = [path[0]]
    for prev, q, nxt in zip(path[:-2], path[1:-1], path[2:], strict=True):
        a, b = q - prev, nxt - q
        na, nb = np.linalg.norm(a), np.linalg.norm(b)
        if na > 0.0 and nb > 0.0 and float(a @ b) / (na * nb) < 1.0 - CORNER_TOLERANCE:
            kept.append(q)
    kept.append(path[-1])
    return kept


def _changed(cell: Cell, before: np.ndarray) -> bool:
    _, after = cell.observe()
    area = changed_area_m2(before, after, cell.ws, cell.sim.change_height_m)
    return area >= cell.sim.change_area_m2


def _fault(error: Exception) -> str:
    return f"{SIM_FAULT}: {type(error).__name__}: {error}"


def grasp(cell: Cell, p_world: np.ndarray, yaw: float) -> Outcome:
    """Top-down grasp at world point `p_world` with the jaws closing along world yaw `yaw`.

    Args:
        cell: the work cell (arm at home, objects at rest).
        p_world: (3,) world point p' (its x, y are used; the height comes from the heightmap).
        yaw: jaw closing axis angle about world z, radians.

    Returns:
        The Outcome (kind GRASP); `reason` says why it failed, if it did.
    """
    _, before = cell.observe()
    motion = _Motion(cell)
    result = {"grasped": False, "placed": False}
    reason = ""
    try:
        _grasp(cell, motion, np.asarray(p_world, dtype=float), float(yaw), result)
    except _Abort as stop:
        reason = str(stop)
    except Exception as error:  # a primitive reports simulator faults instead of raising
        reason = _fault(error)
    reason = _finish(cell, motion, reason, release=True)
    grasped, placed = result["grasped"], result["placed"]
    return Outcome(
        kind=GRASP,
        grasped=grasped,
        placed=placed,
        dropped=grasped and not placed,
        changed=_changed(cell, before),
        reason=reason,
    )


def _grasp(cell: Cell, motion: _Motion, p_world: np.ndarray, yaw: float, result: dict) -> None:
    sim, robot = cell.sim, cell.robot
    x, y, _ = cell.to_workspace(p_world)
    surface = cell.surface_height(x, y, sim.surface_window)
    tip = max(surface - sim.grasp_depth, sim.min_grasp_height)
    above = cell.to_world(x, y, max(surface, tip) + sim.approach_height)
    down = cell.to_world(x, y, tip)
    q_above, yaw = motion.ik(above, yaw, cell.ready_q)
    motion.ik(down, yaw, q_above)
    motion.set_opening(MAX_OPENING)
    motion.follow(motion.plan(q_above))
    motion.descend(q_above, down, yaw, sim.descend_force_limit)
    motion.close_on_object()
    robot.move_joints(q_above, motion.step, motion.max_steps)
    result["grasped"] = bool(robot.gripper.beam_broken())
    if not result["grasped"]:
        raise _Abort(NOTHING_GRASPED)
    held = robot.gripper.held_body()
    exclude = (held,) if held is not None else ()
    q_release = motion.release_q()
    motion.follow(motion.plan(q_release, exclude=exclude), simulate=True)
    motion.set_opening(MAX_OPENING)
    cell.settle()
    result["placed"] = any(cell.in_basket(body) for body in cell.objects())
    if not result["placed"]:
        raise _Abort(DROPPED)


def slide(cell: Cell, p_world: np.ndarray, yaw: float, side: str | int) -> Outcome:
    """Straight push with the closed fingertip from world point `p_world`.

    Args:
        cell: the work cell (arm at home, objects at rest).
        p_world: (3,) world start point p' (x, y used; the height comes from the heightmap).
        yaw: jaw axis angle about world z, radians.
        side: "right" / RIGHT_SLIDE pushes along (cos yaw, sin yaw), "left" / LEFT_SLIDE
            along the opposite direction.

    Returns:
        The Outcome (kind LEFT_SLIDE or RIGHT_SLIDE); `changed` is the heightmap test.

    Raises:
        ValueError: unknown side (a caller error, not a simulator failure).
    """
    kind = _slide_kind(side)
    _, before = cell.observe()
    motion = _Motion(cell)
    reason = ""
    try:
        reason = _slide(cell, motion, np.asarray(p_world, dtype=float), float(yaw), kind)
    except _Abort as stop:
        reason = str(stop)
    except Exception as error:  # a primitive reports simulator faults instead of raising
        reason = _fault(error)
    reason = _finish(cell, motion, reason, release=False)
    return Outcome(kind=kind, changed=_changed(cell, before), reason=reason)


def _slide_kind(side: str | int) -> int:
    if side in ("right", RIGHT_SLIDE):
        return RIGHT_SLIDE
    if side in ("left", LEFT_SLIDE):
        return LEFT_SLIDE
    raise ValueError(f"slide side must be 'left' or 'right', got {side!r}")


def _slide(cell: Cell, motion: _Motion, p_world: np.ndarray, yaw: float, kind: int) -> str:
    sim = cell.sim
    sign = 1.0 if kind == RIGHT_SLIDE else -1.0
    direction = sign * np.array([math.cos(yaw), math.sin(yaw)])
    x, y, _ = cell.to_workspace(p_world)
    window = max(sim.surface_window, CLOSED_TIP_HALF_EXTENT)
    tip = max(cell.surface_height(x, y, window), sim.slide_height)
    above = cell.to_world(x, y, tip + sim.approach_height)
    start = cell.to_world(x, y, tip)
    end_xy = np.array([x, y]) + sim.slide_length * direction
    end = cell.to_world(end_xy[0], end_xy[1], tip)
    q_above, tool_yaw = motion.ik(above, yaw, cell.ready_q)
    motion.ik(end, tool_yaw, q_above)
    motion.set_opening(0.0)
    motion.follow(motion.plan(q_above))
    motion.descend(q_above, start, tool_yaw, sim.descend_force_limit)
    ok, why = motion.linear(end, tool_yaw, force_limit=sim.max_push_force)
    return "" if ok else f"slide stopped early: {why}"


def _finish(cell: Cell, motion: _Motion, reason: str, release: bool) -> str:
    """Retreat from the scene, go home and let it settle; a failure here adds to the reason."""
    robot = cell.robot
    try:
        if not motion.at_home():
            if release:
                motion.set_opening(MAX_OPENING)
            q = robot.q()
            touching = not motion.checker().is_valid(q)
            robot.reset_q(q)
            if touching:
                up = robot.tool_position() + np.array([0.0, 0.0, cell.sim.retreat_height])
                motion.linear(up, motion.yaw)
        motion.go_home()
        cell.settle()
    except Exception as error:  # recovery must not raise either
        robot.reset_q(robot.home_q)
        reason = "; ".join(r for r in (reason, _fault(error)) if r)
    return reason
