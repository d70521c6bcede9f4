"""Heightmap sensor: pixel placement, orientation, heights, colour alignment, fusion."""

from __future__ import annotations

import contextlib
import dataclasses
from collections.abc import Iterator

import numpy as np
import pybullet as p
import pytest

from gsctl.core.config import SimConfig, WorkspaceConfig
from gsctl.sim.camera import HeightmapSensor, tiny_orthographic_matrix
from gsctl.sim.cell import Cell
from gsctl.sim.shapes import ObjectSpec, spawn_objects

RED = (1.0, 0.0, 0.0)
CUBE = 0.05


def expected_span(center: float, half: float, ws: WorkspaceConfig) -> tuple[int, int]:
    """First and last pixel index whose centre lies within [center - half, center + half]."""
    centers = -ws.half + (np.arange(ws.pixels) + 0.5) * ws.pixel_size
    inside = np.nonzero(np.abs(centers - center) <= half)[0]
    return int(inside[0]), int(inside[-1])


def mask_span(mask: np.ndarray) -> tuple[tuple[int, int], tuple[int, int]]:
    rows, cols = np.nonzero(mask)
    return (int(rows.min()), int(rows.max())), (int(cols.min()), int(cols.max()))


@contextlib.contextmanager
def bare_world(ws: WorkspaceConfig, sim: SimConfig) -> Iterator[int]:
    """The PyBullet client of an empty work cell (the environment's world, no objects)."""
    with Cell(sim, ws) as cell:
        yield cell.client


@pytest.fixture
def sim():
    return SimConfig()


@pytest.mark.slow
@pytest.mark.parametrize("pixels", [32, 112, 224])
@pytest.mark.parametrize("perspective", [True, False])
def test_cube_lands_on_its_pixels_with_its_height(pixels, perspective, sim):
    ws = WorkspaceConfig(pixels=pixels)
    sim = dataclasses.replace(sim, perspective_camera=perspective)
    x, y = 0.0731, -0.0517
    with bare_world(ws, sim) as client:
        spawn_objects(client, [ObjectSpec("cube", (x, y, 0.0), color=RED)], ws)
        color, height = HeightmapSensor(client, ws, sim).capture()
    assert color.shape == (pixels, pixels, 3) and color.dtype == np.uint8
    assert height.shape == (pixels, pixels) and height.dtype == np.float32
    rows, cols = mask_span(height > CUBE / 2)
    want_rows = expected_span(y, CUBE / 2, ws)
    want_cols = expected_span(x, CUBE / 2, ws)
    assert abs(rows[0] - want_rows[0]) <= 1 and abs(rows[1] - want_rows[1]) <= 1
    assert abs(cols[0] - want_cols[0]) <= 1 and abs(cols[1] - want_cols[1]) <= 1
    inner = height[want_rows[0] + 1 : want_rows[1], want_cols[0] + 1 : want_cols[1]]
    np.testing.assert_allclose(inner, CUBE, atol=3e-3)
    # Nothing else in the workspace: the belt reads 0 away from the cube.
    outside = np.ones_like(height, dtype=bool)
    outside[want_rows[0] - 2 : want_rows[1] + 3, want_cols[0] - 2 : want_cols[1] + 3] = False
    assert np.all(height[outside] == 0.0)


@pytest.mark.slow
def test_col_grows_with_x_and_row_with_y(sim):
    ws = WorkspaceConfig(pixels=64)
    with bare_world(ws, sim) as client:
        (cube,) = spawn_objects(client, [ObjectSpec("cube", (0.15, 0.0, 0.0))], ws)
        sensor = HeightmapSensor(client, ws, sim)
        _, at_plus_x = sensor.capture()
        ox, oy, oz = ws.origin_world
        p.resetBasePositionAndOrientation(
            cube, (ox, oy + 0.15, oz + CUBE / 2), (0, 0, 0, 1), physicsClientId=client
        )
        _, at_plus_y = sensor.capture()
    rows, cols = np.nonzero(at_plus_x > 0.02)
    assert cols.mean() > 0.8 * ws.pixels and abs(rows.mean() - ws.pixels / 2) < 2
    rows, cols = np.nonzero(at_plus_y > 0.02)
    assert rows.mean() > 0.8 * ws.pixels and abs(cols.mean() - ws.pixels / 2) < 2


@pytest.mark.slow
def test_t_block_stem_shows_at_low_rows(sim):
    ws = WorkspaceConfig(pixels=112)
    with bare_world(ws, sim) as client:
        spawn_objects(client, [ObjectSpec("t_block", (0.0, 0.0, 0.0))], ws)
        _, height = HeightmapSensor(client, ws, sim).capture()
    filled = (height > 0.04).sum(axis=1)
    rows = np.nonzero(filled)[0]
    # The bar (7.5 cm wide) is at +y = high rows, the stem (2.5 cm) toward -y = low rows.
    assert abs(filled[rows[-1] - 2] - 0.075 / ws.pixel_size) <= 2
    assert abs(filled[rows[0] + 2] - 0.025 / ws.pixel_size) <= 2


