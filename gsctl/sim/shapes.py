"""The 10 object shapes of DESIGN.md, built as PyBullet bodies.

Every shape is described in its own *base frame*: origin at the centre of its
footprint (its bounding box seen from above) on its lowest point, z up, yaw 0.
At yaw 0 the longest footprint side runs along x; the half-cylinder's and the
prism's axes run along x; the arch stands on legs at its two x ends with its
tunnel along y; the l_block's corner is at (-x, -y); the t_block's stem points
toward -y.

Collision geometry:
    - cube, cuboid, plank, pillar: one box; cylinder: one cylinder.
    - arch, l_block, t_block (concave): a compound of boxes
      (`createCollisionShapeArray`), so tunnels and notches stay open.
    - half_cylinder, triangular_prism: convex hulls of vertices generated here.
      Bullet pads a convex hull by its collision margin, so the hull vertices
      are inset by that margin and the padded surface is the nominal one.

Masses come from a wood-like density and the shape's true volume; the link
frame sits at the centre of mass, so the simulated body balances correctly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pybullet as p

from gsctl.config import WorkspaceConfig

SHAPE_NAMES: tuple[str, ...] = (
    "cube",
    "cuboid",
    "plank",
    "pillar",
    "cylinder",
    "half_cylinder",
    "triangular_prism",
    "arch",
    "l_block",
    "t_block",
)
"""The 10 shape names of the contract, in DESIGN.md order."""

DENSITY_KG_M3 = 650.0
"""Wood-like material density of every object, kg/m^3."""
LATERAL_FRICTION = 0.7
"""Coulomb friction coefficient of every object."""
SPINNING_FRICTION = 0.001
"""Torsional friction about the contact normal (small: objects may pivot when pushed)."""
ROLLING_FRICTION = 0.001
"""Rolling friction (small: a cylinder on its side still rolls)."""
RESTITUTION = 0.0
"""Bounciness; wood on a rubber belt barely bounces."""
HULL_MARGIN = 0.001
"""Bullet's default collision margin of a convex hull, metres (the hull is inset by it)."""
ARC_SEGMENTS = 24
"""Polygon segments approximating the half-cylinder's semicircle."""

# Nominal dimensions (DESIGN.md), metres.
_UNIT = 0.05
_HALF_UNIT = 0.025
_LONG = 0.10
_CYL_DIAMETER = 0.045
_PRISM_LENGTH = 0.06
_BLOCK_SIDE = 0.075
_ARM = 0.025
_TUNNEL_WIDTH = 0.05
_TUNNEL_HEIGHT = 0.025

DEFAULT_COLORS: dict[str, tuple[float, float, float]] = {
    "cube": (0.86, 0.20, 0.18),
    "cuboid": (0.20, 0.40, 0.86),
    "plank": (0.85, 0.66, 0.36),
    "pillar": (0.18, 0.68, 0.30),
    "cylinder": (0.95, 0.85, 0.18),
    "half_cylinder": (0.96, 0.50, 0.10),
    "triangular_prism": (0.58, 0.30, 0.80),
    "arch": (0.18, 0.76, 0.80),
    "l_block": (0.92, 0.45, 0.70),
    "t_block": (0.55, 0.34, 0.18),
}
"""Default RGB (0..1) of each shape, all distinct."""


@dataclass(frozen=True)
class ShapeSpec:
    """Size and mass of one shape at yaw 0."""

    name: str
    """One of SHAPE_NAMES."""
    footprint: tuple[float, float]
    """Extent along x and y seen from above at yaw 0, metres."""
    height: float
    """Extent along z, metres."""
    mass: float
    """Mass, kg (DENSITY_KG_M3 times the true volume)."""


@dataclass(frozen=True)
class ObjectSpec:
    """One object to place in the workspace."""

    shape: str
    """One of SHAPE_NAMES."""
    position: tuple[float, float, float]
    """Workspace frame, metres: footprint centre x, y; z = lowest point's height above the belt."""
    yaw: float = 0.0
    """Rotation about z, degrees."""
    color: tuple[float, float, float] | None = None
    """RGB in 0..1; None takes the shape's default colour."""


@dataclass(frozen=True)
class _Box:
    half_extents: tuple[float, float, float]
    center: tuple[float, float, float]


@dataclass(frozen=True)
class _Cylinder:
    radius: float
    height: float
    center: tuple[float, float, float]


@dataclass(frozen=True)
class _Prism:
    """A convex polygon in the (y, z) plane extruded along x over [-length/2, length/2]."""

    section: tuple[tuple[float, float], ...]
    length: float


