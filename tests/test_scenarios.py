"""Scenario files, their validation and settling, random clutter, densities, pictures."""

from __future__ import annotations

import dataclasses
import math
import re
import subprocess
import sys
from collections import Counter
from pathlib import Path

import cv2
import numpy as np
import pybullet as p
import pytest

import gsctl
from gsctl.core.config import DENSITIES, FINGER_THICKNESS_M, SimConfig, WorkspaceConfig
from gsctl.core.presets import preset
from gsctl.scenes.scenarios import (
    Scenario,
    ScenarioError,
    complicated_scenarios,
    density_objects,
    load_scenario,
    packed_layout,
    random_clutter,
)
from gsctl.sim.cell import Cell
from gsctl.sim.env import GraspSlideEnv
from gsctl.sim.scenario_check import (
    PANEL_GAP,
    PANEL_PIXELS,
    check_scenario,
    render_scenario,
    settled_cell,
)
from gsctl.sim.shapes import SHAPE_NAMES, SHAPES, ObjectSpec, footprint_corners

WS = WorkspaceConfig(pixels=64)
SIM = SimConfig()
GRIPPER_OPENING = 0.11


def write(tmp_path: Path, text: str, name: str = "bad.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


GOOD = """
name = "two"
description = "a cube and a rotated cuboid"
[[objects]]
shape = "cube"
position = [0.0, -0.05]
[[objects]]
shape = "cuboid"
position = [0.1, 0.1, 0.01]
yaw = 90.0
color = [0.9, 0.2, 0.2]
"""


def test_load_good_file(tmp_path):
    path = write(tmp_path, GOOD, "good.toml")
    scenario = load_scenario(path)
    assert isinstance(scenario, Scenario)
    assert scenario.name == "two" and scenario.description == "a cube and a rotated cuboid"
    assert scenario.path == str(path)
    assert scenario.objects == (
        ObjectSpec("cube", (0.0, -0.05, 0.0), 0.0, None),
        ObjectSpec("cuboid", (0.1, 0.1, 0.01), 90.0, (0.9, 0.2, 0.2)),
    )


@pytest.mark.slow
def test_good_file_passes_the_check(tmp_path):
    path = write(tmp_path, GOOD, "good.toml")
    assert check_scenario(path, WS, SIM) == load_scenario(path)


OBJ = '[[objects]]\nshape = "cube"\nposition = [0.0, 0.0]\n'

BAD_FILES = {
    "not-toml": ('name = "x"\n[[objects]\nshape = "cube"\n', r"not valid TOML"),
    "missing-name": (OBJ, r"missing required key 'name'"),
    "empty-name": ('name = ""\n' + OBJ, r"'name' must be a non-empty string"),
    "no-objects": ('name = "x"\n', r"no objects"),
    "objects-not-tables": (
        'name = "x"\nobjects = [1, 2]\n',
        r"object 1: expected an \[\[objects\]\]",
    ),
    "unknown-top-key": ('name = "x"\nobjcts = 3\n' + OBJ, r"unknown key\(s\) objcts"),
    "missing-shape": (
        'name = "x"\n' + OBJ + "[[objects]]\nposition = [0.1, 0.1]\n",
        r"object 2: missing required key 'shape'",
    ),
    "unknown-shape": (
        'name = "x"\n[[objects]]\nshape = "sphere"\nposition = [0.0, 0.0]\n',
        r"object 1 \(sphere\): unknown shape 'sphere'; expected one of cube, cuboid, plank, "
        r"pillar, cylinder, half_cylinder, triangular_prism, arch, l_block, t_block",
    ),
    "shape-not-string": (
        'name = "x"\n[[objects]]\nshape = 3\nposition = [0.0, 0.0]\n',
        r"object 1: 'shape' must be a string",
    ),
    "missing-position": (
        'name = "x"\n' + OBJ + '[[objects]]\nshape = "pillar"\n',
        r"object 2 \(pillar\): missing required key 'position'",
    ),
    "position-one-number": (
        'name = "x"\n[[objects]]\nshape = "cube"\nposition = [0.1]\n',
        r"object 1 \(cube\): 'position' must be \[x, y\] or \[x, y, z\]",
    ),
    "position-four-numbers": (
        'name = "x"\n[[objects]]\nshape = "cube"\nposition = [0.1, 0, 0, 0]\n',
        r"object 1 \(cube\): 'position' must be",
    ),
    "position-strings": (
        'name = "x"\n[[objects]]\nshape = "cube"\nposition = ["0.1", 0]\n',
        r"object 1 \(cube\): 'position' must be",
    ),
    "position-bool": (
        'name = "x"\n[[objects]]\nshape = "cube"\nposition = [true, 0]\n',
        r"object 1 \(cube\): 'position' must be",
    ),
    "position-not-list": (
        'name = "x"\n[[objects]]\nshape = "cube"\nposition = 0.1\n',
        r"object 1 \(cube\): 'position' must be",
    ),
    "below-belt": (
        'name = "x"\n[[objects]]\nshape = "cube"\nposition = [0.1, 0, -0.01]\n',
        r"object 1 \(cube\): position z = -0.01 m is below the belt",
    ),
    "yaw-string": (
        'name = "x"\n' + OBJ + '[[objects]]\nshape = "plank"\nposition = [0.1, 0.1]\nyaw = "90"\n',
        r"object 2 \(plank\): 'yaw' must be a number",
    ),
    "yaw-range": (
        'name = "x"\n[[objects]]\nshape = "plank"\nposition = [0.1, 0.1]\nyaw = 720\n',
        r"object 1 \(plank\): 'yaw' must be a number of degrees in \[-360, 360\]",
    ),
    "colour-short": (
        'name = "x"\n[[objects]]\nshape = "arch"\nposition = [0, 0]\ncolor = [1, 0]\n',
        r"object 1 \(arch\): 'color' must be \[r, g, b\]",
    ),
    "colour-range": (
        'name = "x"\n[[objects]]\nshape = "arch"\nposition = [0, 0]\ncolor = [2, 0, 0]\n',
        r"object 1 \(arch\): 'color' must be \[r, g, b\] with values in 0..1",
    ),
    "colour-name": (
        'name = "x"\n[[objects]]\nshape = "arch"\nposition = [0, 0]\ncolor = "red"\n',
        r"object 1 \(arch\): 'color' must be",
    ),
    "unknown-object-key": (
        'name = "x"\n[[objects]]\nshape = "cube"\nposition = [0, 0]\ncolour = [1, 0, 0]\n',
        r"object 1 \(cube\): unknown key\(s\) colour",
    ),
    "outside-x": (
        'name = "x"\n' + OBJ + '[[objects]]\nshape = "cuboid"\nposition = [0.2, 0.0]\n',
        r"object 2 \(cuboid\): footprint reaches \|x\| = 0.250 m, outside the workspace",
    ),
    "outside-after-yaw": (
        'name = "x"\n[[objects]]\nshape = "cuboid"\nposition = [0.0, 0.19]\nyaw = 90\n',
        r"object 1 \(cuboid\): footprint reaches \|y\| = 0.240 m, outside the workspace",
    ),
}


@pytest.mark.parametrize("case", sorted(BAD_FILES))
def test_bad_file_is_refused_naming_file_and_object(tmp_path, case):
    text, pattern = BAD_FILES[case]
    path = write(tmp_path, text, f"{case}.toml")
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    message = str(info.value)
    assert message.startswith(f"{path}: "), message
    assert re.search(pattern, message), message
    # check_scenario refuses it the same way, before any physics.
    with pytest.raises(ScenarioError, match=re.escape(str(path))):
        check_scenario(path, WS, SIM)


def test_scenario_files_and_layouts_load_without_pybullet():
    # A fresh interpreter: this test process may have pybullet loaded already.
    code = "import gsctl.scenes.scenarios, sys; print('pybullet' in sys.modules)"
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=60
    )
    assert result.stdout.strip() == "False"


