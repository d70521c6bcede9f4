"""The work cell under gymnasium's ids: registration and the factory behind them.

`import gsctl` calls `register_envs`, which registers `gsctl/GraspSlide-v0` (training
clutter of the preset's `train.objects` objects) and one id per evaluation density,
`gsctl/GraspSlide-<density>-v0`. Each id names `make_env` by an entry-point string, so
registering imports neither pybullet nor torch; `gymnasium.make` imports the simulator.

    env = gymnasium.make("gsctl/GraspSlide-v0", preset="lite", density="min")

Observation: {"color": (H, W, 3) uint8, "height": (H, W) float32 metres above the belt},
H = W = workspace.pixels. Action: MultiDiscrete([3, R, H, W]), (kind, rotation, row,
col); `step` also takes a `gsctl.core.actions.Action`. See gsctl.sim.env for the episode end.
"""

from __future__ import annotations

from numbers import Integral
from pathlib import Path
from typing import TYPE_CHECKING, Any

from gsctl.core.config import EVAL_DENSITIES, FEEDS, PRESETS, Config, ConfigError, clutter_of
from gsctl.core.presets import preset as preset_config
from gsctl.core.presets import with_feed

if TYPE_CHECKING:
    from gsctl.sim.env import GraspSlideEnv

ENV_ID = "gsctl/GraspSlide-v0"
"""The gymnasium id of the work cell (scene: the preset's training clutter)."""
DENSITY_IDS: dict[str, str] = {d: f"gsctl/GraspSlide-{d}-v0" for d in EVAL_DENSITIES}
"""One gymnasium id per evaluation density: every reset draws a scene of that density."""
ENTRY_POINT = "gsctl.sim.gym_env:make_env"
"""What gymnasium imports and calls to build an environment of these ids."""


def register_envs() -> None:
    """Register ENV_ID and DENSITY_IDS with gymnasium (ids already registered are kept)."""
    from gymnasium.envs.registration import register, registry

    ids = {ENV_ID: {}, **{env_id: {"density": d} for d, env_id in DENSITY_IDS.items()}}
    for env_id, kwargs in ids.items():
        if env_id not in registry:
            # The cell ends its own episodes (terminated / truncated); no step limit on top.
            register(id=env_id, entry_point=ENTRY_POINT, kwargs=kwargs)


def make_env(
    preset: str | None = None,
    *,
    density: str | None = None,
    objects: int | None = None,
    scenario: str | Path | None = None,
    seed: int = 0,
    feed: str | None = None,
    config: Config | None = None,
    render_mode: str | None = None,
) -> GraspSlideEnv:
    """A work-cell environment, as `gymnasium.make` of ENV_ID builds it.

    Args:
        preset: configuration preset, one of gsctl.core.config.PRESETS (default "lite").
        density: scene of every reset given no options: one of EVAL_DENSITIES ("min",
            "medium", "max": random clutter of 6-10, 15-20, 25-30 objects; "complicated": a
            random file of scenarios/complicated/; "packed": a packed grid; "vpg-hard": a
            random one of VPG's test cases; "vpg-random": 30 of VPG's blocks, docs/vpg.md),
            or a density of another object set ("random-min", "daily-max", ...,
            docs/novel.md).
        objects: instead, random clutter of this many objects.
        scenario: instead, this scenario TOML file.
        seed: seed of the resets given no seed.
        feed: "drop" or "belt" (how the objects enter); None keeps the preset's.
        config: a full configuration instead of the preset's (e.g. a loaded policy's).
        render_mode: None or "rgb_array".

    Returns:
        A GraspSlideEnv; `reset(options=...)` still picks another scene.

    Raises:
        ConfigError: an unknown preset or density, two scenes at once, a bad object count,
            a missing scenario file; the message names the argument and the valid values.
    """
    if config is not None and preset is not None:
        raise ConfigError("preset: give a preset or a config, not both")
    if preset is not None and preset not in PRESETS:
        raise ConfigError(
            f"preset: unknown preset {preset!r}; expected one of {', '.join(PRESETS)}"
        )
    if feed is not None and feed not in FEEDS:
        raise ConfigError(f"feed: unknown feed {feed!r}; expected {' or '.join(FEEDS)}")
    options = _scene_options(density, objects, scenario)
    from gsctl.sim.env import GraspSlideEnv  # pybullet, only once an environment is built

    chosen = with_feed(config if config is not None else preset_config(preset or "lite"), feed)
    return GraspSlideEnv(chosen, seed=seed, options=options, render_mode=render_mode)


def _scene_options(
    density: str | None, objects: int | None, scenario: str | Path | None
) -> dict[str, Any]:
    """The reset options of the scene arguments (at most one of them)."""
    given = [k for k, v in (("density", density), ("objects", objects), ("scenario", scenario))
             if v is not None]  # fmt: skip
    if len(given) > 1:
        raise ConfigError(f"{' and '.join(given)}: give at most one scene")
    if density is not None:
        if density not in EVAL_DENSITIES and clutter_of(density) is None:
            raise ConfigError(
                f"density: unknown density {density!r}; expected one of {', '.join(EVAL_DENSITIES)}"
                " or a density of another object set (random-min, ...)"
            )
        return {"density": density}
    if objects is not None:
        if isinstance(objects, bool) or not isinstance(objects, Integral) or objects < 1:
            raise ConfigError(f"objects: expected a whole number of at least 1, got {objects!r}")
        return {"objects": int(objects)}
    if scenario is not None:
        if not Path(scenario).is_file():
            raise ConfigError(f"scenario: file not found: {scenario}")
        return {"scenario": str(scenario)}
    return {}