_Part = _Box | _Cylinder | _Prism


def _box(size: tuple[float, float, float], min_corner: tuple[float, float, float]) -> _Box:
    half = tuple(s / 2.0 for s in size)
    center = tuple(m + h for m, h in zip(min_corner, half, strict=True))
    return _Box(half, center)  # type: ignore[arg-type]


def _semicircle(radius: float, segments: int) -> tuple[tuple[float, float], ...]:
    return tuple(
        (radius * math.cos(math.pi * k / segments), radius * math.sin(math.pi * k / segments))
        for k in range(segments + 1)
    )


def _geometry(name: str) -> list[_Part]:
    """The parts of shape `name` in its base frame (footprint centre, lowest point at z = 0)."""
    u, h2, a = _UNIT, _HALF_UNIT, _ARM
    s = _BLOCK_SIDE / 2.0
    if name == "cube":
        return [_box((u, u, u), (-u / 2, -u / 2, 0.0))]
    if name == "cuboid":
        return [_box((_LONG, u, u), (-_LONG / 2, -u / 2, 0.0))]
    if name == "plank":
        return [_box((_LONG, u, h2), (-_LONG / 2, -u / 2, 0.0))]
    if name == "pillar":
        return [_box((u, u, 2 * u), (-u / 2, -u / 2, 0.0))]
    if name == "cylinder":
        return [_Cylinder(_CYL_DIAMETER / 2.0, u, (0.0, 0.0, u / 2.0))]
    if name == "half_cylinder":
        return [_Prism(_semicircle(h2, ARC_SEGMENTS), _LONG)]
    if name == "triangular_prism":
        return [_Prism(((-u / 2, 0.0), (u / 2, 0.0), (0.0, u)), _PRISM_LENGTH)]
    if name == "arch":
        leg = (_LONG - _TUNNEL_WIDTH) / 2.0
        return [
            _box((leg, u, _TUNNEL_HEIGHT), (-_LONG / 2, -u / 2, 0.0)),
            _box((leg, u, _TUNNEL_HEIGHT), (_LONG / 2 - leg, -u / 2, 0.0)),
            _box((_LONG, u, u - _TUNNEL_HEIGHT), (-_LONG / 2, -u / 2, _TUNNEL_HEIGHT)),
        ]
    if name == "l_block":
        # Arm along x at low y, arm along y at low x: the corner is at (-x, -y).
        return [
            _box((2 * s, a, u), (-s, -s, 0.0)),
            _box((a, 2 * s - a, u), (-s, -s + a, 0.0)),
        ]
    if name == "t_block":
        # Bar along x at high y, stem toward -y.
        return [
            _box((2 * s, a, u), (-s, s - a, 0.0)),
            _box((a, 2 * s - a, u), (-a / 2, -s, 0.0)),
        ]
    raise ValueError(f"unknown shape {name!r}; expected one of {', '.join(SHAPE_NAMES)}")


def _polygon_area_centroid(poly: np.ndarray) -> tuple[float, np.ndarray]:
    y, z = poly[:, 0], poly[:, 1]
    y1, z1 = np.roll(y, -1), np.roll(z, -1)
    cross = y * z1 - y1 * z
    area = cross.sum() / 2.0
    centroid = np.array([((y + y1) * cross).sum(), ((z + z1) * cross).sum()]) / (6.0 * area)
    return float(area), centroid


def _inset_polygon(poly: np.ndarray, distance: float) -> np.ndarray:
    """Counter-clockwise convex polygon (N, 2) shrunk by moving every edge inward by `distance`."""
    edges = np.roll(poly, -1, axis=0) - poly
    normals = np.stack([edges[:, 1], -edges[:, 0]], axis=1)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    offsets = np.einsum("ij,ij->i", normals, poly) - distance
    out = []
    for i in range(len(poly)):
        # Vertex i joins edge i-1 and edge i; intersect their inset lines.
        n = np.stack([normals[i - 1], normals[i]])
        d = np.array([offsets[i - 1], offsets[i]])
        out.append(np.linalg.solve(n, d))
    return np.array(out)


def _part_volume_centroid(part: _Part) -> tuple[float, np.ndarray]:
    if isinstance(part, _Box):
        return 8.0 * float(np.prod(part.half_extents)), np.array(part.center)
    if isinstance(part, _Cylinder):
        return math.pi * part.radius**2 * part.height, np.array(part.center)
    area, (cy, cz) = _polygon_area_centroid(np.array(part.section))
    return area * part.length, np.array([0.0, cy, cz])


