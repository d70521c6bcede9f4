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

from collections.abc import Sequence
from dataclasses import replace

from gsctl.core.config import (
    BACKBONES,
    FEEDS,
    PRESETS,
    Config,
    ConfigError,
    SimConfig,
)
from gsctl.core.settings import Setting, check_training, option_names, with_settings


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
        raise ConfigError(f"--feed: expected one of {', '.join(FEEDS)}, got {feed!r}")
    return config.with_overrides(sim={"feed": feed})


def checked_backbone(name: str) -> str:
    """`name` if it is a known trunk, else ConfigError naming --backbone."""
    if name not in BACKBONES:
        raise ConfigError(
            f"--backbone: unknown backbone {name!r}; expected one of {', '.join(BACKBONES)}"
        )
    return name


def training_config(preset_name: str, settings: Sequence[Setting] = ()) -> Config:
    """The configuration `gsctl train` runs: the preset with the command's settings.

    Args:
        preset_name: one of PRESETS.
        settings: `section.field=value` texts, or (text, option) pairs for those that
            came from the command's own options (`("train.lr=0.01", "--lr")`), applied in
            order (gsctl.core.settings).

    Raises:
        ConfigError: an unknown preset, a setting that does not parse or is out of its
            range, or fields that do not go together (`check_training`); the message
            names the option or the `--set` key.
    """
    config = with_settings(preset(preset_name), settings)
    check_training(config, option_names(settings))
    return config
