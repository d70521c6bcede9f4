"""The non-learning baselines on synthetic heightmaps drawn with numpy."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gsctl.agents.heuristic import OCCUPIED_M, HeuristicPolicy, RandomPolicy, find_blobs, segment
from gsctl.core.actions import GRASP, LEFT_SLIDE, RIGHT_SLIDE, action_direction, slide_direction
from gsctl.core.config import Config
from gsctl.core.presets import lite, paper

RED, BLUE, GREY = (200, 40, 40), (40, 60, 200), (128, 128, 128)
PRESETS = {"lite": lite, "paper": paper}


class Scene:
    """An empty belt on a preset's heightmap grid, with boxes drawn onto it."""

    def __init__(self, config: Config) -> None:
        ws = config.workspace
        self.ws = ws
        self.height = np.zeros((ws.pixels, ws.pixels), dtype=np.float32)
        self.color = np.zeros((ws.pixels, ws.pixels, 3), dtype=np.uint8)
        centres = -ws.half + (np.arange(ws.pixels) + 0.5) * ws.pixel_size
        self.x, self.y = np.meshgrid(centres, centres)  # x along columns, y along rows

    def box(self, x, y, size_x, size_y, top, yaw_deg=0.0, color=GREY) -> np.ndarray:
        """Draw a box footprint (centre, sides in metres, yaw about z); returns its mask."""
        c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
        u = (self.x - x) * c + (self.y - y) * s
        v = -(self.x - x) * s + (self.y - y) * c
        mask = (np.abs(u) <= size_x / 2) & (np.abs(v) <= size_y / 2)
        self.height[mask] = np.maximum(self.height[mask], top)
        self.color[mask] = color
        return mask

    def pixel(self, x, y) -> tuple[float, float]:
        """(row, col) of a workspace point, in continuous pixel coordinates."""
        return (y + self.ws.half) / self.ws.pixel_size - 0.5, (
            x + self.ws.half
        ) / self.ws.pixel_size - 0.5

    @property
    def obs(self) -> dict[str, np.ndarray]:
        return {"color": self.color, "height": self.height}


def act(config: Config, scene: Scene):
    return HeuristicPolicy(config).act(scene.obs, np.random.default_rng(0))


@pytest.mark.parametrize("preset", ["lite", "paper"])
def test_grasps_an_isolated_cube_at_its_centre(preset):
    config = PRESETS[preset]()
    scene = Scene(config)
    scene.box(0.03, -0.05, 0.05, 0.05, 0.05)
    decision = act(config, scene)
    assert decision.action.kind == GRASP
    row, col = scene.pixel(0.03, -0.05)
    assert abs(decision.action.row - row) <= 2 and abs(decision.action.col - col) <= 2
    assert math.isnan(decision.q_value) and not decision.explored


@pytest.mark.parametrize("preset", ["lite", "paper"])
@pytest.mark.parametrize("yaw", [0.0, 30.0, 90.0])
def test_grasps_a_rectangle_across_its_narrow_side(preset, yaw):
    config = PRESETS[preset]()
    scene = Scene(config)
    scene.box(-0.04, 0.02, 0.10, 0.05, 0.05, yaw_deg=yaw)
    decision = act(config, scene)
    assert decision.action.kind == GRASP
    row, col = scene.pixel(-0.04, 0.02)
    assert abs(decision.action.row - row) <= 2 and abs(decision.action.col - col) <= 2
    jaw = action_direction(decision.action, config.model.rotations)
    long_side = (math.cos(math.radians(yaw)), math.sin(math.radians(yaw)))
    # The jaw axis lies within one rotation step of the minor axis.
    step = math.pi / config.model.rotations
    assert abs(jaw[0] * long_side[0] + jaw[1] * long_side[1]) <= math.sin(step) + 1e-6


def test_jaws_avoid_a_close_neighbour():
    config = lite()
    scene = Scene(config)
    scene.box(0.0, 0.0, 0.05, 0.05, 0.05, color=RED)
    scene.box(0.06, 0.0, 0.05, 0.05, 0.05, color=BLUE)  # 1 cm gap along x
    decision = act(config, scene)
    assert decision.action.kind == GRASP
    jaw = action_direction(decision.action, config.model.rotations)
    assert abs(jaw[0]) < 1e-6  # closing along y: a finger along x would land on the neighbour


def test_fingers_may_pass_over_a_low_neighbour():
    config = lite()
    scene = Scene(config)
    scene.box(0.0, 0.0, 0.05, 0.05, 0.05, color=RED)
    scene.box(0.0, 0.05, 0.10, 0.05, 0.01, color=BLUE)  # flat plate pressed against it
    decision = act(config, scene)
    assert decision.action.kind == GRASP
    row, col = scene.pixel(0.0, 0.0)
    assert abs(decision.action.row - row) <= 2 and abs(decision.action.col - col) <= 2


