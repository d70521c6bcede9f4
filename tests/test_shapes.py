"""The 10 object shapes: sizes, orientation conventions, masses, resting on a plane."""

from __future__ import annotations

import math

import numpy as np
import pybullet as p
import pytest

from gsctl.core.config import WorkspaceConfig
from gsctl.sim.shapes import (
    DEFAULT_COLORS,
    HULL_MARGIN,
    SHAPE_NAMES,
    SHAPES,
    ObjectSpec,
    create_shape,
    footprint_corners,
    spawn_objects,
)

# The documented sizes (docs/method.md), typed out independently of the module:
# (x, y, z) at yaw 0, metres.
EXPECTED_SIZE = {
    "cube": (0.05, 0.05, 0.05),
    "cuboid": (0.10, 0.05, 0.05),
    "plank": (0.10, 0.05, 0.025),
    "pillar": (0.05, 0.05, 0.10),
    "cylinder": (0.045, 0.045, 0.05),
    "half_cylinder": (0.10, 0.05, 0.025),
    "triangular_prism": (0.06, 0.05, 0.05),
    "arch": (0.10, 0.05, 0.05),
    "l_block": (0.075, 0.075, 0.05),
    "t_block": (0.075, 0.075, 0.05),
}
EXPECTED_VOLUME = {
    "cube": 0.05**3,
    "cuboid": 0.10 * 0.05 * 0.05,
    "plank": 0.10 * 0.05 * 0.025,
    "pillar": 0.05 * 0.05 * 0.10,
    "cylinder": math.pi * 0.0225**2 * 0.05,
    "half_cylinder": 0.5 * math.pi * 0.025**2 * 0.10,
    "triangular_prism": 0.5 * 0.05 * 0.05 * 0.06,
    "arch": 0.10 * 0.05 * 0.05 - 0.05 * 0.05 * 0.025,
    "l_block": (0.075 * 0.025 + 0.05 * 0.025) * 0.05,
    "t_block": (0.075 * 0.025 + 0.05 * 0.025) * 0.05,
}
# Bullet pads a convex hull's AABB by its collision margin (the surface itself is exact).
AABB_TOL = HULL_MARGIN + 1e-6
BASE = (0.3, -0.2, 0.1)


@pytest.fixture(scope="module")
def client():
    cid = p.connect(p.DIRECT)
    yield cid
    p.disconnect(physicsClientId=cid)


@pytest.fixture
def world(client):
    p.resetSimulation(physicsClientId=client)
    return client


def ray_height(client: int, x: float, y: float) -> float | None:
    """Height of the first surface below (x, y) from z = 1, or None when nothing is hit."""
    hit = p.rayTest((x, y, 1.0), (x, y, -1.0), physicsClientId=client)[0]
    return None if hit[0] < 0 else hit[3][2]


