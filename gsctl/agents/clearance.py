"""Where the open jaws can descend: a geometric test over the heightmap, per rotation.

A top-down grasp opens the jaws fully, then lowers the fingertips to the grasp depth
below the surface at the grasp pixel (gsctl.sim.primitives.grasp). A finger that lands
on a neighbouring object stops the descent, and the jaws then close above the object
they were sent for. In dense clutter that is the commonest way for a grasp to fail.
`open_jaw_clearance` marks, for every rotation and pixel, whether both open fingers'
footprints hold nothing above the fingertips' depth, so that a learned policy can be
kept from grasps whose fingers would land on something.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from gsctl.core.actions import GRASP
from gsctl.core.config import (
    FINGER_THICKNESS_M,
    FINGER_WIDTH_M,
    GRIPPER_MAX_OPENING_M,
    SimConfig,
    rotation_yaw_rad,
)

FINGER_CLEARANCE_M = 0.003
"""Anything under a finger (or, for the heuristic, in its closing path) must lie this far
below the fingertips, metres."""
SAMPLE_STEP_PX = 0.5
"""Spacing of the points that rasterize a finger's footprint, pixels (half a pixel, so
every pixel the footprint covers is hit at any rotation)."""


def finger_offsets(rotation: int, rotations: int, pixel_size: float, inner_m: float) -> np.ndarray:
    """Pixel offsets covered by the two fingers of jaws at one rotation.

    Each finger spans `inner_m` to `inner_m + FINGER_THICKNESS_M` from the grasp point
    along the jaw axis (cos yaw, sin yaw) in (col, row) order, as the executed grasp
    does, and FINGER_WIDTH_M across it.

    Args:
        rotation: Rotation index of the jaws, 0 <= rotation < rotations.
        rotations: R, the number of rotations.
        pixel_size: Side of one heightmap pixel, metres.
        inner_m: Distance from the grasp point to each finger's inner pad, metres.

    Returns:
        (n, 2) int array of distinct (d_row, d_col) offsets.
    """
    theta = rotation_yaw_rad(rotation, rotations)
    u_col, u_row = math.cos(theta), math.sin(theta)
    inner_px = inner_m / pixel_size
    along = np.arange(inner_px, inner_px + FINGER_THICKNESS_M / pixel_size + 1e-9, SAMPLE_STEP_PX)
    half_px = FINGER_WIDTH_M / 2.0 / pixel_size
    across = np.arange(-half_px, half_px + 1e-9, SAMPLE_STEP_PX)
    a, s = np.meshgrid(np.concatenate([along, -along]), across, indexing="ij")
    d_col = np.rint(a * u_col - s * u_row).astype(int).ravel()
    d_row = np.rint(a * u_row + s * u_col).astype(int).ravel()
    return np.unique(np.stack([d_row, d_col], axis=1), axis=0)


def _max_over(height: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """out[r, c] = max of height[r + dr, c + dc] over the offsets (off the grid: -inf)."""
    reach = int(np.abs(offsets).max())
    kernel = np.zeros((2 * reach + 1, 2 * reach + 1), dtype=np.uint8)
    kernel[offsets[:, 0] + reach, offsets[:, 1] + reach] = 1
    # cv2.dilate: dst(r, c) = max over kernel cells (i, j) of src(r + i - reach, c + j - reach).
    return cv2.dilate(
        height, kernel, anchor=(reach, reach), borderType=cv2.BORDER_CONSTANT, borderValue=-np.inf
    )


def open_jaw_clearance(
    height: np.ndarray, rotations: int, pixel_size: float, sim: SimConfig
) -> np.ndarray:
    """Whether a grasp at each rotation and pixel lowers its open fingers onto nothing.

    The fingertips' depth follows the executed grasp: the highest surface within
    `sim.surface_window` of the pixel, minus `sim.grasp_depth`, but not below
    `sim.min_grasp_height`. A grasp is clear when every pixel under both open fingers
    lies at least FINGER_CLEARANCE_M below that depth.

    Args:
        height: (H, W) heights above the belt, metres.
        rotations: R, the number of rotations of the Q maps.
        pixel_size: Side of one pixel, metres.
        sim: The work cell's settings (grasp depth, lowest fingertip height, surface window).

    Returns:
        (R, H, W) bool, True where the descent is clear.
    """
    height = np.ascontiguousarray(height, dtype=np.float32)
    window_px = int(math.floor((sim.surface_window + pixel_size / 2.0) / pixel_size + 1e-9))
    square = np.ones((2 * window_px + 1, 2 * window_px + 1), dtype=np.uint8)
    surface = cv2.dilate(height, square, borderType=cv2.BORDER_CONSTANT, borderValue=0.0)
    tips = np.maximum(surface - sim.grasp_depth, sim.min_grasp_height)
    limit = tips - FINGER_CLEARANCE_M
    inner_m = GRIPPER_MAX_OPENING_M / 2.0
    clear = np.empty((rotations, *height.shape), dtype=bool)
    for rotation in range(rotations):
        offsets = finger_offsets(rotation, rotations, pixel_size, inner_m)
        clear[rotation] = _max_over(height, offsets) <= limit
    return clear


def mask_blocked_grasps(q: np.ndarray, clear: np.ndarray) -> np.ndarray:
    """(3, R, H, W) Q maps with the grasps that are not clear at -inf (a copy), or `q`
    itself when that would leave no finite value at all.

    Args:
        q: (3, R, H, W) Q maps; kind 0 is the grasp.
        clear: (R, H, W) bool from `open_jaw_clearance`.
    """
    if q.ndim != 4 or clear.shape != q.shape[1:]:
        raise ValueError(f"clearance of shape {clear.shape} does not match Q maps {q.shape}")
    masked = q.copy()
    masked[GRASP][~clear] = -np.inf
    return masked if np.isfinite(masked).any() else q
