"""Scenario files (TOML), random clutter and clutter densities.

A scenario file (DESIGN.md, "Scenario files") names a scene and lists its
objects; positions are in the workspace frame (x, y: footprint centre; z: the
lowest point's height above the belt, default 0):

    name = "wedged-row"
    description = "five cubes pressed into a row; one free cylinder"
    [[objects]]
    shape = "cube"
    position = [0.00, -0.05]
    yaw = 90.0
    color = [0.9, 0.2, 0.2]

`load_scenario` checks a file statically; `check_scenario` also builds the scene
in a bare world (a support the size of the workspace at belt height, no robot),
refuses objects that start interpenetrating and lets it settle, refusing any
object that ends outside the workspace or off the belt. Errors are
`ScenarioError`s naming the file and the object; objects are numbered from 1 in
file order.
"""

from __future__ import annotations

import colorsys
import contextlib
import math
import tomllib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pybullet as p

from gsctl.config import DENSITIES, SimConfig, WorkspaceConfig
from gsctl.errors import GsctlError
from gsctl.sim.camera import HeightmapSensor
from gsctl.sim.shapes import SHAPE_NAMES, SHAPES, ObjectSpec, footprint_corners, spawn_objects

TOP_KEYS = ("name", "description", "objects")
"""Keys allowed at the top level of a scenario file."""
OBJECT_KEYS = ("shape", "position", "yaw", "color")
"""Keys allowed in an [[objects]] table."""
MAX_ABS_YAW = 360.0
"""Largest accepted |yaw|, degrees."""
GRAVITY = 9.81
"""Gravitational acceleration, m/s^2."""
SUPPORT_THICKNESS = 0.05
"""Thickness of the bare world's belt-height support, metres."""
SUPPORT_COLOR = (0.18, 0.18, 0.18, 1.0)
"""RGBA of the bare world's support (a dark belt)."""
FLOOR_HALF = 2.0
"""Half side of the floor under the support, metres."""
SETTLE_MIN_STEPS = 24
"""Physics steps always run before rest is tested (objects spawned mid-air start at rest)."""
SETTLE_CHECK_EVERY = 8
"""Physics steps between two rest tests."""
SETTLE_ANGULAR_SPEED = 0.2
"""Objects count as at rest below this angular speed, rad/s (with sim.settle_speed)."""
OFF_BELT_TOLERANCE = 0.01
"""An object whose lowest point is this far below the belt surface fell off it, metres."""
DROP_CANDIDATES = 16
"""Random positions tried per clutter object; the lowest drop wins (spreads, then piles)."""
GOLDEN_RATIO_CONJUGATE = 0.618033988749895
"""Hue step between consecutive random colours: spreads hues evenly for any count."""
CLUTTER_SATURATION = (0.5, 0.9)
"""Range of random clutter colour saturation."""
CLUTTER_VALUE = (0.55, 0.95)
"""Range of random clutter colour brightness."""
PANEL_PIXELS = 320
"""Height of each panel of a scenario picture, pixels."""
PANEL_GAP = 8
"""White gap between the panels of a scenario picture, pixels."""
MIN_HEIGHT_SCALE = 0.05
"""Smallest height range of the colour-mapped heightmap panel, metres."""
PACKED_SHAPES: tuple[str, ...] = ("cube", "cuboid", "plank", "pillar", "half_cylinder")
"""Shapes a packed grid is made of (one per grid); their footprints tile without overlap."""
PACKED_ROWS = (2, 3)
"""Inclusive range of a packed grid's rows."""
PACKED_COLS = (2, 4)
"""Inclusive range of a packed grid's columns."""
PACKED_GAP_M = (0.001, 0.004)
"""Inclusive range of the gap between neighbours in a grid, metres: thinner than a finger."""
PACKED_FREE = (0, 3)
"""Inclusive range of free objects scattered beside a packed grid."""
PACKED_EDGE_M = 0.005
"""Least distance from every footprint corner to the workspace edge, metres."""
PACKED_CLEARANCE_M = 0.03
"""Least gap between the bounding circles of a free object and anything else, metres."""
PACKED_TRIES = 64
"""Random placements tried for a grid, or for one free object, before giving up on it."""


class ScenarioError(GsctlError):
    """A scenario file or clutter request that cannot be used; the message names file and object."""


