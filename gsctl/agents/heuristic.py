"""Non-learning baselines over heightmaps: a geometric heuristic and a random policy.

Every learner must beat `HeuristicPolicy` (a floor built from the same inputs,
no learning) and, by far, `RandomPolicy`.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from gsctl.agents.clearance import FINGER_CLEARANCE_M
from gsctl.agents.policy import Decision, Observation
from gsctl.agents.rules import Rule, RuledPolicy
from gsctl.core.actions import GRASP, LEFT_SLIDE, RIGHT_SLIDE, Action, Outcome, slide_direction
from gsctl.core.config import (
    ACTION_NAMES,
    FINGER_THICKNESS_M,
    FINGER_WIDTH_M,
    GRIPPER_MAX_OPENING_M,
    Config,
    rotation_yaw_rad,
)

OCCUPIED_M = 0.005
"""A pixel higher than this above the belt is occupied by an object, metres."""
EDGE_HEIGHT_M = 0.015
"""A height step larger than this between neighbouring pixels separates two objects, metres
(steeper than any single shape's surface at 2-4 mm pixels, the prism's flanks included)."""
EDGE_CHROMA = 0.15
"""A chromaticity difference (r, g, b divided by their sum) larger than this separates two
objects; chromaticity ignores the shading that differs between the faces of one object."""
MIN_CHROMA_BRIGHTNESS = 60
"""Colour edges count only where both pixels' r + g + b exceeds this (dark chroma is noise)."""
MIN_SEGMENT_M2 = 2.0e-4
"""Segments smaller than this (2 cm^2, far below any shape's footprint) are edge fragments,
merged into their neighbours or dropped as noise, square metres."""
TOP_BAND_M = 0.01
"""Pixels within this of a segment's highest point form its top, where it is grasped, metres."""
GRASP_MARGIN_M = 0.01
"""Room left between the open jaws and the object on each side, metres."""
FINGERTIP_RADIUS_M = 0.012
"""Radius of the closed fingertips' footprint seen from above (two closed fingers span
2 x 12 mm along the jaw axis), metres."""
PUSH_GAP_M = 0.005
"""Gap between the fingertips and the object at the start of a slide, metres."""
CROWD_WEIGHT = 1.0
"""Weight of the occupied fraction of the swept path against pushing away from the neighbour."""
SWEEP_STEPS = 4
"""Positions along a slide at which the pushed object's path is checked for other objects."""
GROW_ITERATIONS = 64
"""Cap on the region-growing passes that hand edge pixels back to their segments."""


@dataclass(frozen=True)
class Blob:
    """One segmented object in the heightmap (pixel coordinates: x = col, y = row)."""

    label: int
    """Its value in the label image."""
    rows: np.ndarray
    """(n,) rows of its pixels."""
    cols: np.ndarray
    """(n,) columns of its pixels."""
    centroid: tuple[float, float]
    """(row, col) mean of its pixels."""
    top: float
    """Highest point, metres above the belt."""
    grasp_pixel: tuple[int, int]
    """(row, col) of the pixel of its top region nearest that region's centroid."""
    minor_axis: float
    """Angle atan2(d_row, d_col) of the principal axis of least spread, radians."""
    gap_m: float
    """Clearance to the nearest other segment, metres (inf when alone)."""
    neighbour: int
    """Label of the nearest other segment (0 when alone)."""


def _shift(a: np.ndarray, dr: int, dc: int, fill: float) -> np.ndarray:
    """b[r, c] = a[r + dr, c + dc], `fill` where that lies outside the image."""
    out = np.full_like(a, fill)
    h, w = a.shape[:2]
    out[max(-dr, 0) : h - max(dr, 0), max(-dc, 0) : w - max(dc, 0)] = a[
        max(dr, 0) : h - max(-dr, 0), max(dc, 0) : w - max(-dc, 0)
    ]
    return out


