"""GraspSlideEnv: the work cell as a gymnasium environment.

Observation: {"color": (H, W, 3) uint8, "height": (H, W) float32 metres above the belt}, the
fused top-down heightmaps of the workspace, H = W = workspace.pixels.
Action: (kind, rotation, row, col), an `Action` or anything indexable the same way;
kind 0 grasp, 1 left_slide, 2 right_slide; rotation i of R is yaw i * 360 / R degrees;
(row, col) is the heightmap pixel p whose 3-D point p' the primitive acts on.

Episode end (docs/method.md): terminated when no object is left in the workspace; truncated after
`sim.no_change_limit` consecutive actions that changed nothing, or at `sim.action_cap(N)`
actions for a clutter of N objects.

Gymnasium: `import gsctl` registers this environment as `gsctl/GraspSlide-v0` (and one id
per density); `gymnasium.make(id, preset=..., density=...)` builds it through
`gsctl.sim.gym_env.make_env` (docs/api.md).

Determinism: every reset rebuilds the world after `resetSimulation`, the clutter comes from
an rng seeded by the reset seed and so do the planner's queries; the same seed and the same
actions give the same heightmaps.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding

from gsctl.core.actions import GRASP, Action, Outcome, pixel_to_xy, reward
from gsctl.core.config import (
    BLOCKS,
    PACKED,
    SCENARIO_SETS,
    VPG_RANDOM,
    Config,
    ConfigError,
    clutter_of,
    rotation_yaw_rad,
)
from gsctl.core.errors import GsctlError
from gsctl.scenes import scenarios
from gsctl.scenes.object_sets import object_set
from gsctl.sim.cell import Cell
from gsctl.sim.primitives import grasp, slide
from gsctl.sim.shapes import ObjectSpec

SEED_SPACE = 2**31 - 1
"""Range of the seeds drawn for unseeded resets."""
FEED_ATTEMPTS = 3
"""Scenes one reset draws before a belt that carries none of them in is an error."""
FEED_STREAM = 13
"""Extra seed word of the draw that replaces a scene the belt failed to carry in."""
MAX_HEIGHT = 1.0
"""Upper bound of the height observation space, metres (far above any pile)."""
KINDS = 3
"""Number of primitives (grasp, left_slide, right_slide)."""


class FeedError(GsctlError):
    """The belt failed to carry a scene into the workspace, attempt after attempt."""


class GraspSlideEnv(gym.Env):
    """The Grasp & Slide work cell (see module docstring).

    Args:
        config: full configuration (workspace, sim, rewards, model.rotations, train).
        seed: seed used when `reset` is called without one.
        options: the scene of a `reset` given no options of its own, in the form of
            `reset`'s options (e.g. {"density": "min"}); None: config.train.objects objects.
        render_mode: None or "rgb_array" (gymnasium's convention; `render` works either way).
    """

    # render_fps: the frame rate of gsctl's episode videos (gsctl.core.plots.VIDEO_FPS).
    metadata = {"render_modes": ["rgb_array"], "render_fps": 2}

    def __init__(
        self,
        config: Config,
        seed: int = 0,
        options: dict[str, Any] | None = None,
        render_mode: str | None = None,
    ) -> None:
        super().__init__()
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ConfigError(
                f"render_mode: unknown mode {render_mode!r}; expected None or "
                + ", ".join(self.metadata["render_modes"])
            )
        self.render_mode = render_mode
        self.config = config
        self.default_options = dict(options or {})
        n = config.workspace.pixels
        self.rotations = config.model.rotations
        self.observation_space = spaces.Dict(
            {
                "color": spaces.Box(0, 255, shape=(n, n, 3), dtype=np.uint8),
                "height": spaces.Box(0.0, MAX_HEIGHT, shape=(n, n), dtype=np.float32),
            }
        )
        self.action_space = spaces.MultiDiscrete([KINDS, self.rotations, n, n])
        # Unseeded resets draw their scene seed from gymnasium's stream, seeded here and
        # again by every seeded reset (as gymnasium's checker expects).
        self._np_random, self._np_random_seed = seeding.np_random(seed)
        self.cell = Cell(config.sim, config.workspace, seed)
        self._objects = 0
        self._actions = 0
        self._no_change = 0
        self._cap = config.sim.action_cap(0)

    # Scenes.

    def _scene(self, rng: np.random.Generator, options: dict[str, Any]) -> list[ObjectSpec]:
        known = {"scenario", "objects", "density", "specs"}
        unknown = set(options) - known
        if unknown:
            raise ValueError(
                f"reset options: unknown {sorted(unknown)}; expected one of {sorted(known)}"
            )
        ws, sim = self.config.workspace, self.config.sim
        if "specs" in options:
            return list(options["specs"])
        if "scenario" in options:
            return list(scenarios.load_scenario(Path(options["scenario"]), ws).objects)
        if options.get("density") == PACKED:
            return scenarios.packed_layout(rng, ws)
        if options.get("density") in (*SCENARIO_SETS, VPG_RANDOM):
            # A drawn file of a scenario set (complicated, vpg-hard), or VPG's clutter.
            return scenarios.category_scene(rng, options["density"], ws, sim)
        chosen = sim.object_set
        if "density" in options:
            # `min` is clutter of blocks, `random-min` of the random set (clutter_category).
            chosen, density = clutter_of(options["density"]) or (BLOCKS, options["density"])
            count = scenarios.density_objects(rng, density)
        else:
            count = int(options.get("objects", self.config.train.objects))
        return scenarios.random_clutter(rng, count, ws, sim, object_set(chosen))

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """Start an episode on a new scene.

        Args:
            seed: scene seed; the same seed gives the same scene, and seeds the stream of
                later unseeded resets. None draws one from that stream (seeded by the
                constructor's seed until a reset gives one).
            options: at most one of {"scenario": path}, {"objects": N}, {"density": name}
                ("min", "medium", "max", "complicated", "packed": see
                scenarios.packed_layout, "vpg-hard", "vpg-random": see docs/vpg.md, or
                a density of another object set, "random-min", ...: docs/novel.md),
                {"specs": [ObjectSpec, ...]};
                none (or {}): the environment's `options`, else a random clutter of
                config.train.objects. Clutter of N objects (or none) is made of
                config.sim.object_set; "min", "medium" and "max" are always blocks.

        Returns:
            (observation, info); info has the same keys as `step`'s, its "reason" empty
            unless a belt feed left objects upstream of the workspace (a jam) and the
            drawn scene was replaced by one drawn from a stream of its seed.

        Raises:
            FeedError: the belt failed to carry a fixed scene (specs, scenario) in, or
                `FEED_ATTEMPTS` drawn scenes in a row.
        """
        super().reset(seed=seed)
        if seed is None:
            seed = int(self.np_random.integers(SEED_SPACE))
        options = dict(options or self.default_options)
        reason = ""
        for attempt in range(FEED_ATTEMPTS):
            specs = self._scene(np.random.default_rng(seed), options)
            self.cell.reset(seed)
            self.cell.load(specs)
            stuck = self.cell.feed_jammed()
            if not stuck:
                break
            # A fixed scene would jam again; a drawn one is drawn anew from a stream of its seed.
            jam = f"belt feed: {stuck} of {len(specs)} objects never reached the workspace"
            if "specs" in options or "scenario" in options or attempt == FEED_ATTEMPTS - 1:
                raise FeedError(f"{jam} (scene seed {seed}, attempt {attempt + 1})")
            redrawn = int(np.random.default_rng([seed, FEED_STREAM]).integers(SEED_SPACE))
            reason = f"{jam} (scene seed {seed}); scene redrawn from seed {redrawn}"
            seed = redrawn
        self.cell.remove_lost()
        self._objects = len(specs)
        self._actions = 0
        self._no_change = 0
        self._cap = self.config.sim.action_cap(self._objects)
        info = self._info(Outcome(kind=GRASP), steps=self.cell.physics_steps)
        info["reason"] = reason  # empty unless the belt failed to carry a scene in
        return self._observation(), info

    # Actions.

    def _parse(self, action: Action | Sequence[int] | np.ndarray) -> Action:
        if not isinstance(action, Action):
            values = [int(v) for v in np.asarray(action).reshape(-1)]
            if len(values) != len(self.action_space.nvec):
                raise ValueError(f"action must be (kind, rotation, row, col), got {values}")
            action = Action(*values)
        n = self.config.workspace.pixels
        bounds = (KINDS, self.rotations, n, n)
        fields = (action.kind, action.rotation, action.row, action.col)
        if any(not 0 <= v < b for v, b in zip(fields, bounds, strict=True)):
            raise ValueError(f"action {fields} outside (kind, rotation, row, col) < {bounds}")
        return action

    def action_point(self, action: Action) -> tuple[np.ndarray, float]:
        """World point p' (3,) of the action's pixel and its yaw (radians)."""
        ws = self.config.workspace
        x, y = pixel_to_xy(action.row, action.col, ws)
        _, height = self.cell.observe()
        z = float(height[action.row, action.col])
        return self.cell.to_world(x, y, z), rotation_yaw_rad(action.rotation, self.rotations)

    def step(
        self, action: Action | Sequence[int] | np.ndarray
    ) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        """Run one primitive.

        Returns:
            (observation, reward, terminated, truncated, info). info: grasped, placed,
            dropped, changed (bools), reason (str), lost (objects that left the workspace
            during this action; the action then fails), objects (at reset), objects_left,
            objects_removed (lost outside the workspace this episode), placed_total,
            sim_seconds and physics_steps (this action), action_cap, and target (the kind
            of object under the action's pixel before it ran; empty over the belt).
        """
        action = self._parse(action)
        point, yaw = self.action_point(action)
        target = self.cell.object_under(*pixel_to_xy(action.row, action.col, self.config.workspace))
        steps_before = self.cell.physics_steps
        if action.kind == GRASP:
            outcome = grasp(self.cell, point, yaw)
        else:
            outcome = slide(self.cell, point, yaw, action.kind)
        lost_before = self.cell.lost_total
        self.cell.remove_lost()
        lost = self.cell.lost_total - lost_before
        if lost:
            left = f"{lost} object{'s' if lost > 1 else ''} left the workspace"
            outcome = replace(
                outcome, lost=lost, reason="; ".join(r for r in (outcome.reason, left) if r)
            )
        obs = self._observation()
        self._actions += 1
        self._no_change = 0 if outcome.changed else self._no_change + 1
        value = reward(outcome, self.config.rewards, self.config.train.slide_rewards)
        terminated = not self.cell.objects()
        truncated = not terminated and (
            self._no_change >= self.config.sim.no_change_limit or self._actions >= self._cap
        )
        info = self._info(outcome, steps=self.cell.physics_steps - steps_before)
        info["target"] = target
        return obs, value, terminated, truncated, info

    def _observation(self) -> dict[str, np.ndarray]:
        # Copies: the cell caches its heightmaps until physics moves, and a caller may keep
        # or change the arrays it was given.
        color, height = self.cell.observe()
        return {"color": color.copy(), "height": height.copy()}

    def _info(self, outcome: Outcome, steps: int) -> dict[str, Any]:
        return {
            "grasped": outcome.grasped,
            "placed": outcome.placed,
            "dropped": outcome.dropped,
            "changed": outcome.changed,
            "reason": outcome.reason,
            "lost": outcome.lost,
            "objects": self._objects,
            "objects_left": len(self.cell.objects()),
            "objects_removed": self.cell.lost_total,
            "placed_total": self.cell.placed_total,
            "sim_seconds": steps * self.config.sim.time_step,
            "physics_steps": steps,
            "action_cap": self._cap,
        }

    # Pictures.

    def render(self) -> np.ndarray:
        """The overview camera's view (`render_frame`), (360, 480, 3) uint8."""
        return self.render_frame()

    def render_frame(self, width: int = 480, height: int = 360) -> np.ndarray:
        """Overview of the cell (robot, belt, basket) for videos: (height, width, 3) uint8."""
        return self.cell.sensor.overview_image(width, height)

    def set_frame_hook(self, hook: Callable[[], None] | None) -> None:
        """Call `hook()` every `sim.video_frame_steps` simulated physics steps (None: stop)."""
        self.cell.frame_hook = hook

    def close(self) -> None:
        """Release the PyBullet client."""
        self.cell.close()