def test_missing_file_is_refused(tmp_path):
    with pytest.raises(ScenarioError, match="cannot read"):
        load_scenario(tmp_path / "nope.toml")


def test_footprint_exactly_at_the_edge_is_accepted(tmp_path):
    half = WS.half
    text = f'name = "x"\n[[objects]]\nshape = "cube"\nposition = [{half - 0.025}, 0.0]\n'
    assert load_scenario(write(tmp_path, text)).objects[0].position[0] == half - 0.025


@pytest.mark.slow
def test_interpenetrating_objects_are_refused(tmp_path):
    text = 'name = "x"\n' + OBJ + '[[objects]]\nshape = "cube"\nposition = [0.03, 0.01]\n'
    path = write(tmp_path, text)
    load_scenario(path)  # statically fine
    with pytest.raises(ScenarioError) as info:
        check_scenario(path, WS, SIM)
    assert str(info.value).startswith(f"{path}: object 1 (cube) and object 2 (cube) interpenetrate")


@pytest.mark.slow
def test_touching_objects_are_accepted(tmp_path):
    text = 'name = "x"\n' + OBJ + '[[objects]]\nshape = "cube"\nposition = [0.05, 0.0]\n'
    scenario = check_scenario(write(tmp_path, text), WS, SIM)
    assert [(o.shape, o.position[:2]) for o in scenario.objects] == [
        ("cube", (0.0, 0.0)),
        ("cube", (0.05, 0.0)),
    ]