@pytest.mark.parametrize("colors", [(RED, BLUE), (GREY, GREY)])
def test_slides_two_rectangles_pressed_together(colors):
    config = lite()
    scene = Scene(config)
    first = scene.box(0.0, 0.0, 0.10, 0.05, 0.05, color=colors[0])
    second = scene.box(0.0, 0.05, 0.10, 0.05, 0.05, color=colors[1])
    decision = act(config, scene)
    a = decision.action
    assert a.kind in (LEFT_SLIDE, RIGHT_SLIDE)
    assert scene.height[a.row, a.col] <= OCCUPIED_M  # the fingertips start on free belt
    # The start is just outside the pair, within a few centimetres of it.
    rows, cols = np.nonzero(first | second)
    gap_px = np.sqrt((rows - a.row) ** 2 + (cols - a.col) ** 2).min()
    assert gap_px * config.workspace.pixel_size < 0.03
    # The push never drives the pushed object into the other one.
    d = np.array(slide_direction(a, config.model.rotations))
    if colors[0] != colors[1]:
        near_first = np.hypot(*(np.array(scene.pixel(0.0, 0.0)) - (a.row, a.col)))
        near_second = np.hypot(*(np.array(scene.pixel(0.0, 0.05)) - (a.row, a.col)))
        towards_other = np.array([0.0, 1.0]) if near_first < near_second else np.array([0.0, -1.0])
        assert d @ towards_other <= 1e-6


def test_empty_belt_gives_a_valid_action():
    config = lite()
    decision = act(config, Scene(config))
    a = decision.action
    assert 0 <= a.row < config.workspace.pixels and 0 <= a.col < config.workspace.pixels


def test_segmentation_splits_objects_not_faces():
    config = paper()
    scene = Scene(config)
    # A prism lying along x: two sloped flanks with different shading, one ridge.
    ridge = np.clip(0.05 - np.abs(scene.y - 0.05) * 2.0, 0.0, None)
    prism = (np.abs(scene.x + 0.08) <= 0.03) & (ridge > 0)
    scene.height[prism] = ridge[prism]
    scene.color[prism & (scene.y < 0.05)] = (200, 100, 50)
    scene.color[prism & (scene.y >= 0.05)] = (120, 60, 30)  # same hue, darker
    # A pillar standing on one end of a plank: a 7.5 cm step.
    plank = scene.box(0.08, -0.05, 0.10, 0.05, 0.025, color=GREY)
    pillar = scene.box(0.105, -0.05, 0.05, 0.05, 0.10, color=GREY)
    # Two same-height cubes of different colours pressed together.
    scene.box(-0.05, -0.12, 0.05, 0.05, 0.05, color=RED)
    scene.box(0.0, -0.12, 0.05, 0.05, 0.05, color=BLUE)
    labels, count = segment(scene.color, scene.height, config.workspace.pixel_size)
    assert count == 5
    assert len(np.unique(labels[prism & (scene.height > OCCUPIED_M)])) == 1
    assert len(np.unique(labels[pillar])) == 1 and len(np.unique(labels[plank & ~pillar])) == 1
    assert labels[pillar].max() != labels[plank & ~pillar].max()
    _, blobs = find_blobs(scene.color, scene.height, config.workspace.pixel_size)
    touching = [b for b in blobs if b.gap_m == 0.0]
    assert len(touching) == 4 and all(b.neighbour > 0 for b in touching)


def test_random_policy_picks_occupied_pixels():
    config = lite()
    scene = Scene(config)
    mask = scene.box(0.05, 0.05, 0.05, 0.05, 0.05) | scene.box(-0.1, 0.0, 0.03, 0.08, 0.02)
    policy = RandomPolicy(config)
    rng = np.random.default_rng(0)
    kinds = np.zeros(3)
    rotations = set()
    for _ in range(600):
        decision = policy.act(scene.obs, rng)
        a = decision.action
        assert mask[a.row, a.col]
        assert math.isnan(decision.q_value)
        kinds[a.kind] += 1
        rotations.add(a.rotation)
    np.testing.assert_allclose(kinds / kinds.sum(), np.full(3, 1 / 3), atol=0.07)
    assert rotations == set(range(config.model.rotations))
    a = policy.act(Scene(config).obs, rng).action
    assert 0 <= a.row < config.workspace.pixels and 0 <= a.col < config.workspace.pixels


def test_policies_choose_reproducibly_from_their_rng():
    config = lite()
    scene = Scene(config)
    scene.box(0.05, 0.05, 0.05, 0.05, 0.05)
    scene.box(-0.1, 0.0, 0.03, 0.08, 0.02)
    heuristic = HeuristicPolicy(config)
    chosen = {heuristic.act(scene.obs, np.random.default_rng(seed)).action for seed in range(5)}
    assert len(chosen) == 1  # deterministic: the generator is not used

    def draws(policy, seed: int) -> list:
        rng = np.random.default_rng(seed)
        return [policy.act(scene.obs, rng).action for _ in range(10)]

    random = RandomPolicy(config)
    assert draws(random, 3) == draws(RandomPolicy(config), 3)
    assert draws(random, 3) != draws(random, 4)