@dataclass(frozen=True)
class Scenario:
    """One validated scenario file."""

    name: str
    """The file's `name`."""
    description: str
    """The file's `description` (empty when absent)."""
    objects: tuple[ObjectSpec, ...]
    """The objects, in file order."""
    path: str
    """The file the scenario came from."""


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _label(where: str, index: int, shape: str | None) -> str:
    return f"{where}: object {index}" + (f" ({shape})" if shape else "")


def _parse_object(where: str, index: int, table: Any, ws: WorkspaceConfig) -> ObjectSpec:
    if not isinstance(table, dict):
        raise ScenarioError(f"{_label(where, index, None)}: expected an [[objects]] table")
    shape = table.get("shape")
    if "shape" not in table:
        raise ScenarioError(f"{_label(where, index, None)}: missing required key 'shape'")
    if not isinstance(shape, str):
        raise ScenarioError(
            f"{_label(where, index, None)}: 'shape' must be a string, got {shape!r}"
        )
    if shape not in SHAPES:
        raise ScenarioError(
            f"{_label(where, index, shape)}: unknown shape {shape!r}; "
            f"expected one of {', '.join(SHAPE_NAMES)}"
        )
    label = _label(where, index, shape)
    unknown = sorted(set(table) - set(OBJECT_KEYS))
    if unknown:
        raise ScenarioError(
            f"{label}: unknown key(s) {', '.join(unknown)}; expected {', '.join(OBJECT_KEYS)}"
        )
    if "position" not in table:
        raise ScenarioError(f"{label}: missing required key 'position' ([x, y] or [x, y, z])")
    position = table["position"]
    if (
        not isinstance(position, list)
        or len(position) not in (2, 3)
        or not all(_is_number(v) for v in position)
    ):
        raise ScenarioError(
            f"{label}: 'position' must be [x, y] or [x, y, z] in metres, got {position!r}"
        )
    x, y = float(position[0]), float(position[1])
    z = float(position[2]) if len(position) == 3 else 0.0
    if z < 0.0:
        raise ScenarioError(f"{label}: position z = {z} m is below the belt (must be >= 0)")
    yaw = table.get("yaw", 0.0)
    if not _is_number(yaw) or abs(yaw) > MAX_ABS_YAW:
        raise ScenarioError(
            f"{label}: 'yaw' must be a number of degrees in [-360, 360], got {yaw!r}"
        )
    color = table.get("color")
    if color is not None and (
        not isinstance(color, list)
        or len(color) != 3
        or not all(_is_number(c) and 0.0 <= c <= 1.0 for c in color)
    ):
        raise ScenarioError(
            f"{label}: 'color' must be [r, g, b] with values in 0..1, got {color!r}"
        )
    corners = footprint_corners(shape, x, y, float(yaw))
    reach = np.abs(corners).max(axis=0)
    for axis, extent in zip("xy", reach, strict=True):
        if extent > ws.half + 1e-9:
            raise ScenarioError(
                f"{label}: footprint reaches |{axis}| = {extent:.3f} m, outside the workspace "
                f"(|x|, |y| <= {ws.half:.3f} m)"
            )
    return ObjectSpec(
        shape=shape,
        position=(x, y, z),
        yaw=float(yaw),
        color=None if color is None else (float(color[0]), float(color[1]), float(color[2])),
    )