def segment(color: np.ndarray, height: np.ndarray, pixel_size: float) -> tuple[np.ndarray, int]:
    """Split the occupied pixels into objects.

    Occupied pixels (height > OCCUPIED_M) that differ from a 4-neighbour by a
    height step or a colour edge are set aside; the rest are labelled into
    4-connected segments; tiny segments are dissolved; then the set-aside pixels
    rejoin the neighbouring segment of most similar height.

    Args:
        color: (H, W, 3) uint8 colour heightmap.
        height: (H, W) float32 heights above the belt, metres.
        pixel_size: Side of one pixel, metres.

    Returns:
        (H, W) int32 labels (0 free, 1..n objects) and n.
    """
    height = np.asarray(height, dtype=np.float32)
    occupied = height > OCCUPIED_M
    rgb = np.asarray(color, dtype=np.float32)
    brightness = rgb.sum(axis=-1)
    chroma = rgb / np.maximum(brightness, 1.0)[..., None]
    edge = np.zeros_like(occupied)
    for dr, dc in ((0, 1), (1, 0)):
        nb_occupied = _shift(occupied, dr, dc, False)
        step = np.abs(height - _shift(height, dr, dc, 0.0)) > EDGE_HEIGHT_M
        hue = np.abs(chroma - _shift(chroma, dr, dc, 0.0)).max(axis=-1) > EDGE_CHROMA
        bright = (brightness > MIN_CHROMA_BRIGHTNESS) & (
            _shift(brightness, dr, dc, 0.0) > MIN_CHROMA_BRIGHTNESS
        )
        boundary = occupied & nb_occupied & (step | (hue & bright))
        edge |= boundary | _shift(boundary, -dr, -dc, False)

    count, labels = cv2.connectedComponents((occupied & ~edge).astype(np.uint8), connectivity=4)
    min_pixels = MIN_SEGMENT_M2 / pixel_size**2
    small = np.bincount(labels.ravel(), minlength=count) < min_pixels
    small[0] = False
    labels[small[labels]] = 0
    labels = _grow(labels.astype(np.int32), occupied, height)

    kept = np.unique(labels[labels > 0])
    relabel = np.zeros(int(labels.max()) + 1, dtype=np.int32)
    relabel[kept] = np.arange(1, kept.size + 1, dtype=np.int32)
    return relabel[labels], int(kept.size)


def _grow(labels: np.ndarray, occupied: np.ndarray, height: np.ndarray) -> np.ndarray:
    """Hand unlabelled occupied pixels to the 4-neighbour segment of most similar height."""
    labels = labels.copy()
    for _ in range(GROW_ITERATIONS):
        todo = occupied & (labels == 0)
        if not todo.any():
            break
        best = np.zeros_like(labels)
        best_diff = np.full(height.shape, np.inf, dtype=np.float32)
        for dr, dc in ((0, 1), (1, 0), (0, -1), (-1, 0)):
            nb = _shift(labels, dr, dc, 0)
            diff = np.abs(height - _shift(height, dr, dc, 0.0))
            better = todo & (nb > 0) & (diff < best_diff)
            best[better] = nb[better]
            best_diff[better] = diff[better]
        if not (best > 0).any():
            break
        labels[best > 0] = best[best > 0]
    return labels


