"""The three presets, and the configurations the commands build from them.

Presets:
    paper: the paper's configuration (224x224 at 2 mm, 16 rotations, DenseNet-121
        trunks, SGD 1e-2 / momentum 0.9 / weight decay 1e-3, epsilon 0.3 -> 0.1,
        3000 episodes). Meant for a GPU.
    lite: the same method sized to learn on 2 CPU cores (see `lite()` for each
        choice and why).
    smoke: tiny; for tests and CI.

`training_config` is the preset with `gsctl train`'s options, `with_feed` and
`checked_backbone` the checks of the options several commands share.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any

from gsctl.core.config import (
    BACKBONES,
    FEEDS,
    METHODS,
    PRESETS,
    Config,
    ConfigError,
    SimConfig,
)


def paper() -> Config:
    """The paper's configuration (sections 3.1-3.2), objects fed in on the belt; meant for
    a GPU."""
    return Config(preset="paper", sim=SimConfig(feed="belt"))


def lite() -> Config:
    """The CPU configuration: the same method, sized to learn on 2 cores in hours.

    Differences from `paper`, each for CPU speed:
        - heightmap 112 x 112 at 4 mm over the same 0.448 m workspace: a 5 cm cube
          still spans 12 pixels, and each decision costs a quarter of the pixels;
        - 8 rotations (45 degrees) instead of 16, as in the paper's own 8-rotation
          experiment; a parallel-jaw grasp is symmetric under 180 degrees, so grasp
          yaw still has 4 distinct settings plus the slides' 8 directions;
        - small residual trunks (`res_lite`, width 16, output stride 8, 151k parameters
          each) instead of DenseNet-121. Against the DenseNet-style `dense_lite` (149k),
          measured side by side with `gsctl bench --preset lite [--backbone dense_lite]`
          (2 threads, medians of 5): one decision (3 FCNs x 8 rotations) 91 against
          157 ms, one training step 275 against 461 ms. Trained side by side (seed 0, 395
          episodes each), the residual trunks also learned more: training success 0.520
          against 0.392 over episodes 345-394, and greedy success on min clutter 0.723
          against 0.245 (20 episodes, seed 1000). `gsctl compare` keeps the paper's
          naming: its gs variant uses `dense_lite`, its resnet variant `res_lite`;
        - no memory-efficient recomputation (it applies to DenseNet-style trunks only; on
          `dense_lite` a training step saves about 22 MB of activations, 16 MB with it,
          and recomputing made the step about 35% slower, 46 vs 33 ms);
        - fewer episodes (600), with epsilon decaying over them;
        - lr 1e-3 instead of 1e-2, for small trunks trained from scratch on batches of 3
          samples. Measured from the same episode-231 weights over the same training
          scenes (seed 0): lr 1e-2 placed fewer objects per action in 17 of 22 paired
          episodes (training success 0.152 against 0.268), and lr 3e-4 did no better
          over 112 paired episodes (0.347 against 0.363, difference 0.016 +- 0.017 s.e.);
        - objects dropped over the workspace (`sim.feed = "drop"`) instead of carried in on
          the belt: a reset skips the ride along the belt (`--feed belt` trains and
          evaluates the paper's way);
        - a replay memory of 2000 transitions (about 60 KB each at 112 px), so that the
          memory saved beside every episode's checkpoint stays near 120 MB.
    """
    base = paper()
    return replace(
        base,
        preset="lite",
        workspace=replace(base.workspace, pixels=112),
        sim=replace(base.sim, feed="drop"),
        model=replace(
            base.model, backbone="res_lite", rotations=8, width=16, memory_efficient=False
        ),
        train=replace(
            base.train, episodes=600, epsilon_decay_episodes=600, lr=1e-3, replay_capacity=2000
        ),
    )


def smoke() -> Config:
    """Tiny configuration for tests and CI: coarse grid, 4 rotations, tiny trunks, 3 objects,
    episodes of at most 4 actions, straight-line planning."""
    base = lite()
    return replace(
        base,
        preset="smoke",
        workspace=replace(base.workspace, pixels=32),
        sim=replace(
            base.sim, planner="straight", settle_steps=120, planning_time=0.2, max_actions=4
        ),
        model=replace(base.model, backbone="dense_lite", rotations=4, width=4, head_channels=8),
        train=replace(
            base.train,
            episodes=2,
            objects=3,
            epsilon_decay_episodes=2,
            replay_batch=1,
            checkpoint_every=1,
        ),
        eval=replace(base.eval, episodes=1),
    )


_PRESET_BUILDERS = {"paper": paper, "lite": lite, "smoke": smoke}


def preset(name: str) -> Config:
    """The named preset; unknown names raise ConfigError listing the valid ones."""
    try:
        return _PRESET_BUILDERS[name]()
    except KeyError:
        raise ConfigError(
            f"--preset: unknown preset {name!r}; expected one of {', '.join(PRESETS)}"
        ) from None


def with_feed(config: Config, feed: str | None) -> Config:
    """`config` with `sim.feed` set to `feed` (None keeps it); an unknown feed raises
    ConfigError naming --feed."""
    if feed is None:
        return config
    if feed not in FEEDS:
        raise ConfigError(f"--feed: unknown feed {feed!r}; expected {' or '.join(FEEDS)}")
    return config.with_overrides(sim={"feed": feed})


def checked_backbone(name: str) -> str:
    """`name` if it is a known trunk, else ConfigError naming --backbone."""
    if name not in BACKBONES:
        raise ConfigError(
            f"--backbone: unknown backbone {name!r}; expected one of {', '.join(BACKBONES)}"
        )
    return name


def training_config(
    preset_name: str,
    *,
    method: str = "gs",
    seed: int = 0,
    device: str = "auto",
    backbone: str | None = None,
    episodes: int | None = None,
    objects: int | None = None,
    objects_max: int | None = None,
    packed_fraction: float | None = None,
    lr: float | None = None,
    slide_rewards: bool = True,
    slide_gain: bool = False,
    demo_episodes: int = 0,
    demo_updates: int | None = None,
    depth: bool = True,
    pretrained: str = "",
    double_q: bool = False,
    init: str = "",
    gui: bool = False,
    actors: int = 0,
    updates_per_step: int = 1,
    actor_bootstrap: bool = True,
    feed: str | None = None,
) -> Config:
    """The configuration `gsctl train` runs: the preset with the command's options.

    An option left at None keeps the preset's value; `episodes` also sets the epsilon
    decay to the whole run.

    Raises:
        ConfigError: a value outside its range, named by its option.
    """
    config = preset(preset_name)
    if method not in METHODS:
        raise ConfigError(f"--method: unknown method {method!r}; expected {' or '.join(METHODS)}")
    if actors < 0:
        raise ConfigError(f"--actors: expected 0 (sequential) or more, got {actors}")
    if updates_per_step < 1:
        raise ConfigError(f"--updates-per-step: expected at least 1, got {updates_per_step}")
    train: dict[str, Any] = {
        "method": method,
        "seed": seed,
        "device": device,
        "actors": actors,
        "updates_per_step": updates_per_step,
        "actor_bootstrap": actor_bootstrap,
    }
    model: dict[str, Any] = {}
    if episodes is not None:
        train["episodes"] = episodes
        train["epsilon_decay_episodes"] = episodes
    if objects is not None:
        train["objects"] = objects
    if objects_max is not None:
        low = objects if objects is not None else config.train.objects
        if objects_max < low:
            raise ConfigError(
                f"--objects-max: expected at least --objects ({low}), got {objects_max}"
            )
        train["objects_max"] = objects_max
    if packed_fraction is not None:
        if not 0.0 <= packed_fraction <= 1.0:
            raise ConfigError(f"--packed-fraction: expected 0 to 1, got {packed_fraction}")
        train["packed_fraction"] = packed_fraction
    if lr is not None:
        if not lr > 0:
            raise ConfigError(f"--lr: expected a learning rate above 0, got {lr}")
        train["lr"] = lr
    if not slide_rewards:
        train["slide_rewards"] = False
    if slide_gain:
        if method != "gs" or not slide_rewards:
            raise ConfigError(
                "--slide-gain: a reward of G&S's changing slides (not with --method baseline "
                "or --no-slide-rewards)"
            )
        train["slide_gain"] = True
    if demo_episodes < 0:
        raise ConfigError(f"--demo-episodes: expected 0 (none) or more, got {demo_episodes}")
    if demo_episodes:
        train["demo_episodes"] = demo_episodes
    if demo_updates is not None:
        if demo_updates < 0:
            raise ConfigError(f"--demo-updates: expected 0 or more, got {demo_updates}")
        train["demo_updates"] = demo_updates
    if double_q:
        train["double_q"] = True
    if pretrained:
        if not Path(pretrained).is_file():
            raise ConfigError(f"--pretrained: file not found: {pretrained}")
        train["pretrained"] = pretrained
    if init:
        train["init"] = init
    if backbone is not None:
        model["backbone"] = checked_backbone(backbone)
    if not depth:
        model["depth"] = False
    config = with_feed(config.with_overrides(train=train, model=model), feed)
    return config.with_overrides(sim={"gui": True}) if gui else config
