"""The 10 object shapes of docs/method.md, built as PyBullet bodies.

Shapes, sizes and masses are `gsctl.scenes.shape_geometry`'s (re-exported here); this
module turns them into bodies.

Collision geometry:
    - cube, cuboid, plank, pillar: one box; cylinder: one cylinder.
    - arch, l_block, t_block (concave): a compound of boxes
      (`createCollisionShapeArray`), so tunnels and notches stay open.
    - half_cylinder, triangular_prism: convex hulls of vertices generated here.
      Bullet pads a convex hull by its collision margin, so the hull vertices
      are inset by that margin and the padded surface is the nominal one.
    - mesh objects (gsctl.scenes.mesh_geometry): the convex hull of the mesh, or, for a
      concave mesh, the convex parts of its stored decomposition (`<stem>_vhacd.obj`).
      A general hull cannot be inset exactly, so these bodies get a small collision
      margin (MESH_MARGIN, 0.1 mm) instead of Bullet's 1 mm: they rest on and touch
      other bodies within 0.1 mm of their true surface.

The link frame sits at the centre of mass, so the simulated body balances correctly.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from gsctl.core.config import WorkspaceConfig
from gsctl.core.streams import STDOUT_FD, quiet_descriptor
from gsctl.scenes.mesh_geometry import MeshError, decomposition_path, load_mesh
from gsctl.scenes.shape_geometry import (
    ARC_SEGMENTS,
    DEFAULT_COLORS,
    DENSITY_KG_M3,
    MESH,
    SHAPE_NAMES,
    SHAPES,
    BoxPart,
    CylinderPart,
    ObjectSpec,
    Part,
    PrismPart,
    ShapeSpec,
    base_offset,
    center_of_mass,
    footprint_corners,
    object_color,
    rotation_matrix,
    shape_parts,
)
from gsctl.sim.bullet import p

__all__ = [
    "ARC_SEGMENTS",
    "DEFAULT_COLORS",
    "DENSITY_KG_M3",
    "HULL_MARGIN",
    "LATERAL_FRICTION",
    "MESH_MARGIN",
    "RESTITUTION",
    "ROLLING_FRICTION",
    "SHAPES",
    "SHAPE_NAMES",
    "SPINNING_FRICTION",
    "ObjectSpec",
    "ShapeSpec",
    "create_object",
    "create_shape",
    "footprint_corners",
    "object_color",
    "spawn_objects",
    "write_decomposition",
]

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
MESH_MARGIN = 0.0001
"""Collision margin of a mesh body, metres. Bullet pads a convex hull by its margin (1 mm
by default), which a general hull cannot be inset by exactly; 0.1 mm keeps a mesh's surface
within 0.1 mm of the file's. A margin of zero would be exact, but then the jaws' friction
does not hold: no mesh object could be grasped."""
VHACD_RESOLUTION = 1_000_000
"""Voxels of V-HACD's voxelisation of a mesh (`write_decomposition`)."""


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


def _prism_mesh(part: PrismPart, inset: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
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
    client: int, parts: list[Part], com: np.ndarray, rgba: list[float]
) -> tuple[int, int]:
    """Collision and visual shape ids of the parts, expressed relative to the centre of mass."""
    if len(parts) == 1 and isinstance(parts[0], PrismPart):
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
    if len(parts) == 1 and isinstance(parts[0], CylinderPart):
        part = parts[0]
        offset = (np.array(part.center) - com).tolist()
        r, h = part.radius, part.height
        collision, visual = {"radius": r, "height": h}, {"radius": r, "length": h}
        return _shape_pair(client, p.GEOM_CYLINDER, offset, rgba, collision, visual)
    boxes = [part for part in parts if isinstance(part, BoxPart)]
    if len(boxes) != len(parts):
        raise ValueError("compound shapes are built from boxes only")
    halves = [list(b.half_extents) for b in boxes]
    offsets = [(np.array(b.center) - com).tolist() for b in boxes]
    if len(boxes) == 1:
        size = {"halfExtents": halves[0]}
        return _shape_pair(client, p.GEOM_BOX, offsets[0], rgba, size, size)
    return box_array_shapes(client, halves, offsets, rgba)