@pytest.mark.slow
def test_colour_lands_on_the_height_pixels(sim):
    ws = WorkspaceConfig(pixels=112)
    specs = [
        ObjectSpec("cube", (-0.0613, 0.0877, 0.0), color=RED),
        ObjectSpec("cuboid", (0.1011, -0.1203, 0.0), yaw=90.0, color=RED),
    ]
    with bare_world(ws, sim) as client:
        spawn_objects(client, specs, ws)
        sensor = HeightmapSensor(client, ws, sim)
        color = sensor.orthographic_color()
        height = sensor.ray_heights()
    red = (color[:, :, 0] > 120) & (color[:, :, 1] < 60) & (color[:, :, 2] < 60)
    tall = height > 0.02
    overlap = (red & tall).sum() / (red | tall).sum()
    assert overlap > 0.97
    assert mask_span(red) == mask_span(tall)


@pytest.mark.slow
def test_perspective_point_cloud_matches_ray_heights_on_box_tops(sim):
    ws = WorkspaceConfig(pixels=112)
    specs = [
        ObjectSpec("pillar", (0.05, 0.04, 0.0)),
        ObjectSpec("cuboid", (-0.08, -0.06, 0.0), yaw=30.0),
        ObjectSpec("cube", (-0.1, 0.1, 0.03)),
    ]
    with bare_world(ws, sim) as client:
        spawn_objects(client, specs, ws)
        sensor = HeightmapSensor(client, ws, sim)
        rays = sensor.ray_heights()
        _, persp, seen = sensor.perspective_heightmap()
    for top in (0.10, 0.05, 0.08):
        # Pixels well inside a top face (all 8 neighbours at the same ray height).
        flat = np.abs(rays - top) < 1e-4
        interior = flat.copy()
        for dr in (-1, 0, 1):
            for dc in (-1, 0, 1):
                interior &= np.roll(np.roll(flat, dr, axis=0), dc, axis=1)
        check = interior & seen
        assert check.sum() > 10, top
        np.testing.assert_allclose(persp[check], rays[check], atol=5e-4)
    # The belt itself, two pixels or more away from any object, reads 0 in both.
    near_object = rays > 0.0
    for _ in range(2):
        grown = near_object.copy()
        for axis in (0, 1):
            grown |= np.roll(near_object, 1, axis=axis) | np.roll(near_object, -1, axis=axis)
        near_object = grown
    belt = ~near_object & seen
    assert belt.sum() > 1000
    assert np.all(persp[belt] == 0.0)


@pytest.mark.slow
def test_empty_workspace_reads_zero(sim):
    ws = WorkspaceConfig(pixels=48)
    with bare_world(ws, sim) as client:
        color, height = HeightmapSensor(client, ws, sim).capture()
    assert np.all(height == 0.0)
    # Uniform belt colour.
    assert np.ptp(color.reshape(-1, 3), axis=0).max() <= 2


@pytest.mark.slow
def test_heights_below_belt_clip_to_zero_and_outside_is_ignored(sim):
    ws = WorkspaceConfig(pixels=48)
    client = p.connect(p.DIRECT)
    try:
        # No belt: the floor 0.3 m below the belt surface is all the sensors see, plus a
        # cube outside the workspace and one sunk 3 cm below the belt surface.
        floor = p.createCollisionShape(p.GEOM_BOX, halfExtents=(2, 2, 0.01), physicsClientId=client)
        floor_vis = p.createVisualShape(
            p.GEOM_BOX, halfExtents=(2, 2, 0.01), physicsClientId=client
        )
        p.createMultiBody(0, floor, floor_vis, basePosition=(0, 0, -0.01), physicsClientId=client)
        _, cube = spawn_objects(
            client,
            [ObjectSpec("pillar", (0.30, 0.0, 0.0)), ObjectSpec("cube", (0.0, 0.0, 0.0))],
            ws,
        )
        pos, orn = p.getBasePositionAndOrientation(cube, physicsClientId=client)
        p.resetBasePositionAndOrientation(
            cube, (pos[0], pos[1], pos[2] - 0.03), orn, physicsClientId=client
        )
        color, height = HeightmapSensor(client, ws, sim).capture()
    finally:
        p.disconnect(physicsClientId=client)
    assert height.min() >= 0.0
    assert height.max() == pytest.approx(0.02, abs=1e-3)
    rows, cols = np.nonzero(height > 0.01)
    assert cols.max() < ws.pixels * 0.7  # the pillar outside (x = 0.30 m) is not seen


