"""Rendered heightmaps of single objects, labelled, for pretraining the CPU trunks.

`gsctl pretrain` (gsctl.train.pretrain) trains a trunk on these samples. Each sample is one of
the 10 built-in shapes dropped alone into the environment's own work cell (belt, rail,
basket, robot at home) at a random place, yaw, drop height and colour, left to come to
rest, and seen by the environment's own sensors (`Cell.observe`: ray-cast heights fused
with the perspective camera, colour from the orthographic render), so the inputs are
exactly what an episode's heightmaps are made of. Its two labels come from the
simulator, not from the sensor:

    shape:  the index of the shape in SHAPE_NAMES (10 classes);
    height: the top of the object's bounding box above the belt at rest, metres (a
            pillar that toppled on landing is 5 cm high, not 10).

Randomness: sample i of a split is drawn from `np.random.default_rng([seed, split, i])`,
so the training and held-out splits never share a draw, and the first k samples of a
split are the same whatever the split's size. The objects are always dropped (never fed
in on the belt), from 5 mm up to `sim.drop_height`, upright at a uniform yaw, anywhere
random clutter may land (`sim.clutter_region`), in a colour drawn as random clutter's
are (uniform hue, the clutter's saturation and brightness ranges). The renderer's light
is the sensor's fixed one, as in every episode, so it is not varied.

Pure numpy and PyBullet: nothing here imports torch.
"""

from __future__ import annotations

import colorsys
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from gsctl.core.config import Config
from gsctl.scenes.scenarios import CLUTTER_SATURATION, CLUTTER_VALUE
from gsctl.scenes.shape_geometry import SHAPE_NAMES, SHAPES, ObjectSpec
from gsctl.sim.cell import Cell

SPLITS: dict[str, int] = {"train": 0, "heldout": 1}
"""Split name -> the seed word that keeps its draws apart from the other split's."""
DROP_MIN_M = 0.005
"""Lowest drop height of a sample's object above the belt, metres."""
MAX_DRAWS = 20
"""Poses drawn for one sample before giving up (an object that lands outside the
workspace is drawn again; in practice the first draw lands)."""


@dataclass(frozen=True)
class PretrainSamples:
    """Labelled heightmaps, N samples of H x W pixels (H = W = workspace.pixels)."""

    color: np.ndarray
    """(N, H, W, 3) uint8 colour heightmaps."""
    height: np.ndarray
    """(N, H, W) float32 height heightmaps, metres above the belt."""
    shape: np.ndarray
    """(N,) int64 shape labels, indices into SHAPE_NAMES."""
    object_height: np.ndarray
    """(N,) float32 object heights above the belt at rest, metres."""

    def __len__(self) -> int:
        return int(self.shape.shape[0])


def sample_spec(rng: np.random.Generator, config: Config) -> ObjectSpec:
    """One random object as a pretraining sample drops it (see the module docstring).

    Args:
        rng: the sample's own random stream.
        config: workspace and sim settings (clutter region, drop height).
    """
    ws, sim = config.workspace, config.sim
    shape = SHAPE_NAMES[int(rng.integers(len(SHAPE_NAMES)))]
    yaw = float(rng.uniform(0.0, 360.0))
    radius = math.hypot(*SHAPES[shape].footprint) / 2.0
    limit = max(0.0, min(sim.clutter_region * ws.half, ws.half - radius))
    x, y = (float(v) for v in rng.uniform(-limit, limit, size=2))
    z = float(rng.uniform(DROP_MIN_M, max(DROP_MIN_M, sim.drop_height)))
    r, g, b = colorsys.hsv_to_rgb(
        float(rng.random()),
        float(rng.uniform(*CLUTTER_SATURATION)),
        float(rng.uniform(*CLUTTER_VALUE)),
    )
    return ObjectSpec(shape=shape, position=(x, y, z), yaw=yaw, color=(r, g, b))


def render_samples(
    config: Config,
    count: int,
    seed: int,
    split: str,
    progress: Callable[[int], None] | None = None,
) -> PretrainSamples:
    """Render `count` labelled samples of one split in a work cell of `config`.

    Args:
        config: the preset whose workspace grid and sensors the samples use.
        count: number of samples (>= 0).
        seed: seed of the data set.
        split: a key of SPLITS.
        progress: called with the number of samples done after each one.

    Raises:
        ValueError: an unknown split, a negative count, or an object that never lands in
            the workspace.
    """
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; expected one of {', '.join(SPLITS)}")
    if count < 0:
        raise ValueError(f"sample count must be >= 0, got {count}")
    # Dropped straight in: the belt ride would only cost simulated time per sample.
    config = config.with_overrides(sim={"feed": "drop", "gui": False})
    n = config.workspace.pixels
    color = np.zeros((count, n, n, 3), dtype=np.uint8)
    height = np.zeros((count, n, n), dtype=np.float32)
    shape = np.zeros(count, dtype=np.int64)
    top = np.zeros(count, dtype=np.float32)
    with Cell(config.sim, config.workspace, seed) as cell:
        for i in range(count):
            rng = np.random.default_rng([seed, SPLITS[split], i])
            for _ in range(MAX_DRAWS):
                spec = sample_spec(rng, config)
                (body,) = cell.load([spec])
                if cell.in_workspace(body):
                    break
                cell.remove(body)
            else:
                raise ValueError(f"sample {i} of {split}: no drawn object landed in the workspace")
            c, h = cell.observe()
            color[i], height[i] = c, h
            shape[i] = SHAPE_NAMES.index(spec.shape)
            top[i] = cell.max_object_height()
            cell.remove(body)
            if progress is not None:
                progress(i + 1)
    return PretrainSamples(color=color, height=height, shape=shape, object_height=top)