def _shape_pair(
    client: int,
    geometry: int,
    offset: Sequence[float],
    rgba: Sequence[float],
    collision_size: dict[str, Any],
    visual_size: dict[str, Any],
) -> tuple[int, int]:
    """Collision and visual shape of one primitive centred at `offset` in the body frame;
    the sizes are PyBullet's keywords (a cylinder's length is `height` for collision and
    `length` for its visual)."""
    col = p.createCollisionShape(
        geometry, collisionFramePosition=offset, physicsClientId=client, **collision_size
    )
    vis = p.createVisualShape(
        geometry,
        visualFramePosition=offset,
        rgbaColor=rgba,
        physicsClientId=client,
        **visual_size,
    )
    return col, vis


def box_array_shapes(
    client: int,
    halves: Sequence[Sequence[float]],
    offsets: Sequence[Sequence[float]],
    rgba: Sequence[float],
) -> tuple[int, int]:
    """Collision and visual shapes of one body made of several boxes.

    Args:
        client: PyBullet client id.
        halves: each box's half extents, metres.
        offsets: each box's centre in the body frame, metres.
        rgba: the colour of every box.

    Returns:
        (collision shape id, visual shape id).
    """
    col = p.createCollisionShapeArray(
        shapeTypes=[p.GEOM_BOX] * len(halves),
        halfExtents=halves,
        collisionFramePositions=offsets,
        physicsClientId=client,
    )
    vis = p.createVisualShapeArray(
        shapeTypes=[p.GEOM_BOX] * len(halves),
        halfExtents=halves,
        visualFramePositions=offsets,
        rgbaColors=[rgba] * len(halves),
        physicsClientId=client,
    )
    return col, vis


