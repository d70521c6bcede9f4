"""The 10 object shapes of docs/method.md: names, sizes, masses, parts and footprints.

Every shape is described in its own *base frame*: origin at the centre of its
footprint (its bounding box seen from above) on its lowest point, z up, yaw 0.
At yaw 0 the longest footprint side runs along x; the half-cylinder's and the
prism's axes run along x; the arch stands on legs at its two x ends with its
tunnel along y; the l_block's corner is at (-x, -y); the t_block's stem points
toward -y. A shape is a list of parts (boxes, a cylinder, or an extruded convex
polygon); masses come from a wood-like density and the shape's true volume.

An object may instead be a mesh (`shape = MESH`, gsctl.scenes.mesh_geometry), and any
object may be tilted: its orientation is `roll` about x, then `pitch` about y, then
`yaw` about z (fixed axes, degrees; R = Rz(yaw) Ry(pitch) Rx(roll)). A tilted object's
base frame is that of its bounding box after roll and pitch: origin at the centre of
that box seen from above, on its lowest point (`object_extent`, `base_offset`). Without
roll and pitch, a built-in shape's base frame is the one above.

Pure numpy: scene layouts and scenario files (gsctl.scenes.scenarios) use these without
PyBullet; gsctl.sim.shapes builds the bodies.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gsctl.scenes.mesh_geometry import load_mesh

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
"""The 10 shape names of the contract, in docs/method.md order."""

MESH = "mesh"
"""Shape name of an object read from a mesh file (`ObjectSpec.mesh`)."""

DENSITY_KG_M3 = 650.0
"""Wood-like material density of every object, kg/m^3."""
ARC_SEGMENTS = 24
"""Polygon segments approximating the half-cylinder's semicircle."""

# Nominal dimensions (docs/method.md), metres.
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
DEFAULT_MESH_COLOR = (0.72, 0.70, 0.66)
"""Default RGB (0..1) of a mesh object."""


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
    """One of SHAPE_NAMES, or MESH."""
    position: tuple[float, float, float]
    """Workspace frame, metres: footprint centre x, y; z = lowest point's height above the belt."""
    yaw: float = 0.0
    """Rotation about z, degrees (applied last)."""
    color: tuple[float, float, float] | None = None
    """RGB in 0..1; None takes the shape's default colour."""
    roll: float = 0.0
    """Rotation about x, degrees (applied first)."""
    pitch: float = 0.0
    """Rotation about y, degrees (applied after roll)."""
    mesh: str = ""
    """The OBJ file of a MESH object (metres); empty for the built-in shapes."""

    @property
    def tilted(self) -> bool:
        """Whether the object is rotated about a horizontal axis."""
        return self.roll != 0.0 or self.pitch != 0.0

    @property
    def label(self) -> str:
        """How messages name the object's kind: the shape, or `mesh <file name>`."""
        return f"{MESH} {Path(self.mesh).name}" if self.shape == MESH else self.shape


@dataclass(frozen=True)
class BoxPart:
    """An axis-aligned box in a shape's base frame, metres."""

    half_extents: tuple[float, float, float]
    center: tuple[float, float, float]


@dataclass(frozen=True)
class CylinderPart:
    """A vertical cylinder in a shape's base frame, metres."""

    radius: float
    height: float
    center: tuple[float, float, float]


@dataclass(frozen=True)
class PrismPart:
    """A convex polygon in the (y, z) plane extruded along x over [-length/2, length/2]."""

    section: tuple[tuple[float, float], ...]
    length: float


Part = BoxPart | CylinderPart | PrismPart
"""One convex piece of a shape."""


def _box(size: tuple[float, float, float], min_corner: tuple[float, float, float]) -> BoxPart:
    half = tuple(s / 2.0 for s in size)
    center = tuple(m + h for m, h in zip(min_corner, half, strict=True))
    return BoxPart(half, center)  # type: ignore[arg-type]


def _semicircle(radius: float, segments: int) -> tuple[tuple[float, float], ...]:
    return tuple(
        (radius * math.cos(math.pi * k / segments), radius * math.sin(math.pi * k / segments))
        for k in range(segments + 1)
    )


def shape_parts(name: str) -> list[Part]:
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
        return [CylinderPart(_CYL_DIAMETER / 2.0, u, (0.0, 0.0, u / 2.0))]
    if name == "half_cylinder":
        return [PrismPart(_semicircle(h2, ARC_SEGMENTS), _LONG)]
    if name == "triangular_prism":
        return [PrismPart(((-u / 2, 0.0), (u / 2, 0.0), (0.0, u)), _PRISM_LENGTH)]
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


def _part_volume_centroid(part: Part) -> tuple[float, np.ndarray]:
    if isinstance(part, BoxPart):
        return 8.0 * float(np.prod(part.half_extents)), np.array(part.center)
    if isinstance(part, CylinderPart):
        return math.pi * part.radius**2 * part.height, np.array(part.center)
    area, (cy, cz) = _polygon_area_centroid(np.array(part.section))
    return area * part.length, np.array([0.0, cy, cz])


def _extent(parts: list[Part]) -> tuple[np.ndarray, np.ndarray]:
    lows, highs = [], []
    for part in parts:
        if isinstance(part, BoxPart):
            c, h = np.array(part.center), np.array(part.half_extents)
            lows.append(c - h)
            highs.append(c + h)
        elif isinstance(part, CylinderPart):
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


