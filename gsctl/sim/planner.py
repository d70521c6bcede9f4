"""Joint-space motion planning: PyBullet collision checks, OMPL RRT-Connect, straight lines.

The planners share one small interface, `.plan(start, goal, time_limit, max_checks)`,
returning a dense list of joint configurations from `start` to `goal` (every one checked
valid) or None, so the primitives can run with OMPL (the paper's planner, the default) or, in
tests, with a planner that only follows the joint-space straight line.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence
from typing import Any

import numpy as np
import ompl.base as ob
import ompl.geometric as og
import ompl.util as ou

from gsctl.sim.bullet import p

AABB_SLACK = 1e-3
"""Extra clearance of the bounding-box pre-test of a collision check, metres: a pair whose
boxes lie farther apart than the margin plus this cannot come within the margin, whatever
the rounding of the exact distance query."""
DEFAULT_RESOLUTION = 0.02
"""Largest joint change between consecutive waypoints of a returned path, radians."""
SEED_STRIDE = 7919
"""Spacing of the per-query seeds derived from a planner's seed (a prime, so they never collide)."""
_BASE_LINK = -1

Validity = Callable[[np.ndarray], bool]
Box = tuple[float, float, float, float, float, float]
"""An axis-aligned box: low x, y, z, then high x, y, z, metres."""