def _extent(parts: list[_Part]) -> tuple[np.ndarray, np.ndarray]:
    lows, highs = [], []
    for part in parts:
        if isinstance(part, _Box):
            c, h = np.array(part.center), np.array(part.half_extents)
            lows.append(c - h)
            highs.append(c + h)
        elif isinstance(part, _Cylinder):
            c = np.array(part.center)
            h = np.array([part.radius, part.radius, part.height / 2.0])
            lows.append(c - h)
            highs.append(c + h)
        else:
            sec = np.array(part.section)
            half = part.length / 2.0
            lows.append(np.array([-half, sec[:, 0].min(), sec[:, 1].min()]))
            highs.append(np.array([half, sec[:, 0].max(), sec[:, 1].max()]))
    return np.min(lows, axis=0), np.max(highs, axis=0)


def _center_of_mass(parts: list[_Part]) -> tuple[float, np.ndarray]:
    volumes, centroids = zip(*(_part_volume_centroid(part) for part in parts), strict=True)
    total = float(sum(volumes))
    com = sum(v * c for v, c in zip(volumes, centroids, strict=True)) / total
    return total, np.asarray(com)


def _make_spec(name: str) -> ShapeSpec:
    parts = _geometry(name)
    low, high = _extent(parts)
    volume, _ = _center_of_mass(parts)
    size = high - low
    return ShapeSpec(
        name=name,
        footprint=(float(size[0]), float(size[1])),
        height=float(size[2]),
        mass=DENSITY_KG_M3 * volume,
    )


SHAPES: dict[str, ShapeSpec] = {name: _make_spec(name) for name in SHAPE_NAMES}
"""Size and mass of every shape, by name."""