def center_of_mass(parts: list[Part]) -> tuple[float, np.ndarray]:
    """Total volume (m^3) and volume centroid (3,) of the parts in the base frame, metres."""
    volumes, centroids = zip(*(_part_volume_centroid(part) for part in parts), strict=True)
    total = float(sum(volumes))
    com = sum(v * c for v, c in zip(volumes, centroids, strict=True)) / total
    return total, np.asarray(com)


def _make_spec(name: str) -> ShapeSpec:
    parts = shape_parts(name)
    low, high = _extent(parts)
    volume, _ = center_of_mass(parts)
    size = high - low
    return ShapeSpec(
        name=name,
        footprint=(float(size[0]), float(size[1])),
        height=float(size[2]),
        mass=DENSITY_KG_M3 * volume,
    )


SHAPES: dict[str, ShapeSpec] = {name: _make_spec(name) for name in SHAPE_NAMES}
"""Size and mass of every shape, by name."""


def object_color(spec: ObjectSpec) -> tuple[float, float, float]:
    """The spec's colour, or its shape's default colour when it has none."""
    if spec.color is not None:
        return spec.color
    return DEFAULT_MESH_COLOR if spec.shape == MESH else DEFAULT_COLORS[spec.shape]


def rotation_matrix(roll_deg: float, pitch_deg: float, yaw_deg: float) -> np.ndarray:
    """(3, 3) rotation Rz(yaw) Ry(pitch) Rx(roll), angles in degrees (PyBullet's Euler order)."""
    (cr, sr), (cp, sp), (cy, sy) = (
        (math.cos(math.radians(a)), math.sin(math.radians(a)))
        for a in (roll_deg, pitch_deg, yaw_deg)
    )
    rx = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    rz = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    return rz @ ry @ rx


def _rotated_part_extent(part: Part, rot: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    if isinstance(part, CylinderPart):
        # Exact: the rim circle's extent along axis i is r * sqrt(1 - a_i^2) for axis a.
        axis = rot[:, 2]
        half = part.height / 2.0 * np.abs(axis) + part.radius * np.sqrt(np.clip(1 - axis**2, 0, 1))
        centre = rot @ np.asarray(part.center)
        return centre - half, centre + half
    if isinstance(part, BoxPart):
        c, h = np.asarray(part.center), np.asarray(part.half_extents)
        signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
        points = c + signs * h
    else:
        half = part.length / 2.0
        points = np.array([(x, y, z) for y, z in part.section for x in (-half, half)])
    rotated = points @ rot.T
    return rotated.min(axis=0), rotated.max(axis=0)


def object_extent(spec: ObjectSpec) -> tuple[np.ndarray, np.ndarray]:
    """Bounding box (low (3,), high (3,)), metres, of the object after its roll and pitch.

    In the object's own frame (a shape's base frame, or the mesh file's frame) rotated by
    Ry(pitch) Rx(roll); yaw is left out, so the box's x and y sides are the footprint's at
    yaw 0.

    Raises:
        MeshError: the mesh file of a MESH object cannot be used.
    """
    tilt = rotation_matrix(spec.roll, spec.pitch, 0.0)
    if spec.shape == MESH:
        points = load_mesh(spec.mesh).vertices @ tilt.T
        return points.min(axis=0), points.max(axis=0)
    boxes = [_rotated_part_extent(part, tilt) for part in shape_parts(spec.shape)]
    return np.min([b[0] for b in boxes], axis=0), np.max([b[1] for b in boxes], axis=0)


def base_offset(spec: ObjectSpec) -> np.ndarray:
    """(3,) the object's base point (footprint centre on its lowest point) in its own frame
    rotated by roll and pitch, metres; zero for an untilted built-in shape."""
    if spec.shape != MESH and not spec.tilted:
        return np.zeros(3)
    low, high = object_extent(spec)
    return np.array([(low[0] + high[0]) / 2.0, (low[1] + high[1]) / 2.0, low[2]])


def object_size(spec: ObjectSpec) -> tuple[float, float, float]:
    """Footprint x, y at yaw 0 and height, metres, of the object as oriented by `spec`."""
    if spec.shape != MESH and not spec.tilted:
        info = SHAPES[spec.shape]
        return info.footprint[0], info.footprint[1], info.height
    low, high = object_extent(spec)
    size = high - low
    return float(size[0]), float(size[1]), float(size[2])


def object_corners(spec: ObjectSpec, x: float, y: float) -> np.ndarray:
    """Corners (4, 2), metres, of the spec's footprint at yaw `spec.yaw`, centred at (x, y)."""
    if spec.shape != MESH and not spec.tilted:
        return footprint_corners(spec.shape, x, y, spec.yaw)
    fx, fy, _ = object_size(spec)
    return _corners(fx, fy, x, y, spec.yaw)


def footprint_corners(shape: str, x: float, y: float, yaw_deg: float) -> np.ndarray:
    """Corners (4, 2), metres, of the shape's yaw-0 footprint rotated by yaw, centred at (x, y)."""
    fx, fy = SHAPES[shape].footprint
    return _corners(fx, fy, x, y, yaw_deg)


def _corners(fx: float, fy: float, x: float, y: float, yaw_deg: float) -> np.ndarray:
    local = np.array([[-fx, -fy], [fx, -fy], [fx, fy], [-fx, fy]]) / 2.0
    yaw = math.radians(yaw_deg)
    rot = np.array([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]])
    return local @ rot.T + np.array([x, y])