@pytest.mark.slow
def test_perspective_only_adds_where_higher(sim):
    ws = WorkspaceConfig(pixels=112)
    with bare_world(ws, sim) as client:
        spawn_objects(client, [ObjectSpec("cube", (0.0013, 0.0021, 0.0), color=RED)], ws)
        fused_sim = dataclasses.replace(sim, perspective_camera=True)
        ray_sim = dataclasses.replace(sim, perspective_camera=False)
        _, fused = HeightmapSensor(client, ws, fused_sim).capture()
        _, ray_only = HeightmapSensor(client, ws, ray_sim).capture()
    assert np.all(fused >= ray_only)
    assert fused.max() == pytest.approx(CUBE, abs=1e-3)
    # Fusion changes at most a one-pixel rim around the cube.
    changed = fused != ray_only
    if changed.any():
        rows, cols = mask_span(changed)
        tall_rows, tall_cols = mask_span(ray_only > 0.01)
        assert rows[0] >= tall_rows[0] - 1 and rows[1] <= tall_rows[1] + 1
        assert cols[0] >= tall_cols[0] - 1 and cols[1] <= tall_cols[1] + 1


@pytest.mark.slow
def test_perspective_image(sim):
    ws = WorkspaceConfig(pixels=32)
    tx, ty, _ = sim.perspective_target
    with bare_world(ws, sim) as client:
        spawn_objects(client, [ObjectSpec("cube", (tx, ty, 0.0), color=RED)], ws)
        image = HeightmapSensor(client, ws, sim).perspective_image(160, 120)
    assert image.shape == (120, 160, 3) and image.dtype == np.uint8
    red = (image[:, :, 0] > 120) & (image[:, :, 1] < 60)
    rows, cols = np.nonzero(red)
    # The cube stands where the camera looks: near the image centre.
    assert red.sum() > 20
    assert abs(cols.mean() - 80) < 10 and abs(rows.mean() - 60) < 15


def test_tiny_orthographic_matrix_is_orthographic():
    m = np.array(tiny_orthographic_matrix(-1.0, 1.0, -2.0, 2.0, 0.01, 0.5)).reshape(4, 4).T
    assert m[3, 3] == 1.0 and np.all(m[3, :3] == 0.0)
    assert m[0, 0] == pytest.approx(1.0) and m[1, 1] == pytest.approx(0.5)
    # TinyRenderer's derived clip planes are the requested ones.
    near = m[2, 3] / (m[2, 2] - 1.0)
    far = m[2, 3] / (m[2, 2] + 1.0)
    assert near == pytest.approx(0.01) and far == pytest.approx(0.5)


@pytest.mark.slow
def test_rays_over_ground_only_are_skipped_without_changing_heights(sim):
    """A sensor told the belt is ground casts fewer rays and reads the same heightmap."""
    ws = WorkspaceConfig(pixels=112)
    with Cell(sim, ws) as cell:
        specs = [
            ObjectSpec("cube", (0.0731, -0.0517, 0.0), color=RED),
            ObjectSpec("cylinder", (-0.08, 0.06, 0.0), yaw=0.4),
        ]
        cell.load(specs)
        all_rays = HeightmapSensor(cell.client, ws, sim)
        ground = HeightmapSensor(cell.client, ws, sim, ground=(cell.belt,))
        assert 0 < len(ground._rays_to_cast()) < ws.pixels**2 / 2
        np.testing.assert_array_equal(ground.ray_heights(), all_rays.ray_heights())
        for a, b in zip(ground.capture(), all_rays.capture(), strict=True):
            np.testing.assert_array_equal(a, b)


@pytest.mark.slow
def test_may_see_covers_the_workspace_and_the_perspective_eye_only(sim):
    ws = WorkspaceConfig(pixels=32)
    with bare_world(ws, sim) as client:
        sensor = HeightmapSensor(client, ws, sim)
    ox, oy, _ = ws.origin_world
    assert sensor.may_see((ox - 0.01, oy - 0.01, 0.3), (ox + 0.01, oy + 0.01, 0.35))
    # Between the workspace and the perspective camera's eye (beyond +x).
    eye_x = ox + sim.perspective_eye[0]
    assert sensor.may_see((eye_x - 0.05, oy, 0.5), (eye_x - 0.04, oy + 0.01, 0.6))
    # The basket, beside the robot and away from the belt.
    bx, by = sim.basket_center
    assert not sensor.may_see((bx - 0.05, by - 0.05, 0.15), (bx + 0.05, by + 0.05, 0.25))