@pytest.mark.slow
def test_object_that_falls_out_of_the_workspace_is_refused(tmp_path):
    # A pillar overhanging a cube at the +x edge topples over the edge.
    text = (
        'name = "x"\n[[objects]]\nshape = "cube"\nposition = [0.15, 0.0]\n'
        '[[objects]]\nshape = "pillar"\nposition = [0.199, 0.0, 0.0502]\n'
    )
    path = write(tmp_path, text)
    with pytest.raises(ScenarioError) as info:
        check_scenario(path, WS, SIM)
    message = str(info.value)
    assert message.startswith(f"{path}: object 2 (pillar): "), message
    assert "fell off the belt" in message or "outside the workspace" in message


def test_complicated_scenarios_default_folder():
    files = complicated_scenarios()
    root = Path(gsctl.__file__).resolve().parent.parent / "scenarios" / "complicated"
    assert len(files) >= 8
    assert files == sorted(files)
    assert all(f.parent == root and f.suffix == ".toml" for f in files)


def test_complicated_scenarios_other_folder(tmp_path):
    with pytest.raises(ScenarioError, match="no .toml"):
        complicated_scenarios(tmp_path)
    with pytest.raises(ScenarioError, match="no such scenario folder"):
        complicated_scenarios(tmp_path / "missing")
    write(tmp_path, GOOD, "b.toml")
    write(tmp_path, GOOD, "a.toml")
    assert [f.name for f in complicated_scenarios(tmp_path)] == ["a.toml", "b.toml"]


def _min_gaps(client: int, bodies: list[int]) -> list[float]:
    p.performCollisionDetection(physicsClientId=client)
    gaps = []
    for i, a in enumerate(bodies):
        for b in bodies[i + 1 :]:
            points = p.getClosestPoints(a, b, 0.01, physicsClientId=client)
            if points:
                gaps.append(min(pt[8] for pt in points))
    return gaps


@pytest.mark.slow
@pytest.mark.parametrize("path", complicated_scenarios(), ids=lambda f: f.stem)
def test_complicated_file_is_a_settled_locked_case(path):
    scenario = check_scenario(path, WS, SIM)
    assert scenario.name and scenario.description
    assert 3 <= len(scenario.objects) <= 7
    with Cell(SIM, WS) as cell:
        client = cell.client
        bodies = cell.place(scenario.objects)
        gaps = _min_gaps(client, bodies)
        start = [p.getBasePositionAndOrientation(b, physicsClientId=client)[0] for b in bodies]
        cell.bring_in()
        ox, oy, oz = WS.origin_world
        for index, (body, spec, before) in enumerate(
            zip(bodies, scenario.objects, start, strict=True), start=1
        ):
            low, high = p.getAABB(body, physicsClientId=client)
            assert abs((low[0] + high[0]) / 2 - ox) < WS.half, index
            assert abs((low[1] + high[1]) / 2 - oy) < WS.half, index
            assert low[2] > oz - 0.002, index
            after = p.getBasePositionAndOrientation(body, physicsClientId=client)[0]
            # The designs are stable: settling moves nothing sideways.
            assert math.dist(before[:2], after[:2]) < 0.005, (index, spec.shape)
    # Pressed together but never interpenetrating: 1-2 mm gaps between neighbours.
    assert min(gaps) >= -SIM.scenario_penetration_tol
    assert sum(1 for g in gaps if g < 0.0025) >= 2