def _prism_mesh(part: _Prism, inset: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Flat-shaded mesh of an extruded polygon: vertices (V, 3), indices (3 T,), normals (V, 3)."""
    section = np.array(part.section)
    if inset > 0.0:
        section = _inset_polygon(section, inset)
    half = part.length / 2.0 - inset
    vertices: list[tuple[float, float, float]] = []
    normals: list[tuple[float, float, float]] = []
    indices: list[int] = []

    def face(points: list[tuple[float, float, float]], normal: tuple[float, float, float]) -> None:
        base = len(vertices)
        vertices.extend(points)
        normals.extend([normal] * len(points))
        for k in range(1, len(points) - 1):
            indices.extend([base, base + k, base + k + 1])

    n = len(section)
    face([(half, y, z) for y, z in section], (1.0, 0.0, 0.0))
    face([(-half, y, z) for y, z in section[::-1]], (-1.0, 0.0, 0.0))
    for i in range(n):
        (y0, z0), (y1, z1) = section[i], section[(i + 1) % n]
        edge = np.array([y1 - y0, z1 - z0])
        ny, nz = edge[1], -edge[0]
        norm = math.hypot(ny, nz)
        face(
            [(-half, y0, z0), (-half, y1, z1), (half, y1, z1), (half, y0, z0)],
            (0.0, ny / norm, nz / norm),
        )
    return np.array(vertices), np.array(indices, dtype=np.int64), np.array(normals)


def _collision_and_visual(
    client: int, parts: list[_Part], com: np.ndarray, rgba: list[float]
) -> tuple[int, int]:
    """Collision and visual shape ids of the parts, expressed relative to the centre of mass."""
    if len(parts) == 1 and isinstance(parts[0], _Prism):
        part = parts[0]
        hull, _, _ = _prism_mesh(part, HULL_MARGIN)
        verts, idx, normals = _prism_mesh(part, 0.0)
        col = p.createCollisionShape(
            p.GEOM_MESH, vertices=(hull - com).tolist(), physicsClientId=client
        )
        vis = p.createVisualShape(
            p.GEOM_MESH,
            vertices=(verts - com).tolist(),
            indices=idx.tolist(),
            normals=normals.tolist(),
            rgbaColor=rgba,
            physicsClientId=client,
        )
        return col, vis
    if len(parts) == 1 and isinstance(parts[0], _Cylinder):
        part = parts[0]
        offset = (np.array(part.center) - com).tolist()
        col = p.createCollisionShape(
            p.GEOM_CYLINDER,
            radius=part.radius,
            height=part.height,
            collisionFramePosition=offset,
            physicsClientId=client,
        )
        vis = p.createVisualShape(
            p.GEOM_CYLINDER,
            radius=part.radius,
            length=part.height,
            visualFramePosition=offset,
            rgbaColor=rgba,
            physicsClientId=client,
        )
        return col, vis
    boxes = [part for part in parts if isinstance(part, _Box)]
    if len(boxes) != len(parts):
        raise ValueError("compound shapes are built from boxes only")
    halves = [list(b.half_extents) for b in boxes]
    offsets = [(np.array(b.center) - com).tolist() for b in boxes]
    if len(boxes) == 1:
        col = p.createCollisionShape(
            p.GEOM_BOX,
            halfExtents=halves[0],
            collisionFramePosition=offsets[0],
            physicsClientId=client,
        )
        vis = p.createVisualShape(
            p.GEOM_BOX,
            halfExtents=halves[0],
            visualFramePosition=offsets[0],
            rgbaColor=rgba,
            physicsClientId=client,
        )
        return col, vis
    col = p.createCollisionShapeArray(
        shapeTypes=[p.GEOM_BOX] * len(boxes),
        halfExtents=halves,
        collisionFramePositions=offsets,
        physicsClientId=client,
    )
    vis = p.createVisualShapeArray(
        shapeTypes=[p.GEOM_BOX] * len(boxes),
        halfExtents=halves,
        visualFramePositions=offsets,
        rgbaColors=[rgba] * len(boxes),
        physicsClientId=client,
    )
    return col, vis


def create_shape(
    client: int,
    name: str,
    base_center_world: tuple[float, float, float],
    yaw_deg: float,
    color: tuple[float, float, float],
) -> int:
    """Create one dynamic object.

    Args:
        client: PyBullet client id.
        name: one of SHAPE_NAMES.
        base_center_world: world point (m) where the footprint centre at the object's
            lowest point goes.
        yaw_deg: rotation about world z, degrees.
        color: RGB in 0..1.

    Returns:
        The body id.

    Raises:
        ValueError: unknown shape name.
    """
    if name not in SHAPES:
        raise ValueError(f"unknown shape {name!r}; expected one of {', '.join(SHAPE_NAMES)}")
    parts = _geometry(name)
    _, com = _center_of_mass(parts)
    rgba = [float(c) for c in color] + [1.0]
    col, vis = _collision_and_visual(client, parts, com, rgba)
    yaw = math.radians(yaw_deg)
    cos, sin = math.cos(yaw), math.sin(yaw)
    com_world = (
        base_center_world[0] + cos * com[0] - sin * com[1],
        base_center_world[1] + sin * com[0] + cos * com[1],
        base_center_world[2] + com[2],
    )
    body = p.createMultiBody(
        baseMass=SHAPES[name].mass,
        baseCollisionShapeIndex=col,
        baseVisualShapeIndex=vis,
        basePosition=com_world,
        baseOrientation=p.getQuaternionFromEuler((0.0, 0.0, yaw)),
        physicsClientId=client,
    )
    p.changeDynamics(
        body,
        -1,
        lateralFriction=LATERAL_FRICTION,
        spinningFriction=SPINNING_FRICTION,
        rollingFriction=ROLLING_FRICTION,
        restitution=RESTITUTION,
        physicsClientId=client,
    )
    return body


def object_color(spec: ObjectSpec) -> tuple[float, float, float]:
    """The spec's colour, or its shape's default colour when it has none."""
    return spec.color if spec.color is not None else DEFAULT_COLORS[spec.shape]


def spawn_objects(client: int, specs: list[ObjectSpec], ws: WorkspaceConfig) -> list[int]:
    """Create the objects of `specs` (workspace-frame poses) in the world.

    Returns:
        Body ids, in the order of `specs`.
    """
    ox, oy, oz = ws.origin_world
    bodies = []
    for spec in specs:
        x, y, z = spec.position
        bodies.append(
            create_shape(client, spec.shape, (ox + x, oy + y, oz + z), spec.yaw, object_color(spec))
        )
    return bodies


def footprint_corners(shape: str, x: float, y: float, yaw_deg: float) -> np.ndarray:
    """Corners (4, 2), metres, of the shape's yaw-0 footprint rotated by yaw, centred at (x, y)."""
    fx, fy = SHAPES[shape].footprint
    local = np.array([[-fx, -fy], [fx, -fy], [fx, fy], [-fx, fy]]) / 2.0
    yaw = math.radians(yaw_deg)
    rot = np.array([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]])
    return local @ rot.T + np.array([x, y])