def find_blobs(
    color: np.ndarray, height: np.ndarray, pixel_size: float
) -> tuple[np.ndarray, list[Blob]]:
    """Segment the heightmap and measure every object (see `Blob`).

    Returns:
        (H, W) int32 labels and the blobs, in label order.
    """
    labels, count = segment(color, height, pixel_size)
    occupied = labels > 0
    blobs = []
    for label in range(1, count + 1):
        mine = labels == label
        rows, cols = np.nonzero(mine)
        centroid = (float(rows.mean()), float(cols.mean()))
        heights = height[rows, cols]
        top = float(heights.max())
        in_top = heights >= top - TOP_BAND_M
        top_r, top_c = rows[in_top], cols[in_top]
        nearest = int(np.argmin((top_r - top_r.mean()) ** 2 + (top_c - top_c.mean()) ** 2))
        grasp_pixel = (int(top_r[nearest]), int(top_c[nearest]))

        spread = np.cov(np.stack([cols, rows]).astype(np.float64)) if rows.size > 1 else np.eye(2)
        _, vectors = np.linalg.eigh(np.atleast_2d(spread))
        minor_axis = math.atan2(vectors[1, 0], vectors[0, 0])

        others = occupied & ~mine
        gap_m, neighbour = math.inf, 0
        if others.any():
            distance = cv2.distanceTransform(
                (~others).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE
            )
            closest = int(np.argmin(distance[rows, cols]))
            gap_m = max(float(distance[rows[closest], cols[closest]]) - 1.0, 0.0) * pixel_size
            other_r, other_c = np.nonzero(others)
            which = int(np.argmin((other_r - rows[closest]) ** 2 + (other_c - cols[closest]) ** 2))
            neighbour = int(labels[other_r[which], other_c[which]])
        blobs.append(
            Blob(label, rows, cols, centroid, top, grasp_pixel, minor_axis, gap_m, neighbour)
        )
    return labels, blobs