class CollisionChecker:
    """Collision test of one robot configuration against obstacles and against itself.

    A configuration is valid when no checked link of the robot comes within `margin` of an
    obstacle body and no pair of non-adjacent links comes within `margin` of each other.
    Link pairs that already touch when the checker is built (parent and child, a finger on its
    palm, the base on its pedestal) are treated as adjacent: build the checker with the robot
    in a collision-free configuration (its home pose).

    The obstacles must stay where they are while the checker is in use: it moves the robot
    only, and it keeps the obstacles' bounding boxes from its first check on (build a new
    checker once physics has been stepped).

    Args:
        client: PyBullet physics client id.
        body: the robot's body id.
        joints: the planned joints' indices (the order of a configuration's entries).
        obstacles: body ids the robot must keep clear of.
        margin: clearance required, metres.
        links: links to check; default every link of the body including its base.
        self_collision: also check pairs of the robot's own links.
        self_pairs: the link pairs to check for self-collision; default every pair of
            `links` that is neither parent and child nor within `margin` right now.
    """

    def __init__(
        self,
        client: int,
        body: int,
        joints: Sequence[int],
        obstacles: Sequence[int],
        margin: float,
        links: Sequence[int] | None = None,
        self_collision: bool = True,
        self_pairs: Sequence[tuple[int, int]] | None = None,
    ) -> None:
        self.client = client
        self.body = body
        self.joints = list(joints)
        self.obstacles = list(obstacles)
        self.margin = float(margin)
        n_links = p.getNumJoints(body, physicsClientId=client)
        self.links = set(links) if links is not None else {_BASE_LINK, *range(n_links)}
        if not self_collision:
            self.self_pairs: list[tuple[int, int]] = []
        elif self_pairs is not None:
            self.self_pairs = list(self_pairs)
        else:
            self.self_pairs = self.separated_pairs()
        self.checks = 0
        self._obstacle_links = {
            obstacle: [_BASE_LINK, *range(p.getNumJoints(obstacle, physicsClientId=client))]
            for obstacle in self.obstacles
        }
        self._boxes_usable = self._can_bound()
        self._obstacle_boxes: dict[int, Box] = {}

    def _can_bound(self) -> bool:
        """Whether every checked link and obstacle link has a bounding box PyBullet reports.

        A link without collision geometry makes getAABB fail; such a checker keeps to the
        exact queries alone.
        """
        try:
            for link in self.links:
                p.getAABB(self.body, link, physicsClientId=self.client)
            for obstacle, links in self._obstacle_links.items():
                for link in links:
                    p.getAABB(obstacle, link, physicsClientId=self.client)
        except p.error:
            return False
        return True

    def _link_boxes(self) -> dict[int, Box]:
        """World AABBs of the checked links, each padded by the margin and AABB_SLACK."""
        pad = self.margin + AABB_SLACK
        boxes = {}
        for link in self.links:
            low, high = p.getAABB(self.body, link, physicsClientId=self.client)
            boxes[link] = (
                low[0] - pad,
                low[1] - pad,
                low[2] - pad,
                high[0] + pad,
                high[1] + pad,
                high[2] + pad,
            )
        return boxes

    def _obstacle_box(self, obstacle: int) -> Box:
        """World AABB of all of an obstacle's links together (unpadded), kept after the first
        query: the obstacles do not move while a checker is in use."""
        box = self._obstacle_boxes.get(obstacle)
        if box is None:
            box = self._obstacle_boxes[obstacle] = self._measure_obstacle_box(obstacle)
        return box

    def _measure_obstacle_box(self, obstacle: int) -> Box:
        return _union(
            (*low, *high)
            for low, high in (
                p.getAABB(obstacle, link, physicsClientId=self.client)
                for link in self._obstacle_links[obstacle]
            )
        )

    def separated_pairs(self) -> list[tuple[int, int]]:
        """Pairs of checked links that are not parent and child and are apart right now."""
        parent = {
            j: p.getJointInfo(self.body, j, physicsClientId=self.client)[16]
            for j in range(p.getNumJoints(self.body, physicsClientId=self.client))
        }
        ordered = sorted(self.links)
        pairs = []
        for i, a in enumerate(ordered):
            for b in ordered[i + 1 :]:
                if parent.get(a) == b or parent.get(b) == a:
                    continue
                if self._pair_close(a, b):
                    continue
                pairs.append((a, b))
        return pairs

    def _pair_close(self, a: int, b: int) -> bool:
        return bool(
            p.getClosestPoints(
                self.body,
                self.body,
                self.margin,
                linkIndexA=a,
                linkIndexB=b,
                physicsClientId=self.client,
            )
        )

    def set_joints(self, q: Sequence[float]) -> None:
        """Teleport the planned joints to `q` (radians), no physics step."""
        for joint, value in zip(self.joints, q, strict=True):
            p.resetJointState(self.body, joint, float(value), physicsClientId=self.client)

    def in_collision_at_current(self) -> bool:
        """Whether the robot, as it stands now, is closer than `margin` to an obstacle or itself.

        The exact distance queries (getClosestPoints) dominate a check's cost, and most pairs
        are far apart: a pair whose bounding boxes, padded by more than the margin, do not
        overlap cannot be within the margin, so its query is skipped. The answer is the same
        as querying every pair.
        """
        boxes = self._link_boxes() if self._boxes_usable and self.links else None
        robot_box = _union(boxes.values()) if boxes else None
        for obstacle in self.obstacles:
            if boxes is not None:
                box = self._obstacle_box(obstacle)
                if not _overlap(robot_box, box) or not any(
                    _overlap(link_box, box) for link_box in boxes.values()
                ):
                    continue
            for point in p.getClosestPoints(
                self.body, obstacle, self.margin, physicsClientId=self.client
            ):
                if point[3] in self.links:
                    return True
        for a, b in self.self_pairs:
            # Both boxes are padded, so apart boxes are more than twice the padding apart.
            if boxes is not None and a in boxes and b in boxes and not _overlap(boxes[a], boxes[b]):
                continue
            if self._pair_close(a, b):
                return True
        return False

    def is_valid(self, q: Sequence[float]) -> bool:
        """Whether configuration `q` (radians) is collision-free; leaves the joints at `q`."""
        self.checks += 1
        self.set_joints(q)
        return not self.in_collision_at_current()

    def path_is_valid(self, path: Sequence[Sequence[float]]) -> bool:
        """Whether every waypoint of `path` is valid (joints left at the last one checked)."""
        return all(self.is_valid(q) for q in path)


def _overlap(a: Box, b: Box) -> bool:
    """Whether two axis-aligned boxes (low x, y, z, high x, y, z) intersect; touching counts."""
    return (
        a[0] <= b[3]
        and b[0] <= a[3]
        and a[1] <= b[4]
        and b[1] <= a[4]
        and a[2] <= b[5]
        and b[2] <= a[5]
    )


def _union(boxes: Iterable[Box]) -> Box:
    """The smallest axis-aligned box holding all of `boxes`."""
    boxes = list(boxes)
    return (
        min(b[0] for b in boxes),
        min(b[1] for b in boxes),
        min(b[2] for b in boxes),
        max(b[3] for b in boxes),
        max(b[4] for b in boxes),
        max(b[5] for b in boxes),
    )


