"""The work cell: floor, conveyor belt with its IR beam, basket, UR5 + gripper, sensors, objects.

One `Cell` owns one PyBullet client and names it in every call. World layout (WorkspaceConfig
and SimConfig hold every number): the floor is z = 0; the belt is a static box whose top is
the belt surface at `ws.origin_world[2]`, wider than the workspace along x and long along y,
extending upstream (+y) so belt-fed clutter can ride in; its IR beam lies across the belt at
the workspace's downstream edge (workspace y = -ws.half), a few millimetres above the belt;
a low guard rail runs along the belt's edge on the robot's side, its inner face just outside
the workspace's edge (`sim.rail_height`); the basket is an open box on a stand beside the robot,
outside the belt.

The belt is driven by velocity: PyBullet has no moving-surface contact, so while the belt
runs, every object touching it gets the belt's surface velocity (0, -belt_speed) as the
horizontal part of its linear velocity each step (vertical motion and rotation stay free), and
the belt's own friction is off so the static box does not brake what it carries; objects
resting on other objects ride along by friction. When the belt stops, its friction returns and
the objects on it stop with it.

Rebuilding the whole world (`reset`) after `resetSimulation` makes a fresh episode
bit-for-bit reproducible: the same objects and the same actions give the same heightmaps.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence

import numpy as np

from gsctl.core.config import SimConfig, WorkspaceConfig
from gsctl.sim.bullet import p
from gsctl.sim.camera import HeightmapSensor
from gsctl.sim.gripper import TOOL_LENGTH
from gsctl.sim.kinematics import DH, PRACTICAL_LIMITS, dh_frame, ik, nearest, tool_rotation
from gsctl.sim.planner import CollisionChecker
from gsctl.sim.shapes import ObjectSpec, box_array_shapes, spawn_objects
from gsctl.sim.ur5 import Robot

GRAVITY = -9.81
"""World gravity along z, m/s^2."""
FLOOR_HALF = 3.0
"""Half side of the square floor slab, metres."""
FLOOR_THICKNESS = 0.02
"""Thickness of the floor slab below z = 0, metres."""
BASKET_WALL = 0.01
"""Thickness of the basket's walls, metres."""
BELT_COLOR = (0.18, 0.18, 0.2, 1.0)
"""RGBA of the belt."""
BASKET_COLOR = (0.55, 0.55, 0.6, 1.0)
"""RGBA of the basket."""
FLOOR_COLOR = (0.85, 0.85, 0.82, 1.0)
"""RGBA of the floor."""
SETTLE_CHECK_EVERY = 8
"""Physics steps between rest checks while settling."""
BELT_OVERRUN = 1.5
"""The feed stops after this multiple of the time needed to carry objects `feed_distance`."""
JOINT_INFO_LOWER, JOINT_INFO_UPPER = 8, 9
"""Indices of a joint's lower and upper limit in PyBullet's getJointInfo tuple."""
ELBOW_UP_RISE = 0.2
"""An arm pose is elbow-up when the elbow lies this far above the shoulder axis, metres."""
ELBOW_FRAME = 2
"""DH frame at the elbow joint (after the base and shoulder transforms)."""
PLAN_SEED_STRIDE = 100003
"""Spacing of the planning seeds of consecutive cell seeds (above any episode's query count)."""
RAIL_GAP = 0.001
"""Gap between the workspace's edge and the rail's inner face, metres: points on that face
would otherwise fall into the heightmap's edge column."""
LOST_BELOW = 0.02
"""An object whose centre is this far below the belt surface has fallen off, metres."""


@dataclasses.dataclass(frozen=True)
class Box:
    """An axis-aligned box in world coordinates (metres)."""

    low: tuple[float, float, float]
    high: tuple[float, float, float]

    def contains_xy(self, point: Sequence[float]) -> bool:
        """Whether the point's (x, y) lies inside the box's footprint."""
        return bool(
            self.low[0] <= point[0] <= self.high[0] and self.low[1] <= point[1] <= self.high[1]
        )


