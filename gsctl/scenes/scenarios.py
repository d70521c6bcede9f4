"""Scenes: scenario files, random clutter, packed grids and clutter densities.

The scenario file format (`load_scenario`, `Scenario`, `ScenarioError`,
`complicated_scenarios`, `scenario_set_files`) is gsctl.scenes.scenario_files', re-exported
here. Checking a file's scene in the environment's own work cell and picturing it need
PyBullet and live in gsctl.sim.scenario_check (`check_scenario`, `render_scenario`);
nothing here needs it.
"""

from __future__ import annotations

import colorsys
import dataclasses
import functools
import math
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from gsctl.core.config import (
    BLOCKS,
    DENSITIES,
    SCENARIO_SETS,
    VPG_OBJECTS,
    VPG_RANDOM,
    SimConfig,
    WorkspaceConfig,
)
from gsctl.scenes.mesh_geometry import DECOMPOSITION_SUFFIX, MeshError
from gsctl.scenes.object_sets import ObjectSet, object_set
from gsctl.scenes.scenario_files import (
    MAX_ABS_YAW,
    OBJECT_KEYS,
    TOP_KEYS,
    Scenario,
    ScenarioError,
    complicated_scenarios,
    load_scenario,
    object_label,
    scenario_set_files,
    scenarios_root,
)
from gsctl.scenes.shape_geometry import (
    MESH,
    SHAPE_NAMES,
    SHAPES,
    ObjectSpec,
    footprint_corners,
    object_corners,
    object_size,
)