def aabb_size_center(client: int, body: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    low, high = (np.array(v) for v in p.getAABB(body, physicsClientId=client))
    return high - low, (high + low) / 2.0, low


def assert_aabb(client: int, body: int, base, extent) -> None:
    """Every face of the body's AABB within AABB_TOL of the box of `extent` (x, y, z) at `base`."""
    low, high = (np.array(v) for v in p.getAABB(body, physicsClientId=client))
    ex, ey, h = extent
    np.testing.assert_allclose(low, np.add(base, (-ex / 2, -ey / 2, 0.0)), atol=AABB_TOL)
    np.testing.assert_allclose(high, np.add(base, (ex / 2, ey / 2, h)), atol=AABB_TOL)


def test_names_in_design_order():
    assert tuple(EXPECTED_SIZE) == SHAPE_NAMES
    assert set(SHAPES) == set(SHAPE_NAMES)


@pytest.mark.parametrize("name", SHAPE_NAMES)
def test_spec_sizes_match_design(name):
    spec = SHAPES[name]
    fx, fy, h = EXPECTED_SIZE[name]
    assert spec.footprint == pytest.approx((fx, fy), abs=1e-9)
    assert spec.height == pytest.approx(h, abs=1e-9)
    # Longest footprint side along x at yaw 0.
    assert spec.footprint[0] >= spec.footprint[1]


@pytest.mark.parametrize("name", SHAPE_NAMES)
def test_mass_is_wood_like(name):
    density = SHAPES[name].mass / EXPECTED_VOLUME[name]
    assert 600.0 <= density <= 700.0


@pytest.mark.slow
@pytest.mark.parametrize("name", SHAPE_NAMES)
def test_aabb_at_yaw0_matches_footprint_and_height(world, name):
    body = create_shape(world, name, BASE, 0.0, DEFAULT_COLORS[name])
    assert_aabb(world, body, BASE, EXPECTED_SIZE[name])


@pytest.mark.slow
@pytest.mark.parametrize("name", SHAPE_NAMES)
def test_yaw90_swaps_extents(world, name):
    body = create_shape(world, name, BASE, 90.0, DEFAULT_COLORS[name])
    fx, fy, h = EXPECTED_SIZE[name]
    assert_aabb(world, body, BASE, (fy, fx, h))


@pytest.mark.slow
@pytest.mark.parametrize("name", ["half_cylinder", "triangular_prism"])
def test_convex_hull_surface_is_nominal(world, name):
    """The margin-padded hull surface (what collides and what rays see) has the nominal size."""
    create_shape(world, name, (0.0, 0.0, 0.0), 0.0, DEFAULT_COLORS[name])
    fx, fy, h = EXPECTED_SIZE[name]
    # The hull's axis runs along x: the same top height anywhere along it.
    for x in (-0.4 * fx, 0.0, 0.4 * fx):
        assert ray_height(world, x, 0.0) == pytest.approx(h, abs=1.5e-3)
    # Horizontal rays find the side faces where the nominal cross-section has them.
    z = 0.3 * h
    half_width = math.sqrt(0.025**2 - z**2) if name == "half_cylinder" else (h - z) * fy / (2 * h)
    hit = p.rayTest((0.0, -1.0, z), (0.0, 1.0, z), physicsClientId=world)[0]
    assert hit[3][1] == pytest.approx(-half_width, abs=5e-4)
    hit = p.rayTest((1.0, 0.0, z), (-1.0, 0.0, z), physicsClientId=world)[0]
    assert hit[3][0] == pytest.approx(fx / 2.0, abs=5e-4)


@pytest.mark.slow
def test_half_cylinder_profile(world):
    create_shape(world, "half_cylinder", (0.0, 0.0, 0.0), 0.0, DEFAULT_COLORS["half_cylinder"])
    # Flat face down, curved top: the height falls off across y like a circle of r 2.5 cm.
    assert ray_height(world, 0.03, 0.02) == pytest.approx(math.sqrt(0.025**2 - 0.02**2), abs=1e-3)


@pytest.mark.slow
def test_triangular_prism_profile(world):
    create_shape(
        world, "triangular_prism", (0.0, 0.0, 0.0), 0.0, DEFAULT_COLORS["triangular_prism"]
    )
    # Triangle across y (base 5 cm, apex 5 cm up), extruded along x.
    assert ray_height(world, 0.02, 0.015) == pytest.approx(0.05 - 2 * 0.015, abs=1e-3)
    assert ray_height(world, 0.0, 0.024) < 0.005


@pytest.mark.slow
def test_l_block_corner_at_minus_x_minus_y(world):
    create_shape(world, "l_block", (0.0, 0.0, 0.0), 0.0, DEFAULT_COLORS["l_block"])
    assert ray_height(world, -0.03, -0.03) == pytest.approx(0.05, abs=1e-6)  # the corner
    assert ray_height(world, 0.03, -0.03) == pytest.approx(0.05, abs=1e-6)  # arm along x
    assert ray_height(world, -0.03, 0.03) == pytest.approx(0.05, abs=1e-6)  # arm along y
    assert ray_height(world, 0.02, 0.02) is None  # the open quadrant at (+x, +y)


@pytest.mark.slow
def test_t_block_stem_toward_minus_y(world):
    create_shape(world, "t_block", (0.0, 0.0, 0.0), 0.0, DEFAULT_COLORS["t_block"])
    assert ray_height(world, 0.0, -0.03) == pytest.approx(0.05, abs=1e-6)  # stem
    assert ray_height(world, -0.03, 0.025) == pytest.approx(0.05, abs=1e-6)  # bar at +y
    assert ray_height(world, 0.03, 0.025) == pytest.approx(0.05, abs=1e-6)
    assert ray_height(world, -0.03, -0.03) is None  # notches beside the stem
    assert ray_height(world, 0.03, -0.03) is None


@pytest.mark.slow
def test_arch_tunnel_runs_along_y(world):
    create_shape(world, "arch", (0.0, 0.0, 0.0), 0.0, DEFAULT_COLORS["arch"])
    z = 0.01
    along_y = p.rayTest((0.0, -1.0, z), (0.0, 1.0, z), physicsClientId=world)[0]
    along_x = p.rayTest((-1.0, 0.0, z), (1.0, 0.0, z), physicsClientId=world)[0]
    assert along_y[0] < 0  # through the tunnel
    assert along_x[0] >= 0  # into a leg
    assert along_x[3][0] == pytest.approx(-0.05, abs=1e-6)
    assert ray_height(world, 0.0, 0.0) == pytest.approx(0.05, abs=1e-6)
    # Legs at the x ends stand on the ground; the tunnel is 2.5 cm high.
    up = p.rayTest((0.0, 0.0, 0.001), (0.0, 0.0, 1.0), physicsClientId=world)[0]
    assert up[3][2] == pytest.approx(0.025, abs=1e-6)
    leg = p.rayTest((0.04, 0.0, 1.0), (0.04, 0.0, -1.0), physicsClientId=world)[0]
    tunnel_floor = p.rayTest((0.0, 0.0, 0.02), (0.0, 0.0, -1.0), physicsClientId=world)[0]
    assert leg[0] >= 0 and tunnel_floor[0] < 0


@pytest.mark.slow
def test_dynamics_friction_and_mass(world):
    for name in SHAPE_NAMES:
        body = create_shape(world, name, (0.0, 0.0, 0.0), 0.0, DEFAULT_COLORS[name])
        info = p.getDynamicsInfo(body, -1, physicsClientId=world)
        assert info[0] == pytest.approx(SHAPES[name].mass)
        assert 0.6 <= info[1] <= 0.8  # lateral friction
        assert info[6] < 0.01 and info[7] < 0.01  # rolling, spinning friction
        p.removeBody(body, physicsClientId=world)


def test_default_colors_distinct():
    colors = [DEFAULT_COLORS[name] for name in SHAPE_NAMES]
    assert len(set(colors)) == len(colors)
    for i, a in enumerate(colors):
        for b in colors[i + 1 :]:
            assert np.abs(np.subtract(a, b)).max() > 0.1


@pytest.mark.slow
def test_unknown_shape_raises(world):
    with pytest.raises(ValueError, match="unknown shape 'sphere'.*cube"):
        create_shape(world, "sphere", (0.0, 0.0, 0.0), 0.0, (1.0, 0.0, 0.0))


@pytest.mark.slow
def test_all_shapes_rest_on_a_plane(world):
    p.setGravity(0.0, 0.0, -9.81, physicsClientId=world)
    plane = p.createCollisionShape(p.GEOM_BOX, halfExtents=(2.0, 2.0, 0.05), physicsClientId=world)
    p.createMultiBody(0.0, plane, -1, basePosition=(0.0, 0.0, -0.05), physicsClientId=world)
    bodies = {}
    for i, name in enumerate(SHAPE_NAMES):
        # Dropped from 1 cm with a yaw: must land flat, upright, where it was put.
        bodies[name] = create_shape(world, name, (0.2 * i, 0.0, 0.01), 30.0, DEFAULT_COLORS[name])
    for _ in range(480):
        p.stepSimulation(physicsClientId=world)
    for i, name in enumerate(SHAPE_NAMES):
        body = bodies[name]
        linear, angular = p.getBaseVelocity(body, physicsClientId=world)
        assert np.linalg.norm(linear) < 0.01, name
        assert np.linalg.norm(angular) < 0.1, name
        _, orn = p.getBasePositionAndOrientation(body, physicsClientId=world)
        roll, pitch, yaw = p.getEulerFromQuaternion(orn)
        assert abs(roll) < 0.02 and abs(pitch) < 0.02, name
        assert math.degrees(yaw) == pytest.approx(30.0, abs=1.0), name
        size, center, low = aabb_size_center(world, body)
        assert low[2] == pytest.approx(0.0, abs=2 * AABB_TOL), name
        np.testing.assert_allclose(center[:2], (0.2 * i, 0.0), atol=2e-3, err_msg=name)


@pytest.mark.slow
def test_spawn_objects_uses_workspace_frame(world):
    ws = WorkspaceConfig()
    specs = [
        ObjectSpec("cube", (0.1, -0.05, 0.02)),
        ObjectSpec("pillar", (-0.1, 0.1, 0.0), yaw=90.0, color=(0.1, 0.2, 0.3)),
    ]
    bodies = spawn_objects(world, specs, ws)
    assert len(bodies) == 2
    ox, oy, oz = ws.origin_world
    size, center, low = aabb_size_center(world, bodies[0])
    np.testing.assert_allclose(center[:2], (ox + 0.1, oy - 0.05), atol=1e-6)
    assert low[2] == pytest.approx(oz + 0.02, abs=1e-6)
    visual = p.getVisualShapeData(bodies[1], physicsClientId=world)[0]
    np.testing.assert_allclose(visual[7][:3], (0.1, 0.2, 0.3), atol=1e-6)
    visual = p.getVisualShapeData(bodies[0], physicsClientId=world)[0]
    np.testing.assert_allclose(visual[7][:3], DEFAULT_COLORS["cube"], atol=1e-6)


def test_footprint_corners_rotate():
    corners = footprint_corners("cuboid", 0.1, 0.2, 90.0)
    np.testing.assert_allclose(corners.min(axis=0), (0.075, 0.15), atol=1e-9)
    np.testing.assert_allclose(corners.max(axis=0), (0.125, 0.25), atol=1e-9)