def _dynamic_body(
    client: int,
    col: int,
    vis: int,
    mass: float,
    base_center_world: tuple[float, float, float],
    local: Sequence[float],
    euler: tuple[float, float, float],
) -> int:
    """A body of the given shapes with its link frame at the centre of mass, which lies
    at `local` (metres, the object's frame before its yaw) from `base_center_world`;
    `euler` is (roll, pitch, yaw) in radians. Friction and restitution are the objects'."""
    yaw = euler[2]
    cos, sin = math.cos(yaw), math.sin(yaw)
    com_world = (
        base_center_world[0] + cos * local[0] - sin * local[1],
        base_center_world[1] + sin * local[0] + cos * local[1],
        base_center_world[2] + local[2],
    )
    body = p.createMultiBody(
        baseMass=mass,
        baseCollisionShapeIndex=col,
        baseVisualShapeIndex=vis,
        basePosition=com_world,
        baseOrientation=p.getQuaternionFromEuler(euler),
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
    parts = shape_parts(name)
    _, com = center_of_mass(parts)
    rgba = [float(c) for c in color] + [1.0]
    col, vis = _collision_and_visual(client, parts, com, rgba)
    return _dynamic_body(
        client,
        col,
        vis,
        SHAPES[name].mass,
        base_center_world,
        com,
        (0.0, 0.0, math.radians(yaw_deg)),
    )


def _mesh_shapes(
    client: int, mesh_path: str, com: np.ndarray, rgba: list[float]
) -> tuple[int, int]:
    """Collision and visual shape ids of a mesh object, relative to its centre of mass."""
    decomposition = decomposition_path(mesh_path)
    # A single-object OBJ becomes the convex hull of its vertices; the decomposition's
    # OBJ, one object per convex part, becomes a compound of those hulls.
    collision_file = str(decomposition) if decomposition.is_file() else mesh_path
    offset = (-com).tolist()
    try:
        col = p.createCollisionShape(
            p.GEOM_MESH,
            fileName=collision_file,
            collisionFramePosition=offset,
            physicsClientId=client,
        )
        vis = p.createVisualShape(
            p.GEOM_MESH,
            fileName=mesh_path,
            visualFramePosition=offset,
            rgbaColor=rgba,
            physicsClientId=client,
        )
    except p.error as error:
        raise MeshError(f"{mesh_path}: PyBullet cannot load the mesh: {error}") from None
    return col, vis


def create_object(
    client: int, spec: ObjectSpec, base_center_world: tuple[float, float, float]
) -> int:
    """Create the dynamic object of `spec`, oriented by its roll, pitch and yaw.

    An untilted built-in shape is `create_shape`'s body. Otherwise the body's orientation
    is R = Rz(yaw) Ry(pitch) Rx(roll), and its base point (`base_offset`: the footprint
    centre on the lowest point, after roll and pitch) goes to `base_center_world`.

    Args:
        client: PyBullet client id.
        spec: the object (its position is not read here).
        base_center_world: world point (m) of the object's base point.

    Returns:
        The body id.

    Raises:
        MeshError: the mesh file of a MESH object cannot be used.
    """
    color = object_color(spec)
    if spec.shape != MESH and not spec.tilted:
        return create_shape(client, spec.shape, base_center_world, spec.yaw, color)
    rgba = [float(c) for c in color] + [1.0]
    if spec.shape == MESH:
        mesh = load_mesh(spec.mesh)
        com, mass = np.asarray(mesh.center_of_mass), DENSITY_KG_M3 * mesh.volume
        col, vis = _mesh_shapes(client, mesh.path, com, rgba)
    else:
        parts = shape_parts(spec.shape)
        _, com = center_of_mass(parts)
        mass = SHAPES[spec.shape].mass
        col, vis = _collision_and_visual(client, parts, com, rgba)
    tilt = rotation_matrix(spec.roll, spec.pitch, 0.0)
    # The centre of mass relative to the base point, before and after the yaw.
    local = tilt @ com - base_offset(spec)
    euler = (math.radians(spec.roll), math.radians(spec.pitch), math.radians(spec.yaw))
    body = _dynamic_body(client, col, vis, mass, base_center_world, local, euler)
    if spec.shape == MESH:
        p.changeDynamics(body, -1, collisionMargin=MESH_MARGIN, physicsClientId=client)
    return body


def spawn_objects(client: int, specs: list[ObjectSpec], ws: WorkspaceConfig) -> list[int]:
    """Create the objects of `specs` (workspace-frame poses) in the world.

    Returns:
        Body ids, in the order of `specs`.

    Raises:
        MeshError: the mesh file of a MESH object cannot be used.
    """
    ox, oy, oz = ws.origin_world
    bodies = []
    for spec in specs:
        x, y, z = spec.position
        bodies.append(create_object(client, spec, (ox + x, oy + y, oz + z)))
    return bodies


def write_decomposition(mesh_path: str | Path, out_path: str | Path, log_path: str | Path) -> int:
    """Decompose a mesh into convex parts with PyBullet's V-HACD and write them as OBJ.

    Args:
        mesh_path: the OBJ mesh.
        out_path: the OBJ file to write, one object per convex part.
        log_path: V-HACD's log file.

    Returns:
        The number of convex parts: 1 means the mesh is (nearly) convex and its hull is
        its shape.

    Raises:
        MeshError: V-HACD wrote no parts.
    """
    with quiet_descriptor(STDOUT_FD):  # V-HACD prints its progress there from C
        p.vhacd(str(mesh_path), str(out_path), str(log_path), resolution=VHACD_RESOLUTION)
    try:
        text = Path(out_path).read_text(encoding="utf-8")
    except OSError as error:
        raise MeshError(f"{mesh_path}: V-HACD wrote no decomposition: {error}") from None
    parts = sum(1 for line in text.splitlines() if line.startswith("o "))
    if parts == 0:
        raise MeshError(f"{mesh_path}: V-HACD found no convex part")
    return parts