class Cell:
    """The simulated work cell; one PyBullet client.

    Args:
        sim: physics, motion, primitive and cell-layout settings.
        ws: workspace and heightmap grid.
        seed: seed of the cell's own random choices (OMPL queries).

    Attributes:
        client: the PyBullet client id.
        robot: the UR5 with its gripper (gsctl.sim.ur5.Robot).
        sensor: the heightmap sensor (gsctl.sim.camera.HeightmapSensor).
        belt, basket, floor: static body ids.
        physics_steps: physics steps since the cell was built or last reset.
        placed_total: objects found in the basket and removed since the last reset.
        lost_total: objects found outside the workspace and removed since the last reset.
    """

    def __init__(self, sim: SimConfig, ws: WorkspaceConfig, seed: int = 0) -> None:
        self.sim = sim
        self.ws = ws
        self.seed = int(seed)
        self.client = p.connect(p.GUI if sim.gui else p.DIRECT)
        self._closed = False
        self.frame_hook: Callable[[], None] | None = None
        """Called every `sim.video_frame_steps` physics steps while a video is recorded."""
        self._build()

    # World construction.

    def reset(self, seed: int | None = None) -> None:
        """Empty the world and rebuild it (fresh physics state, no objects, arm at home)."""
        if seed is not None:
            self.seed = int(seed)
        p.resetSimulation(physicsClientId=self.client)
        self._build()

    def _build(self) -> None:
        c = self.client
        p.setGravity(0.0, 0.0, GRAVITY, physicsClientId=c)
        p.setPhysicsEngineParameter(
            fixedTimeStep=self.sim.time_step,
            numSolverIterations=self.sim.solver_iterations,
            physicsClientId=c,
        )
        self.physics_steps = 0
        self.placed_total = 0
        self.lost_total = 0
        self._objects: list[int] = []
        self._labels: dict[int, str] = {}
        self._belt_running = False
        self.beam_stopped_belt = False
        """The IR beam stopped the last belt feed (not the end of its distance)."""
        self._obs: tuple[np.ndarray, np.ndarray] | None = None
        self._obs_stamp = -1
        self.floor = self._static_box(
            (FLOOR_HALF, FLOOR_HALF, FLOOR_THICKNESS / 2.0),
            (0.0, 0.0, -FLOOR_THICKNESS / 2.0),
            FLOOR_COLOR,
        )
        self.belt_box = self._belt_extent()
        half = [(h - lo) / 2.0 for lo, h in zip(self.belt_box.low, self.belt_box.high, strict=True)]
        centre = [
            (h + lo) / 2.0 for lo, h in zip(self.belt_box.low, self.belt_box.high, strict=True)
        ]
        self.belt = self._static_box(tuple(half), tuple(centre), BELT_COLOR)
        p.changeDynamics(self.belt, -1, lateralFriction=self.sim.belt_friction, physicsClientId=c)
        self.rail = self._make_rail()
        self.basket, self.basket_inner = self._make_basket()
        self.robot = Robot(c, self.sim, self.ws)
        self.robot.reset_q(self.robot.home_q)
        self.self_pairs = self._robot_self_pairs()
        self._sweep_shape, self._sweep_centre = self._shoulder_sweep()
        self.ready_q = self.elbow_up_q(self.to_world(0.0, 0.0, self.sim.approach_height), 0.0)
        self.basket_q = self.elbow_up_q(self.release_point(), 0.0)
        self.sensor = HeightmapSensor(c, self.ws, self.sim, ground=(self.belt,))
        self._plan_queries = 0

    def elbow_up_q(self, position: Sequence[float], yaw: float) -> np.ndarray:
        """Elbow-up joints (radians) putting the tool at world `position` at jaw yaw `yaw`.

        Among the closed-form IK solutions within the practical limits, those whose elbow
        lies at least ELBOW_UP_RISE above the shoulder qualify and the one nearest the home
        pose wins. Primitives use these configurations as IK references, so the arm reaches
        over the belt and the basket with its elbow up instead of sweeping its upper arm low
        over the objects.

        Raises:
            ValueError: no elbow-up solution (a cell layout error).
        """
        robot = self.robot
        target = np.eye(4)
        target[:3, :3] = tool_rotation(yaw)
        target[:3, 3] = np.asarray(position, dtype=float)
        tool_in_flange = np.eye(4)
        tool_in_flange[2, 3] = TOOL_LENGTH
        flange = np.linalg.inv(robot.base_pose) @ target @ np.linalg.inv(tool_in_flange)
        shoulder_z = DH.d[0]
        best, best_dist = None, np.inf
        for solution in ik(flange):
            q = nearest([solution], robot.home_q, PRACTICAL_LIMITS)
            if q is None:
                continue
            elbow_z = dh_frame(q, ELBOW_FRAME)[2, 3]
            dist = float(np.linalg.norm(q - robot.home_q))
            if elbow_z - shoulder_z >= ELBOW_UP_RISE and dist < best_dist:
                best, best_dist = q, dist
        if best is None:
            raise ValueError(f"cell layout: no elbow-up arm pose reaches {tuple(position)}")
        return best

    def _robot_self_pairs(self) -> list[tuple[int, int]]:
        """The robot's link pairs to check for self-collision.

        Pairs that touch at home with the fingers fully open or fully closed (a finger on its
        palm, the fingers on each other, the flange on the wrist) are left out, so only
        pairs that can really come apart are checked.
        """
        c, robot = self.client, self.robot
        fingers = [
            j
            for j in range(p.getNumJoints(robot.body, physicsClientId=c))
            if p.getJointInfo(robot.body, j, physicsClientId=c)[2] == p.JOINT_PRISMATIC
        ]
        saved = [p.getJointState(robot.body, j, physicsClientId=c)[0] for j in fingers]
        pairs: set[tuple[int, int]] | None = None
        for end in (JOINT_INFO_LOWER, JOINT_INFO_UPPER):
            for j in fingers:
                limit = p.getJointInfo(robot.body, j, physicsClientId=c)[end]
                p.resetJointState(robot.body, j, limit, physicsClientId=c)
            checker = CollisionChecker(
                c,
                robot.body,
                robot.arm_joints,
                [],
                self.sim.collision_margin,
                links=robot.link_ids_for_collision,
            )
            found = set(checker.self_pairs)
            pairs = found if pairs is None else pairs & found
        for j, value in zip(fingers, saved, strict=True):
            p.resetJointState(robot.body, j, value, physicsClientId=c)
        return sorted(pairs or ())

    def next_plan_seed(self) -> int:
        """Seed of the next planning query: fixed by the cell's seed and the query count."""
        self._plan_queries += 1
        return self.seed * PLAN_SEED_STRIDE + self._plan_queries

    def _static_box(
        self,
        half_extents: tuple[float, float, float],
        centre: tuple[float, float, float],
        rgba: tuple[float, float, float, float],
    ) -> int:
        c = self.client
        col = p.createCollisionShape(p.GEOM_BOX, halfExtents=half_extents, physicsClientId=c)
        vis = p.createVisualShape(
            p.GEOM_BOX, halfExtents=half_extents, rgbaColor=rgba, physicsClientId=c
        )
        return p.createMultiBody(
            baseMass=0.0,
            baseCollisionShapeIndex=col,
            baseVisualShapeIndex=vis,
            basePosition=centre,
            physicsClientId=c,
        )

    def _belt_extent(self) -> Box:
        """The belt's box: floor to belt surface, around and upstream of the workspace."""
        ox, oy, oz = self.ws.origin_world
        h, s = self.ws.half, self.sim
        return Box(
            (ox - h - s.belt_margin, oy - h - s.belt_runout, 0.0),
            (ox + h + s.belt_margin, oy + h + s.belt_upstream, oz),
        )

    def _make_rail(self) -> int | None:
        """The guard rail on the belt's robot-side edge (None when `sim.rail_height` is 0).

        Without it, clutter pushed or spilled toward the robot can come to rest inside the
        circle the shoulder sweeps when the base turns, and then every swing between the
        belt and the basket collides: the arm is stuck for the rest of the episode.
        """
        s, belt = self.sim, self.belt_box
        if s.rail_height <= 0.0:
            return None
        inner = self.ws.origin_world[0] - self.ws.half - RAIL_GAP
        half = (s.rail_width / 2.0, (belt.high[1] - belt.low[1]) / 2.0, s.rail_height / 2.0)
        centre = (
            inner - s.rail_width / 2.0,
            (belt.high[1] + belt.low[1]) / 2.0,
            belt.high[2] + s.rail_height / 2.0,
        )
        return self._static_box(half, centre, BELT_COLOR)

    def _make_basket(self) -> tuple[int, Box]:
        """The basket: a stand whose top is the basket floor, and four walls; one static body."""
        s, c = self.sim, self.client
        bx, by = s.basket_center
        inner = s.basket_size / 2.0
        wall_h = s.basket_wall_height
        outer = inner + BASKET_WALL
        halves = [(outer, outer, s.basket_floor_z / 2.0)]
        centres = [(0.0, 0.0, s.basket_floor_z / 2.0)]
        wall_z = s.basket_floor_z + wall_h / 2.0
        for sign in (-1.0, 1.0):
            halves.append((BASKET_WALL / 2.0, outer, wall_h / 2.0))
            centres.append((sign * (inner + BASKET_WALL / 2.0), 0.0, wall_z))
            halves.append((inner, BASKET_WALL / 2.0, wall_h / 2.0))
            centres.append((0.0, sign * (inner + BASKET_WALL / 2.0), wall_z))
        col, vis = box_array_shapes(c, halves, centres, BASKET_COLOR)
        body = p.createMultiBody(
            baseMass=0.0,
            baseCollisionShapeIndex=col,
            baseVisualShapeIndex=vis,
            basePosition=(bx, by, 0.0),
            physicsClientId=c,
        )
        box = Box(
            (bx - inner, by - inner, s.basket_floor_z),
            (bx + inner, by + inner, s.basket_floor_z + wall_h),
        )
        return body, box

    # Geometry helpers.

    @property
    def belt_z(self) -> float:
        """World height of the belt surface, metres."""
        return float(self.ws.origin_world[2])

    @property
    def basket_rim_z(self) -> float:
        """World height of the basket's rim, metres."""
        return float(self.basket_inner.high[2])

    def release_point(self) -> np.ndarray:
        """(3,) world point above the basket's centre where a held object is let go."""
        bx, by = self.sim.basket_center
        return np.array([bx, by, self.basket_rim_z + self.sim.release_height])

    def to_world(self, x: float, y: float, z: float = 0.0) -> np.ndarray:
        """(3,) world point of workspace point (x, y, z), metres."""
        return np.asarray(self.ws.origin_world, dtype=float) + np.array([x, y, z])

    def to_workspace(self, point: Sequence[float]) -> np.ndarray:
        """(3,) workspace-frame coordinates of world point `point`."""
        return np.asarray(point, dtype=float) - np.asarray(self.ws.origin_world, dtype=float)

    def object_center(self, body: int) -> np.ndarray:
        """(3,) world centre of the body's axis-aligned bounding box."""
        low, high = p.getAABB(body, physicsClientId=self.client)
        return (np.asarray(low) + np.asarray(high)) / 2.0

    def _shoulder_sweep(self) -> tuple[int, tuple[float, float, float]]:
        """The vertical cylinder the shoulder link sweeps as the base turns: a collision
        shape (not a body) and its world centre. Built with the arm at home, where the link
        lies along the world axes, so its bounding box is tight."""
        c, robot = self.client, self.robot
        low, high = p.getAABB(robot.body, robot.shoulder_link, physicsClientId=c)
        axis = p.getLinkState(robot.body, robot.shoulder_link, physicsClientId=c)[4]
        radius = max(
            math.hypot(x - axis[0], y - axis[1])
            for x in (low[0], high[0])
            for y in (low[1], high[1])
        )
        shape = p.createCollisionShape(
            p.GEOM_CYLINDER, radius=radius, height=high[2] - low[2], physicsClientId=c
        )
        return shape, (axis[0], axis[1], (low[2] + high[2]) / 2.0)

    def in_shoulder_sweep(self, body: int) -> bool:
        """Whether the body reaches within `sim.collision_margin` of the cylinder the shoulder
        sweeps: an object there (one lying across the rail, say) blocks the base's turn to the
        basket and back for as long as it stays, whatever the arm does elsewhere."""
        return bool(
            p.getClosestPoints(
                bodyA=-1,
                bodyB=body,
                distance=self.sim.collision_margin,
                collisionShapeA=self._sweep_shape,
                collisionShapePositionA=self._sweep_centre,
                physicsClientId=self.client,
            )
        )

    def in_basket(self, body: int) -> bool:
        """Whether the body's centre lies inside the basket, below its rim."""
        centre = self.object_center(body)
        box = self.basket_inner
        return box.contains_xy(centre) and box.low[2] <= centre[2] <= box.high[2]

    def in_workspace(self, body: int) -> bool:
        """Whether the body's centre lies over the workspace square and not below the belt."""
        x, y, z = self.to_workspace(self.object_center(body))
        return abs(x) <= self.ws.half and abs(y) <= self.ws.half and z >= -LOST_BELOW

    def beam_broken(self) -> bool:
        """The belt's IR beam: a ray across the belt at the downstream edge hits an object."""
        ox, oy, oz = self.ws.origin_world
        y = oy - self.ws.half
        z = oz + self.sim.beam_height
        # Cast from the far edge toward the rail: an object anywhere on the beam, even one
        # resting against the rail, is hit before the rail itself.
        start = (self.belt_box.high[0], y, z)
        end = (self.belt_box.low[0], y, z)
        hit = p.rayTest(start, end, physicsClientId=self.client)[0]
        return hit[0] in self._objects

    def max_object_height(self) -> float:
        """Height of the highest object point above the belt, metres (0 with no objects)."""
        tops = [p.getAABB(b, physicsClientId=self.client)[1][2] for b in self._objects]
        return max(0.0, max(tops, default=self.belt_z) - self.belt_z)

    def obstacles(self, exclude: Sequence[int] = ()) -> list[int]:
        """Bodies the arm must keep clear of: belt, rail, basket and the objects not in
        `exclude`."""
        fixed = [self.belt] + ([self.rail] if self.rail is not None else []) + [self.basket]
        return [*fixed, *(b for b in self._objects if b not in exclude)]

    # Objects.

    def objects(self) -> list[int]:
        """Body ids of the objects in the world, in spawn order."""
        return list(self._objects)

    def object_under(self, x: float, y: float) -> str:
        """The kind (`ObjectSpec.label`) of the object that a vertical ray down at workspace
        point (x, y) meets first; empty when it meets the belt or nothing. One ray test: it
        reads the scene and moves nothing."""
        top = self.to_world(x, y, self.sim.camera_ray_top)
        bottom = self.to_world(x, y, -0.01)
        hit = p.rayTest(top, bottom, physicsClientId=self.client)[0]
        return self._labels.get(hit[0], "")

    def load(self, specs: Sequence[ObjectSpec]) -> list[int]:
        """Bring the objects of `specs` into the workspace and let them come to rest.

        With `sim.feed == "drop"` they appear at their scene poses (drop heights included);
        with `"belt"` they appear `sim.feed_distance` upstream and ride in on the belt until
        the IR beam is broken or they have travelled that distance. The same as `place`
        followed by `bring_in`.

        Args:
            specs: objects in workspace-frame poses.

        Returns:
            The new body ids.
        """
        bodies = self.place(specs)
        self.bring_in()
        return bodies

    def place(self, specs: Sequence[ObjectSpec]) -> list[int]:
        """Create the objects of `specs` where the feed puts them, without stepping physics.

        With `sim.feed == "drop"` that is their scene poses; with `"belt"`, `sim.feed_distance`
        upstream of them. Scenario checks look at the objects here, before `bring_in`.

        Args:
            specs: objects in workspace-frame poses.

        Returns:
            The new body ids, in the order of `specs`.

        Raises:
            ValueError: `sim.feed` is neither "drop" nor "belt".
        """
        if self.sim.feed not in ("drop", "belt"):
            raise ValueError(f"sim.feed: unknown feed {self.sim.feed!r}; expected 'drop' or 'belt'")
        specs = list(specs)
        if self.sim.feed == "belt":
            shift = self.sim.feed_distance
            specs = [
                dataclasses.replace(
                    s, position=(s.position[0], s.position[1] + shift, s.position[2])
                )
                for s in specs
            ]
        bodies = spawn_objects(self.client, specs, self.ws)
        self._objects.extend(bodies)
        self._labels.update({body: spec.label for body, spec in zip(bodies, specs, strict=True)})
        self._invalidate()
        return bodies

    def bring_in(self) -> None:
        """Let the placed objects ride in on the belt (belt feed) and come to rest (`settle`)."""
        self.beam_stopped_belt = False
        if self.sim.feed == "belt":
            self.settle()
            self.run_belt()
        self.settle()

    def feed_jammed(self) -> int:
        """Objects a belt feed failed to carry in: still upstream of the workspace (centre
        beyond its +y edge) although the belt ran its whole distance (the IR beam never
        stopped it). 0 for a drop feed."""
        if self.sim.feed != "belt" or self.beam_stopped_belt:
            return 0
        half = self.ws.half
        return sum(1 for b in self._objects if self.to_workspace(self.object_center(b))[1] > half)

    def run_belt(self) -> int:
        """Run the belt until the IR beam breaks or the feed distance is covered; steps run."""
        steps_needed = self.sim.feed_distance / (self.sim.belt_speed * self.sim.time_step)
        limit = int(BELT_OVERRUN * steps_needed)
        travel_steps = int(round(steps_needed))
        ran = 0
        self._belt_running = True
        p.changeDynamics(self.belt, -1, lateralFriction=0.0, physicsClientId=self.client)
        try:
            while ran < limit:
                if self.beam_broken():
                    self.beam_stopped_belt = True
                    break
                self.step()
                ran += 1
                if ran >= travel_steps:
                    break
        finally:
            self._belt_running = False
            self._drive_belt(0.0)
            p.changeDynamics(
                self.belt, -1, lateralFriction=self.sim.belt_friction, physicsClientId=self.client
            )
        return ran

    def _on_belt(self) -> list[int]:
        return [
            b
            for b in self._objects
            if p.getContactPoints(self.belt, b, physicsClientId=self.client)
        ]

    def _drive_belt(self, speed: float) -> None:
        for body in self._on_belt():
            linear, angular = p.getBaseVelocity(body, physicsClientId=self.client)
            p.resetBaseVelocity(
                body, (0.0, -speed, linear[2]), angular, physicsClientId=self.client
            )

    def remove(self, body: int) -> None:
        """Delete one object from the world.

        The cached observation stays valid when the object lies where no sensor can see it
        (`HeightmapSensor.may_see`), as a placed object in the basket does: the heightmaps
        without it are the ones with it, and the capture that would confirm so is most of
        an action's sensing time.
        """
        low, high = self._body_box(body)
        p.removeBody(body, physicsClientId=self.client)
        self._objects.remove(body)
        self._labels.pop(body, None)
        if self.sensor.may_see(low, high):
            self._invalidate()

    def _body_box(self, body: int) -> tuple[np.ndarray, np.ndarray]:
        """World AABB of all of a body's links together."""
        c = self.client
        boxes = [
            p.getAABB(body, link, physicsClientId=c)
            for link in range(-1, p.getNumJoints(body, physicsClientId=c))
        ]
        return np.min([b[0] for b in boxes], axis=0), np.max([b[1] for b in boxes], axis=0)

    def remove_lost(self) -> int:
        """Remove the objects in the basket (placed) and those outside the workspace (lost).

        Outside means the object's bounding-box centre lies beyond the workspace square (pushed
        off it, fallen off the belt, on the floor, on the basket's rim) or more than LOST_BELOW
        below the belt surface: the sensors could not show it to the agent any more. An object
        reaching into the shoulder's sweep (`in_shoulder_sweep`, only possible from beyond the
        rail) is lost too: no swing between belt and basket would be free while it stays.

        Returns:
            How many objects were removed; `placed_total` and `lost_total` count each kind.
        """
        removed = 0
        for body in list(self._objects):
            if self.in_basket(body):
                self.placed_total += 1
            elif not self.in_workspace(body) or self.in_shoulder_sweep(body):
                self.lost_total += 1
            else:
                continue
            self.remove(body)
            removed += 1
        return removed

    # Physics.

    @property
    def sim_seconds(self) -> float:
        """Simulated time since the cell was built or last reset, seconds."""
        return self.physics_steps * self.sim.time_step

    def step(self) -> None:
        """One physics step (the belt drives its objects while it runs)."""
        if self._belt_running:
            self._drive_belt(self.sim.belt_speed)
        p.stepSimulation(physicsClientId=self.client)
        self.physics_steps += 1
        if self.frame_hook is not None and self.physics_steps % self.sim.video_frame_steps == 0:
            self.frame_hook()

    def at_rest(self) -> bool:
        """Whether every object moves slower than `sim.settle_speed`."""
        for body in self._objects:
            linear, _ = p.getBaseVelocity(body, physicsClientId=self.client)
            if np.linalg.norm(linear) > self.sim.settle_speed:
                return False
        return True

    def settle(self, max_steps: int | None = None) -> int:
        """Step until the objects are at rest or `max_steps` (default sim.settle_steps) ran."""
        limit = self.sim.settle_steps if max_steps is None else max_steps
        ran = 0
        while ran < limit:
            for _ in range(min(SETTLE_CHECK_EVERY, limit - ran)):
                self.step()
                ran += 1
            if self.at_rest():
                break
        return ran

    # Sensing.

    def _invalidate(self) -> None:
        self._obs = None

    def observe(self) -> tuple[np.ndarray, np.ndarray]:
        """Heightmaps of the workspace, with the arm at home (out of the sensors' view).

        Returns:
            color (H, W, 3) uint8 and height (H, W) float32 metres above the belt. The result
            is cached until the next physics step or object change.
        """
        if self._obs is not None and self._obs_stamp == self.physics_steps:
            return self._obs
        if not np.allclose(self.robot.q(), self.robot.home_q, atol=1e-3):
            self.robot.reset_q(self.robot.home_q)
        self._obs = self.sensor.capture()
        self._obs_stamp = self.physics_steps
        return self._obs

    def surface_height(self, x: float, y: float, radius: float) -> float:
        """Highest heightmap value near workspace point (x, y), metres above the belt.

        The window is the square of half side `radius` (metres) around (x, y), taking every
        pixel it touches; it reads the latest observation (`observe`) and is 0 off the grid.
        """
        _, height = self.observe()
        ws = self.ws
        n = height.shape[0]
        cols = (np.arange(n) + 0.5) * ws.pixel_size - ws.half
        near_x = np.abs(cols - x) <= radius + ws.pixel_size / 2.0
        near_y = np.abs(cols - y) <= radius + ws.pixel_size / 2.0
        window = height[np.ix_(near_y, near_x)]
        return float(window.max()) if window.size else 0.0

    def close(self) -> None:
        """Disconnect the PyBullet client (idempotent)."""
        if not self._closed:
            p.disconnect(physicsClientId=self.client)
            self._closed = True

    def __enter__(self) -> Cell:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