__all__ = [
    "MAX_ABS_YAW",
    "OBJECT_KEYS",
    "TOP_KEYS",
    "Scenario",
    "ScenarioError",
    "category_scene",
    "complicated_scenarios",
    "density_objects",
    "load_scenario",
    "object_label",
    "packed_layout",
    "random_clutter",
    "scenario_set_files",
    "vpg_clutter",
    "vpg_meshes",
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
VPG_MESH_FOLDER = Path("vpg") / "blocks"
"""VPG's block meshes, under the repository's scenarios/."""
VPG_PALETTE: tuple[tuple[float, float, float], ...] = (
    (0.3059, 0.4745, 0.6549),
    (0.3490, 0.6314, 0.3098),
    (0.6118, 0.4588, 0.3725),
    (0.9490, 0.5569, 0.1686),
    (0.9294, 0.7882, 0.2824),
    (0.7294, 0.6902, 0.6745),
    (1.0000, 0.3412, 0.3490),
    (0.6902, 0.4784, 0.6314),
    (0.4627, 0.7176, 0.6980),
    (1.0000, 0.6157, 0.6549),
)
"""The ten colours VPG gives its objects in turn (RGB, 0..1), as its test cases hold them."""
VPG_DROP_MARGIN_M = 0.1
"""VPG drops its clutter over its workspace shrunk by this on every side, metres."""


def _clutter_color(
    first_hue: float, k: int, rng: np.random.Generator
) -> tuple[float, float, float]:
    """Colour of the k-th object of a scene: hues a golden-ratio step apart from the first."""
    hue = (first_hue + k * GOLDEN_RATIO_CONJUGATE) % 1.0
    saturation = rng.uniform(*CLUTTER_SATURATION)
    value = rng.uniform(*CLUTTER_VALUE)
    r, g, b = colorsys.hsv_to_rgb(hue, saturation, value)
    return (round(r, 4), round(g, 4), round(b, 4))


class _Pile:
    """The objects of a random clutter dropped so far: footprints, bounding circles, tops.

    Each new object drops from sim.drop_height, or sim.drop_spacing above the top of the
    highest earlier object whose footprint it overlaps, so no two objects start
    interpenetrating. Its footprint centre is the lowest-drop one of DROP_CANDIDATES
    positions uniform in the central square of half side sim.clutter_region * ws.half
    (and inside the workspace).
    """

    def __init__(self, ws: WorkspaceConfig, sim: SimConfig, region: float | None = None) -> None:
        self.ws, self.sim = ws, sim
        self.region = sim.clutter_region * ws.half if region is None else region
        """Half side of the square the footprint centres are drawn in, metres."""
        self.corners: list[np.ndarray] = []
        self.circles: list[tuple[float, float, float]] = []
        self.tops: list[float] = []

    def drop(
        self,
        rng: np.random.Generator,
        radius: float,
        height: float,
        corners_at: Callable[[float, float], np.ndarray],
    ) -> tuple[float, float, float]:
        """Footprint centre x, y and drop height z (metres) of the next object.

        Args:
            rng: draws the DROP_CANDIDATES positions (nothing else).
            radius: the object's bounding-circle radius, metres.
            height: its height, metres.
            corners_at: its footprint corners (4, 2) centred at a given (x, y).
        """
        limit = max(0.0, min(self.region, self.ws.half - radius))
        candidates = rng.uniform(-limit, limit, size=(DROP_CANDIDATES, 2))
        circles = np.array(self.circles).reshape(-1, 3)
        best: tuple[float, float, float, np.ndarray] | None = None
        for cx, cy in candidates:
            corners = corners_at(float(cx), float(cy))
            reach = np.hypot(circles[:, 0] - cx, circles[:, 1] - cy) < circles[:, 2] + radius
            z = self.sim.drop_height
            for j in np.nonzero(reach)[0]:
                if self.tops[j] + self.sim.drop_spacing > z and _rectangles_overlap(
                    corners, self.corners[j]
                ):
                    z = self.tops[j] + self.sim.drop_spacing
            if best is None or z < best[0]:
                best = (z, float(cx), float(cy), corners)
        assert best is not None  # DROP_CANDIDATES > 0
        z, x, y, corners = best
        self.corners.append(corners)
        self.circles.append((x, y, radius))
        self.tops.append(z + height)
        return x, y, float(z)


def random_clutter(
    rng: np.random.Generator,
    n: int,
    ws: WorkspaceConfig,
    sim: SimConfig,
    objects: ObjectSet | None = None,
) -> list[ObjectSpec]:
    """`n` random objects to drop into the workspace as a pile.

    Each object is what `objects` draws (blocks: shapes uniform over the 10 kinds, yaws
    uniform in [0, 360) degrees); colours spread over hues. Each object is dropped from
    sim.drop_height, or sim.drop_spacing above the top of the highest earlier object whose
    footprint it overlaps, so no two objects start interpenetrating and the later ones
    fall onto the earlier ones. Its footprint centre is the lowest-drop one of
    DROP_CANDIDATES positions uniform in the central square of half side
    sim.clutter_region * ws.half (and inside the workspace): a small `n` spreads over the
    centre, a large one (25-30) piles up there without towers so tall that their falls
    throw objects out of the workspace.

    Args:
        rng: the only source of randomness (same state, same clutter).
        n: number of objects (>= 0).
        objects: the object set (default the blocks, gsctl.scenes.object_sets).

    Returns:
        The specs, in drop order (lowest first).

    Raises:
        ScenarioError: a negative count.
        MeshError: a novel object whose mesh cannot be read or fitted.
    """
    if n < 0:
        raise ScenarioError(f"random clutter: object count must be >= 0, got {n}")
    chosen = objects if objects is not None else object_set(BLOCKS)
    pile = _Pile(ws, sim)
    first_hue = rng.random()
    specs = []
    for k in range(n):
        spec = chosen.draw(rng)
        fx, fy, height = object_size(spec)
        x, y, z = pile.drop(
            rng, math.hypot(fx, fy) / 2.0, height, functools.partial(object_corners, spec)
        )
        color = _clutter_color(first_hue, k, rng)
        specs.append(dataclasses.replace(spec, position=(x, y, z), color=color))
    return specs


def vpg_meshes(folder: Path | None = None) -> list[Path]:
    """VPG's block meshes, sorted by name (their decompositions left out).

    Args:
        folder: default the repository's scenarios/vpg/blocks/.

    Raises:
        ScenarioError: the folder does not exist or holds no mesh.
    """
    root = Path(folder) if folder is not None else scenarios_root() / VPG_MESH_FOLDER
    if not root.is_dir():
        raise ScenarioError(f"{root}: no such mesh folder")
    meshes = sorted(
        path for path in root.glob("*.obj") if not path.name.endswith(DECOMPOSITION_SUFFIX)
    )
    if not meshes:
        raise ScenarioError(f"{root}: no .obj meshes")
    return meshes


def vpg_clutter(
    rng: np.random.Generator,
    ws: WorkspaceConfig,
    sim: SimConfig,
    n: int = VPG_OBJECTS,
    meshes: Sequence[Path] | None = None,
) -> list[ObjectSpec]:
    """VPG's random clutter: `n` of its block meshes dropped as a pile (`vpg-random`).

    As VPG draws its clutter: each object a uniformly chosen mesh, each of its three
    angles (here roll, pitch, yaw) uniform in [0, 360) degrees, colours cycling through
    VPG's palette (VPG_PALETTE), footprint centres uniform over the workspace less
    VPG_DROP_MARGIN_M on every side (VPG's drop area). The drop heights and the choice
    among DROP_CANDIDATES positions follow `random_clutter`.

    Args:
        rng: the only source of randomness.
        ws: the workspace.
        sim: drop height, spacing and clutter region.
        n: number of objects.
        meshes: the mesh files (default `vpg_meshes()`).

    Returns:
        The specs, in drop order.

    Raises:
        ScenarioError: no meshes, or a mesh that cannot be used.
    """
    files = [str(path) for path in (meshes if meshes is not None else vpg_meshes())]
    if not files:
        raise ScenarioError("vpg clutter: no meshes")
    pile = _Pile(ws, sim, region=max(0.0, ws.half - VPG_DROP_MARGIN_M))
    specs = []
    for k in range(n):
        mesh = files[int(rng.integers(len(files)))]
        roll, pitch, yaw = (float(a) for a in rng.uniform(0.0, 360.0, size=3))
        color = VPG_PALETTE[k % len(VPG_PALETTE)]
        spec = ObjectSpec(
            shape=MESH, position=(0.0, 0.0, 0.0), yaw=yaw, color=color, roll=roll,
            pitch=pitch, mesh=mesh,
        )  # fmt: skip
        try:
            fx, fy, height = object_size(spec)
        except MeshError as error:
            raise ScenarioError(f"vpg clutter: {error}") from None
        x, y, z = pile.drop(
            rng, math.hypot(fx, fy) / 2.0, height, functools.partial(object_corners, spec)
        )
        specs.append(dataclasses.replace(spec, position=(x, y, z)))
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


def category_scene(
    rng: np.random.Generator, category: str, ws: WorkspaceConfig, sim: SimConfig
) -> list[ObjectSpec]:
    """A scene of a scenario-set category (SCENARIO_SETS: one of its files, drawn) or of
    `vpg-random`.

    Raises:
        ScenarioError: another category, no files, or a file or mesh that cannot be used.
    """
    if category in SCENARIO_SETS:
        files = scenario_set_files(category)
        chosen = files[int(rng.integers(len(files)))]
        return list(load_scenario(chosen, ws).objects)
    if category == VPG_RANDOM:
        return vpg_clutter(rng, ws, sim)
    raise ScenarioError(
        f"unknown scene category {category!r}; expected one of "
        f"{', '.join([*SCENARIO_SETS, VPG_RANDOM])}"
    )


def density_objects(rng: np.random.Generator, density: str) -> int:
    """Object count of a clutter of `density` ('min', 'medium', 'max'): uniform in its range."""
    if density not in DENSITIES:
        raise ScenarioError(
            f"unknown clutter density {density!r}; expected one of {', '.join(DENSITIES)}"
        )
    low, high = DENSITIES[density]
    return int(rng.integers(low, high + 1))
