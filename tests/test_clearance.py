"""Open-jaw clearance: which grasps lower a finger onto a neighbour (heightmaps and cell)."""

from __future__ import annotations

import numpy as np
import pytest

from gsctl.agents.clearance import finger_offsets, mask_blocked_grasps, open_jaw_clearance
from gsctl.core.actions import GRASP, Action, xy_to_pixel
from gsctl.core.config import GRIPPER_MAX_OPENING_M
from gsctl.core.presets import lite
from gsctl.sim.env import GraspSlideEnv
from gsctl.sim.shapes import ObjectSpec

ROTATIONS = 8
CONFIG = lite()
PIXEL = CONFIG.workspace.pixel_size
N = CONFIG.workspace.pixels
INNER = GRIPPER_MAX_OPENING_M / 2.0


def two_blocks(neighbour_height: float, gap_px: int = 10) -> np.ndarray:
    """(N, N) heightmap: a 5 cm block over rows/cols 50..59 and a neighbour `gap_px` columns
    to its right (its left face at col 60 + gap_px), 6 columns wide."""
    height = np.zeros((N, N), np.float32)
    height[50:60, 50:60] = 0.05
    height[50:60, 60 + gap_px : 66 + gap_px] = neighbour_height
    return height


def test_fingers_sit_at_the_full_opening_across_the_jaw_axis() -> None:
    along = finger_offsets(0, ROTATIONS, PIXEL, INNER)
    # Rotation 0: the jaw axis runs along the columns, 13.75 to 16.75 px out each side.
    assert set(np.abs(along[:, 1])) == {14, 15, 16, 17}
    assert along[:, 0].min() == -3 and along[:, 0].max() == 3
    assert (along[:, 1] > 0).sum() == (along[:, 1] < 0).sum()
    # Rotation 2 of 8 is 90 degrees: the same footprint with rows and columns swapped.
    across = finger_offsets(2, ROTATIONS, PIXEL, INNER)
    np.testing.assert_array_equal(np.unique(across[:, ::-1], axis=0), along)


def test_a_neighbour_under_a_finger_blocks_only_the_rotations_that_reach_it() -> None:
    clear = open_jaw_clearance(two_blocks(0.05), ROTATIONS, PIXEL, CONFIG.sim)
    assert clear.shape == (ROTATIONS, N, N)
    # Centre (54, 54): at rotation 0 (and 180 degrees) the right finger covers cols 68..71,
    # the neighbour starts at col 70.
    assert not clear[0, 54, 54] and not clear[4, 54, 54]
    assert clear[2, 54, 54] and clear[6, 54, 54]
    alone = open_jaw_clearance(two_blocks(0.0), ROTATIONS, PIXEL, CONFIG.sim)
    assert alone[:, 54, 54].all()
    # A gap wider than the finger's reach leaves every rotation clear again.
    far = open_jaw_clearance(two_blocks(0.05, gap_px=18), ROTATIONS, PIXEL, CONFIG.sim)
    assert far[:, 54, 54].all()


def test_only_what_reaches_above_the_fingertips_blocks() -> None:
    # The block's top is 5 cm, so the fingertips stop 2 cm lower, at 3 cm.
    low = open_jaw_clearance(two_blocks(0.02), ROTATIONS, PIXEL, CONFIG.sim)
    high = open_jaw_clearance(two_blocks(0.03), ROTATIONS, PIXEL, CONFIG.sim)
    assert low[0, 54, 54] and not high[0, 54, 54]


def test_a_grasp_on_the_belt_beside_a_block_is_blocked_by_it() -> None:
    height = two_blocks(0.0)
    clear = open_jaw_clearance(height, ROTATIONS, PIXEL, CONFIG.sim)
    # 15 columns left of the block's left face the right finger lands on the block.
    assert not clear[0, 54, 35] and clear[2, 54, 35]
    assert clear[:, 10, 10].all()


def test_blocked_grasps_are_masked_and_slides_left_alone() -> None:
    q = np.random.default_rng(0).normal(size=(3, ROTATIONS, 6, 6))
    clear = np.ones((ROTATIONS, 6, 6), bool)
    clear[1, 2, 3] = False
    masked = mask_blocked_grasps(q, clear)
    assert masked[GRASP, 1, 2, 3] == -np.inf
    assert np.count_nonzero(~np.isfinite(masked)) == 1
    np.testing.assert_array_equal(masked[1:], q[1:])
    assert np.isfinite(q).all()
    only_grasps = np.full_like(q, -np.inf)
    only_grasps[GRASP] = 1.0
    assert mask_blocked_grasps(only_grasps, np.zeros_like(clear)) is only_grasps
    with pytest.raises(ValueError, match="does not match"):
        mask_blocked_grasps(q, clear[:4])


@pytest.mark.slow
def test_the_cell_stops_the_descent_that_clearance_rules_out(straight_lite) -> None:
    config = straight_lite
    env = GraspSlideEnv(config, seed=0)
    # Cube faces 10 mm apart along x: at full opening (55 mm from the centre) a finger
    # lands on the neighbour when the jaws close along x, and misses it along y.
    specs = [ObjectSpec("cube", (0.0, 0.0, 0.0)), ObjectSpec("cube", (0.06, 0.0, 0.0))]
    try:
        for rotation, blocked in ((0, True), (2, False)):
            obs, _ = env.reset(seed=0, options={"specs": specs})
            row, col = xy_to_pixel(0.0, 0.0, config.workspace)
            clear = open_jaw_clearance(obs["height"], ROTATIONS, PIXEL, config.sim)
            assert clear[rotation, row, col] == (not blocked)
            _, _, _, _, info = env.step(Action(GRASP, rotation, row, col))
            assert info["placed"] == (not blocked), info["reason"]
            if blocked:
                assert "way down" in info["reason"]
    finally:
        env.close()