class HeuristicPolicy(RuledPolicy):
    """Hand-written grasp-or-slide strategy from the heightmaps alone (no learning).

    Strategy:
        1. Segment the objects (`segment`: occupied pixels split at height steps
           and colour edges) and measure each one (`Blob`): top region, principal
           axes, clearance to the nearest other object.
        2. Grasp: try the objects from the most isolated to the most crowded
           (ties: highest first). The grasp point is the centre of the object's
           top region. Rotations are tried from the narrowest projected width
           of the object across the jaw axis (ties: the jaw axis closest to the
           minor principal axis). A rotation is taken when the object fits
           between the open jaws with GRASP_MARGIN_M to spare on each side, and
           both fingers' paths (from the object's edge out to the full opening,
           FINGER_WIDTH_M wide) hold nothing above the fingertips' depth
           (surface at the grasp point minus the grasp depth).
        3. Slide, when no grasp is free: take the most crowded object. A slide
           puts the closed fingertips at the start pixel and moves them 8 cm
           along the push direction, so the start lies just outside the object
           on the side opposite the push. Each push direction (every rotation,
           left and right) is allowed when its start is free belt and the pushed
           object stays in the workspace; it scores by how much it moves the
           object away from its nearest neighbour, minus the occupied fraction of
           the path the object sweeps. Pushing straight away from a pressed-on
           neighbour needs a start between the two, which is blocked, so such
           objects are pushed along the contact, sliding them off each other.
        4. When nothing qualifies, grasp the highest object across its
           narrowest width.

    With `rules` (those of gsctl.agents.rules that apply to candidate lists: the guard),
    the first action of this order that no rule forbids is taken (the first of all when
    they forbid every one).

    Args:
        config: The run's configuration (workspace grid, rotations, grasp depth, slide length).
        rules: evaluation rules with `Rule.candidates` (their `forbids` is asked).
    """

    def __init__(self, config: Config, rules: Sequence[Rule] = ()) -> None:
        self.config = config
        self.rotations = config.model.rotations
        self.pixel_size = config.workspace.pixel_size
        self.rules = list(rules)

    def act(self, obs: Observation, rng: np.random.Generator) -> Decision:
        """The heuristic's action for one observation (deterministic; rng unused)."""
        first = None
        for action in self.candidates(obs):
            if first is None:
                first = action
            if not any(rule.forbids(action) for rule in self.rules):
                return Decision(action, math.nan, explored=False)
        return Decision(first, math.nan, explored=False)

    def candidates(self, obs: Observation) -> Iterator[Action]:
        """The strategy's actions for one observation, most preferred first (never empty)."""
        color, height = obs["color"], np.asarray(obs["height"], dtype=np.float32)
        labels, blobs = find_blobs(color, height, self.pixel_size)
        if not blobs:
            yield Action(GRASP, 0, height.shape[0] // 2, height.shape[1] // 2)
            return

        for blob in sorted(blobs, key=lambda b: (-b.gap_m, -b.top, b.label)):
            for rotation in self._grasp_rotations(blob):
                if self._grasp_is_free(blob, rotation, labels, height):
                    yield Action(GRASP, rotation, *blob.grasp_pixel)

        by_label = {b.label: b for b in blobs}
        for blob in sorted(blobs, key=lambda b: (b.gap_m, b.label)):
            action = self._best_slide(blob, by_label.get(blob.neighbour), labels, height)
            if action is not None:
                yield action

        highest = max(blobs, key=lambda b: b.top)
        yield Action(GRASP, self._grasp_rotations(highest)[0], *highest.grasp_pixel)

    def _grasp_rotations(self, blob: Blob) -> list[int]:
        """Rotation indices, narrowest projected width first (one of each 180-degree pair)."""
        distinct = self.rotations // 2 if self.rotations % 2 == 0 else self.rotations
        keys = []
        for i in range(distinct):
            theta = rotation_yaw_rad(i, self.rotations)
            t = blob.cols * math.cos(theta) + blob.rows * math.sin(theta)
            width_px = float(t.max() - t.min()) + 1.0
            closeness = abs(math.cos(theta - blob.minor_axis))
            keys.append((round(width_px), -closeness, i))
        return [i for *_, i in sorted(keys)]

    def _grasp_is_free(
        self, blob: Blob, rotation: int, labels: np.ndarray, height: np.ndarray
    ) -> bool:
        """The object fits the open jaws at this rotation and neither finger hits anything."""
        theta = rotation_yaw_rad(rotation, self.rotations)
        u = np.array([math.cos(theta), math.sin(theta)])
        pr, pc = blob.grasp_pixel
        t = (blob.cols - pc) * u[0] + (blob.rows - pr) * u[1]
        half_open_px = GRIPPER_MAX_OPENING_M / 2.0 / self.pixel_size
        reach_px = max(float(t.max()), float(-t.min())) + 0.5
        if reach_px > half_open_px - GRASP_MARGIN_M / self.pixel_size:
            return False

        sim = self.config.sim
        fingertips = max(float(height[pr, pc]) - sim.grasp_depth, sim.min_grasp_height)
        limit = fingertips - FINGER_CLEARANCE_M
        outer_px = half_open_px + FINGER_THICKNESS_M / self.pixel_size
        across_px = FINGER_WIDTH_M / 2.0 / self.pixel_size
        across = np.arange(-across_px, across_px + 1e-9, 0.5)
        # Each finger sweeps from the full opening inward to the object's edge.
        for sign, edge_px in ((1.0, float(t.max())), (-1.0, float(-t.min()))):
            along = np.arange(edge_px + 0.5, outer_px + 1e-9, 0.5)
            a, s = np.meshgrid(sign * along, across, indexing="ij")
            cols = np.rint(pc + a * u[0] - s * u[1]).astype(int).ravel()
            rows = np.rint(pr + a * u[1] + s * u[0]).astype(int).ravel()
            inside = (rows >= 0) & (rows < height.shape[0]) & (cols >= 0) & (cols < height.shape[1])
            rows, cols = rows[inside], cols[inside]
            foreign = labels[rows, cols] != blob.label
            if np.any(foreign & (height[rows, cols] > limit)):
                return False
        return True

    def _best_slide(
        self, blob: Blob, neighbour: Blob | None, labels: np.ndarray, height: np.ndarray
    ) -> Action | None:
        """The best-scoring allowed slide of `blob` (see the class docstring), or None."""
        rows_n, cols_n = height.shape
        cr, cc = blob.centroid
        if neighbour is not None:
            away = np.array([cc - neighbour.centroid[1], cr - neighbour.centroid[0]])
        else:
            away = np.array([(cols_n - 1) / 2.0 - cc, (rows_n - 1) / 2.0 - cr])
        norm = float(np.linalg.norm(away))
        away = away / norm if norm > 0 else np.zeros(2)

        slide_px = self.config.sim.slide_length / self.pixel_size
        standoff_px = (PUSH_GAP_M + FINGERTIP_RADIUS_M) / self.pixel_size
        radius_px = FINGERTIP_RADIUS_M / self.pixel_size
        travel_px = slide_px - PUSH_GAP_M / self.pixel_size
        best: tuple[float, Action] | None = None
        seen: set[tuple[float, float]] = set()
        for kind in (RIGHT_SLIDE, LEFT_SLIDE):
            for rotation in range(self.rotations):
                d = np.array(slide_direction(Action(kind, rotation, 0, 0), self.rotations))
                key = (round(float(d[0]), 6), round(float(d[1]), 6))
                if key in seen:
                    continue
                seen.add(key)
                proj = (blob.cols - cc) * d[0] + (blob.rows - cr) * d[1]
                back_px = float(-proj.min()) + 0.5
                sc = cc - (back_px + standoff_px) * d[0]
                sr = cr - (back_px + standoff_px) * d[1]
                start = int(round(sr)), int(round(sc))
                end_c, end_r = cc + travel_px * d[0], cr + travel_px * d[1]
                if not (0 <= start[0] < rows_n and 0 <= start[1] < cols_n):
                    continue
                if not (0 <= end_r <= rows_n - 1 and 0 <= end_c <= cols_n - 1):
                    continue
                if not self._fingertip_free(sr, sc, radius_px, height):
                    continue
                score = float(d @ away) - CROWD_WEIGHT * self._crowding(blob, d, travel_px, labels)
                if best is None or score > best[0] + 1e-9:
                    best = (score, Action(kind, rotation, *start))
        return None if best is None else best[1]

    @staticmethod
    def _fingertip_free(row: float, col: float, radius_px: float, height: np.ndarray) -> bool:
        """No object under the fingertips' footprint at (row, col)."""
        r = int(math.ceil(radius_px))
        rr, cc = np.mgrid[-r : r + 1, -r : r + 1]
        disc = rr**2 + cc**2 <= radius_px**2
        rows = np.rint(row + rr[disc]).astype(int)
        cols = np.rint(col + cc[disc]).astype(int)
        inside = (rows >= 0) & (rows < height.shape[0]) & (cols >= 0) & (cols < height.shape[1])
        return not np.any(height[rows[inside], cols[inside]] > OCCUPIED_M)

    @staticmethod
    def _crowding(blob: Blob, d: np.ndarray, travel_px: float, labels: np.ndarray) -> float:
        """Fraction of the object's swept positions that other objects occupy."""
        hits = total = 0
        for k in range(1, SWEEP_STEPS + 1):
            step = travel_px * k / SWEEP_STEPS
            rows = np.rint(blob.rows + step * d[1]).astype(int)
            cols = np.rint(blob.cols + step * d[0]).astype(int)
            inside = (rows >= 0) & (rows < labels.shape[0]) & (cols >= 0) & (cols < labels.shape[1])
            found = labels[rows[inside], cols[inside]]
            hits += int(np.count_nonzero((found > 0) & (found != blob.label)))
            total += rows.size
        return hits / total if total else 0.0


class RandomPolicy:
    """Uniform kind, uniform rotation, uniform pixel among the occupied ones (all when none).

    Args:
        config: The run's configuration (rotations).
    """

    def __init__(self, config: Config) -> None:
        self.rotations = config.model.rotations

    def start_episode(self) -> None:
        """Nothing to forget: every action is drawn afresh."""

    def record_outcome(self, action: Action, outcome: Outcome) -> None:
        """Outcomes do not change the draw."""

    def act(self, obs: Observation, rng: np.random.Generator) -> Decision:
        """A random action at a random occupied pixel."""
        height = np.asarray(obs["height"])
        rows, cols = np.nonzero(height > OCCUPIED_M)
        if rows.size == 0:
            rows, cols = np.indices(height.shape).reshape(2, -1)
        pick = int(rng.integers(rows.size))
        action = Action(
            int(rng.integers(len(ACTION_NAMES))),
            int(rng.integers(self.rotations)),
            int(rows[pick]),
            int(cols[pick]),
        )
        return Decision(action, math.nan, explored=False)