def test_complicated_set_has_objects_too_wide_for_one_direction():
    wide = 0
    for path in complicated_scenarios():
        objects = load_scenario(path).objects
        wide += any(max(SHAPES[o.shape].footprint) >= GRIPPER_OPENING - 0.015 for o in objects)
    assert wide >= 5


def test_random_clutter_is_reproducible_and_valid():
    a = random_clutter(np.random.default_rng(7), 20, WS, SIM)
    b = random_clutter(np.random.default_rng(7), 20, WS, SIM)
    c = random_clutter(np.random.default_rng(8), 20, WS, SIM)
    assert a == b and a != c
    assert len(a) == 20
    region = SIM.clutter_region * WS.half
    for spec in a:
        assert spec.shape in SHAPE_NAMES
        x, y, z = spec.position
        assert abs(x) <= region + 1e-9 and abs(y) <= region + 1e-9
        assert z >= SIM.drop_height
        assert 0.0 <= spec.yaw < 360.0
        assert np.abs(footprint_corners(spec.shape, x, y, spec.yaw)).max() <= WS.half
        assert spec.color is not None and all(0.0 <= v <= 1.0 for v in spec.color)
    assert len({spec.color for spec in a}) == 20
    assert random_clutter(np.random.default_rng(0), 0, WS, SIM) == []
    with pytest.raises(ScenarioError):
        random_clutter(np.random.default_rng(0), -1, WS, SIM)


def test_random_clutter_uses_all_shapes_uniformly():
    rng = np.random.default_rng(3)
    counts = Counter(spec.shape for _ in range(30) for spec in random_clutter(rng, 10, WS, SIM))
    assert set(counts) == set(SHAPE_NAMES)
    assert min(counts.values()) >= 15 and max(counts.values()) <= 50


@pytest.mark.slow
def test_random_clutter_piles_up_without_starting_overlaps():
    specs = random_clutter(np.random.default_rng(11), 28, WS, SIM)
    # Staggered drop heights: objects start stacked above each other, not all at one height.
    assert max(s.position[2] for s in specs) > SIM.drop_height + 0.05
    with Cell(SIM, WS) as cell:
        client = cell.client
        bodies = cell.place(specs)
        assert min(_min_gaps(client, bodies), default=0.0) >= -SIM.scenario_penetration_tol
        cell.settle(max_steps=720)
        ox, oy, oz = WS.origin_world
        inside = stacked = 0
        for body in bodies:
            low, high = p.getAABB(body, physicsClientId=client)
            cx, cy = (low[0] + high[0]) / 2 - ox, (low[1] + high[1]) / 2 - oy
            if abs(cx) < WS.half and abs(cy) < WS.half and low[2] > oz - 0.01:
                inside += 1
                stacked += low[2] > oz + 0.01
    assert inside >= 0.8 * len(specs)
    assert stacked >= 3  # a pile, not a single layer


@pytest.mark.parametrize("density", sorted(DENSITIES))
def test_density_objects_in_range(density):
    rng = np.random.default_rng(0)
    low, high = DENSITIES[density]
    counts = {density_objects(rng, density) for _ in range(200)}
    assert counts == set(range(low, high + 1))


def test_density_unknown():
    with pytest.raises(ScenarioError, match="unknown clutter density 'huge'.*min"):
        density_objects(np.random.default_rng(0), "huge")


@pytest.mark.slow
def test_render_scenario_writes_three_panels(tmp_path):
    out = tmp_path / "pics" / "scene.png"
    render_scenario(complicated_scenarios()[0], out, WS, SIM)
    image = cv2.imread(str(out))
    assert image is not None
    height, width, _ = image.shape
    assert height == PANEL_PIXELS and width > 3 * PANEL_PIXELS
    # The height panel (right) shows the objects in more than one colour of the map.
    height_panel = image[:, -PANEL_PIXELS:]
    assert len(np.unique(height_panel.reshape(-1, 3), axis=0)) > 3


def test_render_scenario_refuses_a_bad_file(tmp_path):
    path = write(tmp_path, 'name = "x"\n')
    with pytest.raises(ScenarioError, match="no objects"):
        render_scenario(path, tmp_path / "x.png", WS, SIM)
    assert not (tmp_path / "x.png").exists()