def interpolate(a: np.ndarray, b: np.ndarray, resolution: float) -> list[np.ndarray]:
    """Joint-space line from `a` to `b`, both included, steps of at most `resolution` rad."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    span = float(np.max(np.abs(b - a))) if a.size else 0.0
    count = max(1, math.ceil(span / resolution))
    return [a + (b - a) * (k / count) for k in range(count + 1)]


def densify(vertices: Sequence[np.ndarray], resolution: float) -> list[np.ndarray]:
    """A polyline through `vertices` with steps of at most `resolution` rad per joint."""
    path = [np.asarray(vertices[0], dtype=float)]
    for a, b in zip(vertices[:-1], vertices[1:], strict=True):
        path.extend(interpolate(a, b, resolution)[1:])
    return path


class StraightLinePlanner:
    """Follows the joint-space straight line; refuses when any waypoint on it is invalid.

    Args:
        is_valid: configuration -> collision-free.
        resolution: largest joint step between checked waypoints, radians.
    """

    def __init__(self, is_valid: Validity, resolution: float = DEFAULT_RESOLUTION) -> None:
        self.is_valid = is_valid
        self.resolution = resolution

    def plan(
        self,
        start: np.ndarray,
        goal: np.ndarray,
        time_limit: float = 0.0,
        max_checks: int | None = None,
    ) -> list[np.ndarray] | None:
        """Waypoints start..goal along the straight line, or None if one is invalid.

        Args:
            start: (J,) radians.
            goal: (J,) radians.
            time_limit: unused; the line is checked in full.
            max_checks: unused, likewise.
        """
        path = interpolate(start, goal, self.resolution)
        if all(self.is_valid(q) for q in path):
            return path
        return None


class OMPLPlanner:
    """OMPL RRT-Connect in joint space, simplified, then densely interpolated.

    A query first tries the straight joint-space line (free space is the common case and
    then no sampling is needed); otherwise RRT-Connect searches within the time limit, the
    solution is simplified by greedy shortcutting (`shortcut`) and resampled so consecutive
    waypoints differ by at most `resolution` per joint, and every waypoint is re-checked.

    Each query reseeds OMPL's random generator from `seed` and the query's index, and a
    search given `max_checks` ends after that many collision checks, not after a time: a
    planner built with the same seed answers the same sequence of queries with the same paths
    however busy the machine is (unless the time limit, then a safety cap, ends a search
    first).

    Args:
        lower: (J,) lower joint bounds, radians.
        upper: (J,) upper joint bounds, radians.
        is_valid: configuration -> collision-free.
        seed: seed of the per-query random streams.
        resolution: largest joint step between checked and returned waypoints, radians.

    Attributes:
        last_status: how the last query ended (OMPL's status, or why it was refused).
        last_checks: collision checks the last RRT-Connect search made.
    """

    def __init__(
        self,
        lower: Sequence[float],
        upper: Sequence[float],
        is_valid: Validity,
        seed: int = 0,
        resolution: float = DEFAULT_RESOLUTION,
    ) -> None:
        self.lower = np.asarray(lower, dtype=float)
        self.upper = np.asarray(upper, dtype=float)
        if self.lower.shape != self.upper.shape or np.any(self.lower >= self.upper):
            raise ValueError("OMPLPlanner: joint bounds must be (J,) arrays with lower < upper")
        quiet_ompl()
        self.is_valid = is_valid
        self.seed = int(seed)
        self.resolution = resolution
        self.queries = 0
        self.last_status = ""
        self.last_checks = 0

    def _within_bounds(self, q: np.ndarray) -> bool:
        return bool(np.all(q >= self.lower) and np.all(q <= self.upper))

    def plan(
        self,
        start: np.ndarray,
        goal: np.ndarray,
        time_limit: float = 1.0,
        max_checks: int | None = None,
    ) -> list[np.ndarray] | None:
        """Collision-free waypoints start..goal, or None when the search finds none.

        Args:
            start: (J,) radians.
            goal: (J,) radians.
            time_limit: seconds the RRT-Connect search may take at most.
            max_checks: collision checks the search may make (None: no count, the time
                limit alone ends it).
        """
        start = np.asarray(start, dtype=float)
        goal = np.asarray(goal, dtype=float)
        query = self.queries
        self.queries += 1
        if not (self._within_bounds(start) and self._within_bounds(goal)):
            self.last_status = "outside the joint bounds"
            return None
        if not (self.is_valid(start) and self.is_valid(goal)):
            self.last_status = "start or goal in collision"
            return None
        line = interpolate(start, goal, self.resolution)
        if all(self.is_valid(q) for q in line):
            self.last_status = "straight line"
            return line
        vertices = self._search(start, goal, time_limit, max_checks, query)
        if vertices is None:
            return None
        path = densify(vertices, self.resolution)
        if not all(self.is_valid(q) for q in path):
            self.last_status = "resampled path in collision"
            return None
        path[0], path[-1] = start.copy(), goal.copy()
        return path

    def _search(
        self,
        start: np.ndarray,
        goal: np.ndarray,
        time_limit: float,
        max_checks: int | None,
        query: int,
    ) -> list[np.ndarray] | None:
        _reseed(self.seed * SEED_STRIDE + query)
        dim = start.size
        checks = 0

        def valid(state: Any) -> bool:
            nonlocal checks
            checks += 1
            return self.is_valid(np.array([state[i] for i in range(dim)]))

        space = ob.RealVectorStateSpace(dim)
        bounds = ob.RealVectorBounds(dim)
        for i in range(dim):
            bounds.setLow(i, float(self.lower[i]))
            bounds.setHigh(i, float(self.upper[i]))
        space.setBounds(bounds)
        setup = og.SimpleSetup(space)
        setup.setStateValidityChecker(valid)
        info = setup.getSpaceInformation()
        # OMPL's motion-check step is a fraction of the space's extent; make it one resolution.
        info.setStateValidityCheckingResolution(
            min(1.0, self.resolution / space.getMaximumExtent())
        )
        setup.setPlanner(og.RRTConnect(info))
        s, g = space.allocState(), space.allocState()
        for i in range(dim):
            s[i], g[i] = float(start[i]), float(goal[i])
        setup.setStartAndGoalStates(s, g)
        end = ob.timedPlannerTerminationCondition(float(time_limit))
        if max_checks is not None:
            budget = ob.PlannerTerminationCondition(lambda: checks >= max_checks)
            end = ob.plannerOrTerminationCondition(end, budget)
        status = setup.solve(end)
        self.last_checks = checks
        self.last_status = str(status)
        if not setup.haveExactSolutionPath():
            return None
        states = setup.getSolutionPath().getStates()
        return self.shortcut([np.array([state[i] for i in range(dim)]) for state in states])

    def segment_is_valid(self, a: np.ndarray, b: np.ndarray) -> bool:
        """Whether the straight joint-space segment a -> b is valid at the planner's resolution."""
        return all(self.is_valid(q) for q in interpolate(a, b, self.resolution)[1:-1])

    def shortcut(self, vertices: list[np.ndarray]) -> list[np.ndarray]:
        """Greedy shortcutting: from each kept vertex, jump to the farthest one in straight sight.

        Deterministic and bounded (at most one segment check per vertex pair), unlike OMPL's
        time-limited simplifier, whose single steps can overrun the limit many times over.
        """
        kept = [vertices[0]]
        i = 0
        while i < len(vertices) - 1:
            j = len(vertices) - 1
            while j > i + 1 and not self.segment_is_valid(vertices[i], vertices[j]):
                j -= 1
            kept.append(vertices[j])
            i = j
        return kept


def _reseed(seed: int) -> None:
    # OMPL logs an error when the seed changes after its first draw, yet the new seed still
    # fixes every generator created afterwards (this planner builds fresh ones per query).
    level = ou.getLogLevel()
    ou.setLogLevel(ou.LogLevel.LOG_NONE)
    ou.RNG.setSeed(max(1, seed % (2**31 - 1)))
    ou.setLogLevel(level)


def quiet_ompl() -> None:
    """Keep OMPL's informational messages off the terminal (warnings and errors still print)."""
    ou.setLogLevel(ou.LogLevel.LOG_WARN)


def make_planner(
    kind: str,
    lower: Sequence[float],
    upper: Sequence[float],
    is_valid: Validity,
    seed: int = 0,
    resolution: float = DEFAULT_RESOLUTION,
) -> OMPLPlanner | StraightLinePlanner:
    """The planner named by SimConfig.planner: 'ompl' (RRT-Connect) or 'straight'.

    Args:
        kind: 'ompl' or 'straight'.
        lower: (J,) lower joint bounds, radians.
        upper: (J,) upper joint bounds, radians.
        is_valid: configuration -> collision-free.
        seed: OMPL query seed.
        resolution: largest joint step between waypoints, radians.

    Raises:
        ValueError: unknown kind.
    """
    if kind == "ompl":
        return OMPLPlanner(lower, upper, is_valid, seed=seed, resolution=resolution)
    if kind == "straight":
        return StraightLinePlanner(is_valid, resolution=resolution)
    raise ValueError(f"sim.planner: unknown planner {kind!r}; expected 'ompl' or 'straight'")