def load_scenario(path: str | Path, ws: WorkspaceConfig | None = None) -> Scenario:
    """Read and statically validate one scenario file.

    Args:
        path: the TOML file.
        ws: workspace whose bounds the footprints must respect (default WorkspaceConfig()).

    Raises:
        ScenarioError: unreadable or not TOML, missing or unknown keys, no objects,
            unknown shapes, ill-formed position / yaw / colour, footprint outside the
            workspace. The message names the file and the object.
    """
    ws = ws or WorkspaceConfig()
    where = str(path)
    try:
        text = Path(path).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as error:
        raise ScenarioError(f"{where}: cannot read the file: {error}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as error:
        raise ScenarioError(f"{where}: not valid TOML: {error}") from None
    unknown = sorted(set(data) - set(TOP_KEYS))
    if unknown:
        raise ScenarioError(
            f"{where}: unknown key(s) {', '.join(unknown)}; expected {', '.join(TOP_KEYS)}"
        )
    if "name" not in data:
        raise ScenarioError(f"{where}: missing required key 'name'")
    name = data["name"]
    if not isinstance(name, str) or not name.strip():
        raise ScenarioError(f"{where}: 'name' must be a non-empty string, got {name!r}")
    description = data.get("description", "")
    if not isinstance(description, str):
        raise ScenarioError(f"{where}: 'description' must be a string, got {description!r}")
    objects = data.get("objects")
    if not objects:
        raise ScenarioError(f"{where}: no objects (add at least one [[objects]] table)")
    if not isinstance(objects, list):
        raise ScenarioError(f"{where}: 'objects' must be a list of [[objects]] tables")
    specs = tuple(
        _parse_object(where, index, table, ws) for index, table in enumerate(objects, start=1)
    )
    return Scenario(name=name, description=description, objects=specs, path=where)


@contextlib.contextmanager
def bare_world(ws: WorkspaceConfig, sim: SimConfig) -> Iterator[int]:
    """A DIRECT PyBullet client with a floor and a workspace-sized support at belt height.

    The support has the belt's friction (sim.belt_friction); anything that leaves the
    workspace square falls off it to the floor at z = 0.

    Yields:
        The client id (disconnected on exit).
    """
    client = p.connect(p.DIRECT)
    try:
        p.setGravity(0.0, 0.0, -GRAVITY, physicsClientId=client)
        p.setPhysicsEngineParameter(
            fixedTimeStep=sim.time_step,
            numSolverIterations=sim.solver_iterations,
            physicsClientId=client,
        )
        floor = p.createCollisionShape(
            p.GEOM_BOX,
            halfExtents=(FLOOR_HALF, FLOOR_HALF, SUPPORT_THICKNESS / 2),
            physicsClientId=client,
        )
        p.createMultiBody(
            0.0, floor, -1, basePosition=(0.0, 0.0, -SUPPORT_THICKNESS / 2), physicsClientId=client
        )
        half = (ws.half, ws.half, SUPPORT_THICKNESS / 2)
        support_col = p.createCollisionShape(p.GEOM_BOX, halfExtents=half, physicsClientId=client)
        support_vis = p.createVisualShape(
            p.GEOM_BOX, halfExtents=half, rgbaColor=SUPPORT_COLOR, physicsClientId=client
        )
        ox, oy, oz = ws.origin_world
        support = p.createMultiBody(
            0.0,
            support_col,
            support_vis,
            basePosition=(ox, oy, oz - SUPPORT_THICKNESS / 2),
            physicsClientId=client,
        )
        p.changeDynamics(support, -1, lateralFriction=sim.belt_friction, physicsClientId=client)
        yield client
    finally:
        p.disconnect(physicsClientId=client)


def settle(client: int, bodies: list[int], sim: SimConfig, max_steps: int | None = None) -> int:
    """Step physics until every body is at rest or `max_steps` (default sim.settle_steps) ran.

    Returns:
        The number of physics steps taken.
    """
    limit = sim.settle_steps if max_steps is None else max_steps
    steps = 0
    while steps < limit:
        chunk = min(SETTLE_CHECK_EVERY, limit - steps)
        for _ in range(chunk):
            p.stepSimulation(physicsClientId=client)
        steps += chunk
        if steps >= SETTLE_MIN_STEPS and _at_rest(client, bodies, sim):
            break
    return steps


def _at_rest(client: int, bodies: list[int], sim: SimConfig) -> bool:
    for body in bodies:
        linear, angular = p.getBaseVelocity(body, physicsClientId=client)
        if np.linalg.norm(linear) > sim.settle_speed or np.linalg.norm(angular) > (
            SETTLE_ANGULAR_SPEED
        ):
            return False
    return True


def _check_start(
    where: str, client: int, bodies: list[int], specs: tuple[ObjectSpec, ...], tol: float
) -> None:
    p.performCollisionDetection(physicsClientId=client)
    for i, a in enumerate(bodies):
        for j in range(i + 1, len(bodies)):
            points = p.getClosestPoints(a, bodies[j], 0.0, physicsClientId=client)
            depth = -min((pt[8] for pt in points), default=0.0)
            if depth > tol:
                raise ScenarioError(
                    f"{where}: object {i + 1} ({specs[i].shape}) and object {j + 1} "
                    f"({specs[j].shape}) interpenetrate by {depth * 1000:.1f} mm at the start"
                )


def _check_end(
    where: str, client: int, bodies: list[int], specs: tuple[ObjectSpec, ...], ws: WorkspaceConfig
) -> None:
    ox, oy, oz = ws.origin_world
    for index, (body, spec) in enumerate(zip(bodies, specs, strict=True), start=1):
        low, high = p.getAABB(body, physicsClientId=client)
        cx = (low[0] + high[0]) / 2 - ox
        cy = (low[1] + high[1]) / 2 - oy
        label = _label(where, index, spec.shape)
        if low[2] < oz - OFF_BELT_TOLERANCE:
            raise ScenarioError(
                f"{label}: fell off the belt while settling (its lowest point ended "
                f"{oz - low[2]:.3f} m below the belt surface)"
            )
        if abs(cx) > ws.half or abs(cy) > ws.half:
            raise ScenarioError(
                f"{label}: ended outside the workspace at ({cx:.3f}, {cy:.3f}) m after settling"
            )


@contextlib.contextmanager
def _settled(
    scenario: Scenario, ws: WorkspaceConfig, sim: SimConfig
) -> Iterator[tuple[int, list[int]]]:
    with bare_world(ws, sim) as client:
        bodies = spawn_objects(client, list(scenario.objects), ws)
        _check_start(scenario.path, client, bodies, scenario.objects, sim.scenario_penetration_tol)
        settle(client, bodies, sim)
        _check_end(scenario.path, client, bodies, scenario.objects, ws)
        yield client, bodies


def check_scenario(path: str | Path, ws: WorkspaceConfig, sim: SimConfig) -> Scenario:
    """Load a scenario and settle it in a bare world (support at belt height, no robot).

    Raises:
        ScenarioError: any `load_scenario` error; two objects interpenetrating by more
            than sim.scenario_penetration_tol at the start; an object ending outside the
            workspace or off the belt after up to sim.settle_steps physics steps.
    """
    scenario = load_scenario(path, ws)
    with _settled(scenario, ws, sim):
        pass
    return scenario


def _clutter_color(
    first_hue: float, k: int, rng: np.random.Generator
) -> tuple[float, float, float]:
    """Colour of the k-th object of a scene: hues a golden-ratio step apart from the first."""
    hue = (first_hue + k * GOLDEN_RATIO_CONJUGATE) % 1.0
    saturation = rng.uniform(*CLUTTER_SATURATION)
    value = rng.uniform(*CLUTTER_VALUE)
    r, g, b = colorsys.hsv_to_rgb(hue, saturation, value)
    return (round(r, 4), round(g, 4), round(b, 4))


def random_clutter(
    rng: np.random.Generator, n: int, ws: WorkspaceConfig, sim: SimConfig
) -> list[ObjectSpec]:
    """`n` random objects to drop into the workspace as a pile.

    Shapes are uniform over the 10 kinds, yaws uniform in [0, 360) degrees, colours
    spread over hues. Each object is dropped from sim.drop_height, or sim.drop_spacing
    above the top of the highest earlier object whose footprint it overlaps, so no two
    objects start interpenetrating and the later ones fall onto the earlier ones. Its
    footprint centre is the lowest-drop one of DROP_CANDIDATES positions uniform in the
    central square of half side sim.clutter_region * ws.half (and inside the workspace):
    a small `n` spreads over the centre, a large one (25-30) piles up there without
    towers so tall that their falls throw objects out of the workspace.

    Args:
        rng: the only source of randomness (same state, same clutter).
        n: number of objects (>= 0).

    Returns:
        The specs, in drop order (lowest first).
    """
    if n < 0:
        raise ScenarioError(f"random clutter: object count must be >= 0, got {n}")
    region = sim.clutter_region * ws.half
    first_hue = rng.random()
    # Footprints, bounding circles (x, y, r) and tops of the objects placed so far.
    corners_so_far: list[np.ndarray] = []
    circles = np.zeros((n, 3))
    tops = np.zeros(n)
    specs = []
    for k in range(n):
        shape = SHAPE_NAMES[int(rng.integers(len(SHAPE_NAMES)))]
        yaw = float(rng.uniform(0.0, 360.0))
        info = SHAPES[shape]
        radius = math.hypot(*info.footprint) / 2.0
        limit = max(0.0, min(region, ws.half - radius))
        candidates = rng.uniform(-limit, limit, size=(DROP_CANDIDATES, 2))
        color = _clutter_color(first_hue, k, rng)
        best: tuple[float, float, float, np.ndarray] | None = None
        for cx, cy in candidates:
            corners = footprint_corners(shape, float(cx), float(cy), yaw)
            reach = np.hypot(circles[:k, 0] - cx, circles[:k, 1] - cy) < circles[:k, 2] + radius
            z = sim.drop_height
            for j in np.nonzero(reach)[0]:
                if tops[j] + sim.drop_spacing > z and _rectangles_overlap(
                    corners, corners_so_far[j]
                ):
                    z = tops[j] + sim.drop_spacing
            if best is None or z < best[0]:
                best = (z, float(cx), float(cy), corners)
        z, x, y, corners = best
        corners_so_far.append(corners)
        circles[k] = (x, y, radius)
        tops[k] = z + info.height
        specs.append(ObjectSpec(shape=shape, position=(x, y, float(z)), yaw=yaw, color=color))
    return specs


def _inside(corners: np.ndarray, ws: WorkspaceConfig) -> bool:
    return bool(np.all(np.abs(corners) <= ws.half - PACKED_EDGE_M))


def _packed_grid(
    rng: np.random.Generator, ws: WorkspaceConfig
) -> tuple[str, list[tuple[float, float]], float] | None:
    """A shape, footprint centres (x, y) and a yaw for one grid that fits the workspace."""
    shape = PACKED_SHAPES[int(rng.integers(len(PACKED_SHAPES)))]
    fx, fy = SHAPES[shape].footprint
    rows = int(rng.integers(PACKED_ROWS[0], PACKED_ROWS[1] + 1))
    cols = int(rng.integers(PACKED_COLS[0], PACKED_COLS[1] + 1))
    gap = float(rng.uniform(*PACKED_GAP_M))
    # Local grid: columns along the shape's x, rows along its y, centred on the origin.
    local = np.array(
        [
            ((c - (cols - 1) / 2) * (fx + gap), (r - (rows - 1) / 2) * (fy + gap))
            for r in range(rows)
            for c in range(cols)
        ]
    )
    for _ in range(PACKED_TRIES):
        yaw = float(rng.uniform(0.0, 360.0))
        cos, sin = math.cos(math.radians(yaw)), math.sin(math.radians(yaw))
        centre = rng.uniform(-ws.half, ws.half, size=2)
        points = local @ np.array([[cos, sin], [-sin, cos]]) + centre
        if all(_inside(footprint_corners(shape, x, y, yaw), ws) for x, y in points):
            return shape, [(float(x), float(y)) for x, y in points], yaw
    return None


def packed_layout(rng: np.random.Generator, ws: WorkspaceConfig) -> list[ObjectSpec]:
    """A locked scene drawn at random: a grid of one shape packed tighter than a finger.

    The grid (PACKED_ROWS x PACKED_COLS objects of one of PACKED_SHAPES, gaps in
    PACKED_GAP_M) stands at a random place and yaw wholly inside the workspace. With
    two or more rows and columns, no grid object has both opposite faces free along
    either of its axes, so a slide has to open the grid before a straight grasp can.
    PACKED_FREE free objects of any shape lie apart from it. Nothing starts in
    contact (every object rests on the belt, z = 0), so no settling is needed; the
    same rng state gives the same scene.

    Args:
        rng: the only source of randomness.
        ws: the workspace the scene must fit.

    Returns:
        The specs, grid first.

    Raises:
        ScenarioError: no grid of the drawn size fits this workspace.
    """
    first_hue = rng.random()
    grid = None
    for _ in range(PACKED_TRIES):
        grid = _packed_grid(rng, ws)
        if grid is not None:
            break
    if grid is None:
        raise ScenarioError(f"packed layout: no grid fits a {ws.size_m} m workspace")
    shape, centres, yaw = grid
    specs = []
    for k, (x, y) in enumerate(centres):
        color = _clutter_color(first_hue, k, rng)
        specs.append(ObjectSpec(shape=shape, position=(x, y, 0.0), yaw=yaw, color=color))
    radius = math.hypot(*SHAPES[shape].footprint) / 2.0
    circles = [(x, y, radius) for x, y in centres]
    for k in range(int(rng.integers(PACKED_FREE[0], PACKED_FREE[1] + 1))):
        free = SHAPE_NAMES[int(rng.integers(len(SHAPE_NAMES)))]
        free_radius = math.hypot(*SHAPES[free].footprint) / 2.0
        free_yaw = float(rng.uniform(0.0, 360.0))
        color = _clutter_color(first_hue, len(centres) + k, rng)
        for _ in range(PACKED_TRIES):
            x, y = (float(v) for v in rng.uniform(-ws.half, ws.half, size=2))
            apart = all(
                math.hypot(x - cx, y - cy) >= cr + free_radius + PACKED_CLEARANCE_M
                for cx, cy, cr in circles
            )
            if apart and _inside(footprint_corners(free, x, y, free_yaw), ws):
                specs.append(
                    ObjectSpec(shape=free, position=(x, y, 0.0), yaw=free_yaw, color=color)
                )
                circles.append((x, y, free_radius))
                break
    return specs


def _rectangles_overlap(a: np.ndarray, b: np.ndarray) -> bool:
    """Whether two rectangles, corners (4, 2) in order, overlap (separating-axis test).

    A rectangle's two edge directions are also its edge normals, so they are the only
    candidate separating axes besides the other rectangle's.
    """
    axes = np.concatenate([a[1:3] - a[0:2], b[1:3] - b[0:2]])
    pa, pb = a @ axes.T, b @ axes.T
    return bool(np.all((pa.max(axis=0) > pb.min(axis=0)) & (pb.max(axis=0) > pa.min(axis=0))))


def density_objects(rng: np.random.Generator, density: str) -> int:
    """Object count of a clutter of `density` ('min', 'medium', 'max'): uniform in its range."""
    if density not in DENSITIES:
        raise ScenarioError(
            f"unknown clutter density {density!r}; expected one of {', '.join(DENSITIES)}"
        )
    low, high = DENSITIES[density]
    return int(rng.integers(low, high + 1))


def complicated_scenarios(root: Path | None = None) -> list[Path]:
    """The scenario files of the `complicated` density, sorted by name.

    Args:
        root: folder of .toml files; default the repository's scenarios/complicated/.

    Raises:
        ScenarioError: the folder does not exist or holds no .toml file.
    """
    folder = Path(root) if root is not None else _default_complicated_root()
    if not folder.is_dir():
        raise ScenarioError(f"{folder}: no such scenario folder")
    files = sorted(folder.glob("*.toml"))
    if not files:
        raise ScenarioError(f"{folder}: no .toml scenario files")
    return files


def _default_complicated_root() -> Path:
    return Path(__file__).resolve().parent.parent / "scenarios" / "complicated"


def _height_panel(height: np.ndarray) -> np.ndarray:
    scale = max(float(height.max()), MIN_HEIGHT_SCALE)
    levels = np.clip(height / scale * 255.0, 0, 255).astype(np.uint8)
    bgr = cv2.applyColorMap(levels, cv2.COLORMAP_VIRIDIS)
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def render_scenario(
    path: str | Path, out_png: str | Path, ws: WorkspaceConfig, sim: SimConfig
) -> None:
    """Settle a scenario and write a picture of it.

    The picture shows, left to right: the perspective camera's view, the colour
    heightmap and the height heightmap, which maps 0..max(height, 5 cm) onto the
    viridis colour map.

    Raises:
        ScenarioError: the file fails `check_scenario`, or the picture cannot be written.
    """
    scenario = load_scenario(path, ws)
    with _settled(scenario, ws, sim) as (client, _):
        sensor = HeightmapSensor(client, ws, sim)
        color, height = sensor.capture()
        width = round(PANEL_PIXELS * sim.perspective_resolution[0] / sim.perspective_resolution[1])
        view = sensor.perspective_image(width, PANEL_PIXELS)
    size = (PANEL_PIXELS, PANEL_PIXELS)
    panels = [
        view,
        cv2.resize(color, size, interpolation=cv2.INTER_NEAREST),
        cv2.resize(_height_panel(height), size, interpolation=cv2.INTER_NEAREST),
    ]
    gap = np.full((PANEL_PIXELS, PANEL_GAP, 3), 255, dtype=np.uint8)
    picture = np.concatenate([panels[0], gap, panels[1], gap, panels[2]], axis=1)
    out = Path(out_png)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        written = cv2.imwrite(str(out), cv2.cvtColor(picture, cv2.COLOR_RGB2BGR))
    except (OSError, cv2.error) as error:
        raise ScenarioError(f"{out}: cannot write the picture: {error}") from None
    if not written:
        raise ScenarioError(f"{out}: cannot write the picture (unsupported extension or path)")
