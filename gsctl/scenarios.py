"""Scenes: scenario files, random clutter, packed grids and clutter densities.

The scenario file format (`load_scenario`, `Scenario`, `ScenarioError`,
`complicated_scenarios`) is gsctl.scenario_files', re-exported here. Checking a file's
scene in the environment's own work cell and picturing it need PyBullet and live in
gsctl.sim.scenario_check (`check_scenario`, `render_scenario`); nothing here needs it.
"""

from __future__ import annotations

import colorsys
import math

import numpy as np

from gsctl.config import DENSITIES, SimConfig, WorkspaceConfig
from gsctl.scenario_files import (
    MAX_ABS_YAW,
    OBJECT_KEYS,
    TOP_KEYS,
    Scenario,
    ScenarioError,
    complicated_scenarios,
    load_scenario,
    object_label,
)
from gsctl.sim.shape_geometry import SHAPE_NAMES, SHAPES, ObjectSpec, footprint_corners

__all__ = [
    "MAX_ABS_YAW",
    "OBJECT_KEYS",
    "TOP_KEYS",
    "Scenario",
    "ScenarioError",
    "complicated_scenarios",
    "density_objects",
    "load_scenario",
    "object_label",
    "packed_layout",
    "random_clutter",
]

DROP_CANDIDATES = 16
"""Random positions tried per clutter object; the lowest drop wins (spreads, then piles)."""
GOLDEN_RATIO_CONJUGATE = 0.618033988749895
"""Hue step between consecutive random colours: spreads hues evenly for any count."""
CLUTTER_SATURATION = (0.5, 0.9)
"""Range of random clutter colour saturation."""
CLUTTER_VALUE = (0.55, 0.95)
"""Range of random clutter colour brightness."""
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
