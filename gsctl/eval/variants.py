"""The variants of `gsctl compare`: what each changes of G&S, and the configuration it
trains (or, for the floors, is evaluated) with.

Variants (the paper's section 4 comparisons, two beyond it, and two non-learning floors),
one `REGISTRY` entry each:
    gs                the paper's G&S: the preset with the DenseNet-style trunk of its size
                      (densenet121 for paper, dense_lite for lite and smoke, although lite
                      trains res_lite by default); every variant below changes one thing;
    baseline          train.method = "baseline" (supervised binary classification, Fig. 12);
    resnet            gs with the ResNet-style trunk (resnet101 for paper, res_lite for lite
                      and smoke; Fig. 13);
    no-slide-rewards  slides that change the scene earn nothing (Fig. 14);
    no-pretrained     G&S from scratch, against a gs trained from --pretrained PATH (Fig. 15);
    no-depth          RGB trunk only, no DDD trunk (Fig. 15);
    gs-gain           train.slide_gain: a changing slide earns the rise of the network's best
                      grasp value, clipped to [0, 0.5], not a fixed 0.5 (beyond the paper);
    gs-demo           train.demo_episodes = DEMO_EPISODES: the replay memory starts with the
                      heuristic's episodes, trained on first (beyond the paper);
    heuristic, random the non-learning floors (no training).

A variant takes `section.field=value` settings after its name, each after SETTING_MARK:
`resnet@train.gamma=0.3@train.seed=1`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from gsctl.core.config import Config, ConfigError
from gsctl.core.errors import GsctlError
from gsctl.core.settings import parse_setting, with_settings

DEMO_EPISODES = 20
"""Demonstration episodes of gs-demo: some 300 to 400 heuristic transitions of 10-object
clutter (under a fifth of lite's replay memory), 3 % of lite's 600 training episodes; with
`train.demo_updates` (1000) each is trained on eight to ten times before the first episode."""


@dataclass(frozen=True)
class Variant:
    """One registry entry: what a variant changes of gs."""

    summary: str
    """What it is, in one line."""
    trunk: str = "dense"
    """Trunk family: 'dense' (DENSENET_TRUNKS), 'res' (RESNET_TRUNKS), or '' for a floor
    (the preset's configuration, never trained)."""
    weights: str = "dense"
    """Trunk weights it starts from: 'dense' (`pretrained`), 'res' (`pretrained_resnet`),
    or '' (always from scratch)."""
    train: tuple[tuple[str, Any], ...] = field(default=())
    """TrainConfig fields it sets, (name, value) pairs."""
    model: tuple[tuple[str, Any], ...] = field(default=())
    """ModelConfig fields it sets beyond the trunk, (name, value) pairs."""


REGISTRY: dict[str, Variant] = {
    "gs": Variant("G&S with the DenseNet-style trunk of the preset's size"),
    "baseline": Variant("the supervised baseline (Fig. 12)", train=(("method", "baseline"),)),
    "resnet": Variant("G&S with the ResNet-style trunk (Fig. 13)", trunk="res", weights="res"),
    "no-slide-rewards": Variant(
        "slides that change the scene earn nothing (Fig. 14)", train=(("slide_rewards", False),)
    ),
    "no-pretrained": Variant("G&S from scratch (Fig. 15)", weights=""),
    "no-depth": Variant(
        "RGB trunk only, no DDD trunk, from scratch (Fig. 15)",
        weights="",
        model=(("depth", False),),
    ),
    "gs-gain": Variant(
        "a changing slide earns the rise of the best grasp value, in [0, 0.5]",
        train=(("slide_gain", True),),
    ),
    "gs-demo": Variant(
        f"replay starts with {DEMO_EPISODES} heuristic episodes, trained on first",
        train=(("demo_episodes", DEMO_EPISODES),),
    ),
    "heuristic": Variant("the hand-written heuristic (never trained)", trunk="", weights=""),
    "random": Variant("uniformly random actions (never trained)", trunk="", weights=""),
}
"""Every variant `gsctl compare` knows, in report order."""
VARIANTS: tuple[str, ...] = tuple(REGISTRY)
"""Every variant name, in report order."""
FLOORS: tuple[str, ...] = tuple(name for name, v in REGISTRY.items() if not v.trunk)
"""Variants that do not learn: evaluated with the preset's configuration, never trained."""
PRETRAINED_VARIANTS: tuple[str, ...] = tuple(
    name for name, v in REGISTRY.items() if v.weights == "dense"
)
"""Learned variants that start from `pretrained` when it is given."""
DENSENET_TRUNKS: dict[str, str] = {
    "densenet121": "densenet121",
    "resnet101": "densenet121",
    "dense_lite": "dense_lite",
    "res_lite": "dense_lite",
}
"""The DenseNet-style trunk of each preset trunk's size: the trunk of gs and the ablations."""
RESNET_TRUNKS: dict[str, str] = {
    "densenet121": "resnet101",
    "dense_lite": "res_lite",
    "resnet101": "resnet101",
    "res_lite": "res_lite",
}
"""The ResNet-style trunk of each preset trunk's size: the trunk of the `resnet` variant."""
NO_PRETRAINED_NEEDS = (
    "variant no-pretrained compares against a gs run trained from --pretrained PATH "
    "(ImageNet weights for the trunks); without --pretrained, gs itself trains from scratch. "
    "Pass --pretrained PATH or leave out no-pretrained"
)


class CompareError(GsctlError):
    """Bad compare input (unknown variant, unmatched --from folder, ...); the message names it."""


SETTING_MARK = "@"
"""Separates a variant's name from its settings: `resnet@train.gamma=0.3@train.seed=1`."""


def split_variant(name: str) -> tuple[str, tuple[str, ...]]:
    """A variant name's registry entry and its `section.field=value` settings, in order."""
    base, *settings = name.split(SETTING_MARK)
    return base, tuple(settings)


def is_floor(name: str) -> bool:
    """Whether a variant (with or without settings) is a non-learning floor."""
    return split_variant(name)[0] in FLOORS


def setting_keys(names: Sequence[str]) -> tuple[str, ...]:
    """Every `section.field` that some of the named variants set, sorted."""
    return tuple(
        sorted({text.partition("=")[0] for name in names for text in split_variant(name)[1]})
    )


def signature(config: Config, keys: Sequence[str] = ()) -> tuple[Any, ...]:
    """What tells the variants apart: method, backbone, slide rewards, depth, pretrained,
    slide gain, demonstrations, and the value of every `section.field` in `keys` (the
    fields that the compared variants' settings name)."""
    return (
        config.train.method,
        config.model.backbone,
        config.train.slide_rewards,
        config.model.depth,
        bool(config.train.pretrained),
        config.train.slide_gain,
        config.train.demo_episodes > 0,
        *(getattr(getattr(config, key.split(".")[0]), key.split(".")[1]) for key in keys),
    )


def describe(config: Config) -> str:
    """A run configuration's variant fields, in words (logs, errors, `--plan`)."""
    t = config.train
    fields = {
        "method": t.method,
        "backbone": config.model.backbone,
        "slide_rewards": t.slide_rewards,
        "depth": config.model.depth,
        "pretrained": "yes" if t.pretrained else "no",
        "slide_gain": t.slide_gain,
        "demo_episodes": t.demo_episodes,
    }
    return ", ".join(f"{name} {value}" for name, value in fields.items())


def check_variants(variants: Sequence[str], pretrained: str) -> list[str]:
    """The requested variants, validated.

    Raises:
        CompareError: none given, an unknown or repeated name, or no-pretrained without
            `pretrained`.
    """
    if not variants:
        raise CompareError(f"name at least one variant: {' '.join(VARIANTS)}")
    seen: list[str] = []
    for name in variants:
        base, settings = split_variant(name)
        if base not in VARIANTS:
            raise CompareError(
                f"unknown variant {base!r}; expected some of: {' '.join(VARIANTS)}, each "
                f"optionally with {SETTING_MARK}section.field=value settings"
            )
        for text in settings:
            try:
                parse_setting(text)
            except ConfigError as exc:
                raise CompareError(f"variant {name!r}: {exc}".replace("--set ", "")) from None
        if name in seen:
            raise CompareError(f"variant {name!r} is given twice")
        seen.append(name)
    if any(split_variant(name)[0] == "no-pretrained" for name in seen) and not pretrained:
        raise CompareError(NO_PRETRAINED_NEEDS)
    return seen


def base_config(config: Config, episodes: int | None, seed: int) -> Config:
    """The preset with the compare's seed and (when given) episode budget."""
    train: dict[str, Any] = {"seed": seed}
    if episodes is not None:
        train["episodes"] = episodes
        train["epsilon_decay_episodes"] = episodes
    return config.with_overrides(train=train)


def variant_config(
    variant: str,
    config: Config,
    episodes: int | None,
    seed: int,
    pretrained: str = "",
    pretrained_resnet: str = "",
) -> Config:
    """The configuration a variant trains (or, for the floors, is evaluated) with: the
    preset with the compare's seed and budget, the variant's trunk and its REGISTRY fields.

    Args:
        variant: one of VARIANTS.
        config: the preset.
        episodes: training budget (overrides train.episodes and epsilon_decay_episodes).
        seed: training seed.
        pretrained: trunk state-dict file for the DenseNet-style trunk (PRETRAINED_VARIANTS),
            or empty.
        pretrained_resnet: trunk state-dict file for the ResNet-style trunk (resnet), or empty.

    Raises:
        CompareError: unknown variant, or a preset trunk outside the DenseNet / ResNet pairs.
    """
    name, settings = split_variant(variant)
    entry = REGISTRY.get(name)
    if entry is None:
        raise CompareError(f"unknown variant {name!r}; expected some of: {' '.join(VARIANTS)}")
    base = base_config(config, episodes, seed)
    if not entry.trunk:
        return with_settings(base, settings)
    trunks = RESNET_TRUNKS if entry.trunk == "res" else DENSENET_TRUNKS
    trunk = trunks.get(config.model.backbone)
    if trunk is None:
        raise CompareError(f"{variant}: no counterpart for backbone {config.model.backbone}")
    weights = {"dense": pretrained, "res": pretrained_resnet}.get(entry.weights, "")
    train: dict[str, Any] = {"pretrained": weights, **dict(entry.train)}
    model: dict[str, Any] = {"backbone": trunk, **dict(entry.model)}
    return with_settings(base.with_overrides(train=train, model=model), settings)