def test_packed_layout_is_reproducible_and_inside_the_workspace():
    layouts = [packed_layout(np.random.default_rng(seed), WS) for seed in range(30)]
    assert layouts[3] == packed_layout(np.random.default_rng(3), WS) and layouts[3] != layouts[4]
    for specs in layouts:
        grid = [s for s in specs if s.shape == specs[0].shape and s.yaw == specs[0].yaw]
        assert len(grid) >= 4
        for spec in specs:
            x, y, z = spec.position
            assert z == 0.0
            assert np.abs(footprint_corners(spec.shape, x, y, spec.yaw)).max() < WS.half
    assert len({specs[0].shape for specs in layouts}) >= 4


@pytest.mark.slow
def test_packed_grid_leaves_no_room_for_a_finger_and_stays_put():
    specs = packed_layout(np.random.default_rng(5), WS)
    grid = [s for s in specs if s.shape == specs[0].shape and s.yaw == specs[0].yaw]
    with Cell(SIM, WS) as cell:
        client = cell.client
        bodies = cell.place(specs)
        grid_bodies = bodies[: len(grid)]
        assert min(_min_gaps(client, bodies)) >= -SIM.scenario_penetration_tol
        # Every grid object has a neighbour nearer than a finger is thick.
        for body in grid_bodies:
            nearest = min(
                pt[8]
                for other in grid_bodies
                if other != body
                for pt in p.getClosestPoints(body, other, 0.05, physicsClientId=client)
            )
            assert nearest < FINGER_THICKNESS_M / 2
        start = [p.getBasePositionAndOrientation(b, physicsClientId=client)[0] for b in bodies]
        cell.bring_in()
        for body, before in zip(bodies, start, strict=True):
            after = p.getBasePositionAndOrientation(body, physicsClientId=client)[0]
            assert math.dist(before[:2], after[:2]) < 0.005


SAME_WORLD_FILES = {
    "good": None,  # GOOD: a cuboid dropped from 1 cm, so settling moves something
    "cube-grid": complicated_scenarios()[0],
}


@pytest.mark.slow
@pytest.mark.parametrize("feed", ["drop", "belt"])
@pytest.mark.parametrize("case", sorted(SAME_WORLD_FILES))
def test_checked_scene_is_the_scene_an_episode_starts_from(tmp_path, case, feed):
    """What `gsctl scenario check` / `show` settle is exactly what the agent sees at reset."""
    config = preset("lite")
    config = dataclasses.replace(config, sim=dataclasses.replace(config.sim, feed=feed))
    ws, sim = config.workspace, config.sim
    path = SAME_WORLD_FILES[case] or write(tmp_path, GOOD, "good.toml")
    scenario = check_scenario(path, ws, sim)
    with settled_cell(scenario, ws, sim) as cell:
        checked_color, checked_height = cell.observe()
        checked_poses = [
            p.getBasePositionAndOrientation(b, physicsClientId=cell.client) for b in cell.objects()
        ]
    picture = tmp_path / "scene.png"
    render_scenario(path, picture, ws, sim)

    env = GraspSlideEnv(config)
    try:
        obs, info = env.reset(seed=5, options={"scenario": str(path)})
        poses = [
            p.getBasePositionAndOrientation(b, physicsClientId=env.cell.client)
            for b in env.cell.objects()
        ]
    finally:
        env.close()
    assert info["objects_left"] == len(scenario.objects)
    assert poses == checked_poses
    np.testing.assert_array_equal(obs["height"], checked_height)
    np.testing.assert_array_equal(obs["color"], checked_color)
    # The picture's colour-heightmap panel (the middle one) is the reset's observation.
    image = cv2.cvtColor(cv2.imread(str(picture)), cv2.COLOR_BGR2RGB)
    left = image.shape[1] - 2 * PANEL_PIXELS - PANEL_GAP
    panel = image[:, left : left + PANEL_PIXELS]
    size = (PANEL_PIXELS, PANEL_PIXELS)
    np.testing.assert_array_equal(
        panel, cv2.resize(obs["color"], size, interpolation=cv2.INTER_NEAREST)
    )
