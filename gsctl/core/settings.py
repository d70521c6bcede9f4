"""`--set section.field=value`: any configuration field from the command line, typed by
its default and checked against its range or choices.

A command's own options that set a configuration field (`gsctl train --lr 0.01`) are
the same settings under another name: the command turns each into
`("train.lr=0.01", "--lr")`, and every check here names the option the user typed.
Their help texts are the fields' docstrings (`field_doc`), so an option and its field
are described once.
"""

from __future__ import annotations

import ast
import functools
import inspect
import math
import textwrap
from collections.abc import Mapping, Sequence
from dataclasses import fields
from pathlib import Path
from typing import Any

from gsctl.core.config import (
    BACKBONES,
    FEEDS,
    METHODS,
    NULL_TARGETS,
    OBJECT_SETS,
    REPLAY_TARGETS,
    Config,
    ConfigError,
)

SECTIONS: tuple[str, ...] = ("workspace", "sim", "rewards", "model", "train", "eval")
"""The sections of a Config that `--set section.field=value` can name."""

RANGES: dict[str, tuple[float, float]] = {
    "train.gamma": (0.0, 1.0),
    "train.epsilon_start": (0.0, 1.0),
    "train.epsilon_end": (0.0, 1.0),
    "train.packed_fraction": (0.0, 1.0),
    "train.episodes": (1, math.inf),
    "train.epsilon_decay_episodes": (1, math.inf),
    "train.objects": (1, math.inf),
    "train.objects_max": (0, math.inf),
    "train.demo_episodes": (0, math.inf),
    "train.demo_updates": (0, math.inf),
    "train.actors": (0, math.inf),
    "train.updates_per_step": (1, math.inf),
    "train.replay_capacity": (1, math.inf),
    "train.replay_batch": (0, math.inf),
    "train.label_refresh": (0, math.inf),
    "train.checkpoint_every": (0, math.inf),
    "sim.change_area_m2": (0.0, math.inf),
    "sim.change_height_m": (0.0, math.inf),
    "sim.no_change_limit": (1, math.inf),
    "sim.max_actions": (0, math.inf),
    "eval.episodes": (1, math.inf),
}
"""Closed ranges of the numeric fields that have one; `--set` checks them."""

POSITIVE: frozenset[str] = frozenset({"train.lr", "train.huber_delta", "sim.time_step"})
"""Numeric fields that must be above 0."""

CHOICES: dict[str, tuple[str, ...]] = {
    "train.method": METHODS,
    "train.null_target": NULL_TARGETS,
    "train.replay_targets": REPLAY_TARGETS,
    "sim.feed": FEEDS,
    "sim.object_set": OBJECT_SETS,
    "model.backbone": BACKBONES,
}
"""Allowed values of the text fields that have a fixed set; `--set` checks them."""


def _parse_scalar(text: str, default: Any, where: str) -> Any:
    if isinstance(default, bool):
        lowered = text.strip().lower()
        if lowered in ("true", "1", "yes", "on"):
            return True
        if lowered in ("false", "0", "no", "off"):
            return False
        raise ConfigError(f"{where}: expected true or false, got {text!r}")
    if isinstance(default, int):
        try:
            return int(text)
        except ValueError:
            raise ConfigError(f"{where}: expected an integer, got {text!r}") from None
    if isinstance(default, float):
        try:
            value = float(text)
        except ValueError:
            raise ConfigError(f"{where}: expected a number, got {text!r}") from None
        if not math.isfinite(value):
            raise ConfigError(f"{where}: expected a finite number, got {text!r}")
        return value
    return text


def _range_text(low: float, high: float) -> str:
    if high == math.inf:
        return f"at least {low:g}"
    return f"{low:g} to {high:g}"


def parse_setting(text: str, option: str | None = None) -> tuple[str, str, Any]:
    """One `section.field=value` override, typed by the field's default.

    Args:
        text: e.g. "train.gamma=0.3"; a tuple field takes comma-separated items
            ("sim.perspective_eye=0.5,0,0.55").
        option: the command's option that gave it (`--lr`), named by the errors in
            place of `--set section.field`.

    Returns:
        (section, field, value) with value of the field's type.

    Raises:
        ConfigError: no '=', an unknown section or field, a value of the wrong type or
            outside the field's range or choices; the message names the key.
    """
    key, sep, raw = text.partition("=")
    key = key.strip()
    if not sep or "." not in key:
        raise ConfigError(f"--set {text!r}: expected section.field=value, e.g. train.gamma=0.3")
    section, name = key.split(".", 1)
    if section not in SECTIONS:
        raise ConfigError(
            f"--set {key}: unknown section {section!r}; expected one of {', '.join(SECTIONS)}"
        )
    part = getattr(Config(), section)
    known = {f.name for f in fields(part)}
    if name not in known:
        raise ConfigError(f"--set {key}: {section} has no field {name!r}")
    default = getattr(part, name)
    where = option or f"--set {key}"
    if isinstance(default, tuple):
        items = [item for item in raw.split(",") if item.strip()]
        if len(items) != len(default):
            raise ConfigError(
                f"{where}: expected {len(default)} comma-separated values, got {raw!r}"
            )
        value: Any = tuple(_parse_scalar(i, d, where) for i, d in zip(items, default, strict=True))
    else:
        value = _parse_scalar(raw, default, where)
    if key in RANGES:
        low, high = RANGES[key]
        if not low <= value <= high:
            raise ConfigError(f"{where}: expected {_range_text(low, high)}, got {raw!r}")
    if key in POSITIVE and not value > 0:
        raise ConfigError(f"{where}: expected a value above 0, got {raw!r}")
    if key in CHOICES and value not in CHOICES[key]:
        raise ConfigError(f"{where}: expected one of {', '.join(CHOICES[key])}, got {raw!r}")
    return section, name, value


Setting = str | tuple[str, str]
"""A `section.field=value` text, or such a text and the command option that gave it."""


def with_settings(config: Config, settings: Sequence[Setting]) -> Config:
    """`config` with every `section.field=value` of `settings` applied, in order.

    Raises:
        ConfigError: a setting that does not parse (see `parse_setting`).
    """
    sections: dict[str, dict[str, Any]] = {}
    for item in settings:
        text, option = (item, None) if isinstance(item, str) else item
        section, name, value = parse_setting(text, option)
        sections.setdefault(section, {})[name] = value
    return config.with_overrides(**sections) if sections else config


def option_names(settings: Sequence[Setting]) -> dict[str, str]:
    """`section.field` -> the option that set it last, for the settings that came from a
    command's own options."""
    names = {}
    for item in settings:
        if not isinstance(item, str):
            names[item[0].partition("=")[0].strip()] = item[1]
    return names


def check_training(config: Config, names: Mapping[str, str] | None = None) -> None:
    """The checks of a training configuration that involve more than one field.

    Args:
        config: the configuration to train.
        names: `section.field` -> the option a user gave it with (`option_names`); the
            errors name that option, else `--set section.field`.

    Raises:
        ConfigError: objects_max below objects, slide_gain without G&S's slide rewards, a
            pretrained file that does not exist.
    """
    names = dict(names or {})

    def name(key: str) -> str:
        return names.get(key, f"--set {key}")

    t = config.train
    if t.objects_max and t.objects_max < t.objects:
        raise ConfigError(
            f"{name('train.objects_max')}: expected 0 or at least {name('train.objects')} "
            f"({t.objects}), got {t.objects_max}"
        )
    if t.slide_gain and (t.method != "gs" or not t.slide_rewards):
        raise ConfigError(
            f"{name('train.slide_gain')}: a reward of G&S's changing slides (not with "
            f"{name('train.method')} baseline or {name('train.slide_rewards')} false)"
        )
    if t.pretrained and not Path(t.pretrained).is_file():
        raise ConfigError(f"{name('train.pretrained')}: file not found: {t.pretrained}")


@functools.cache
def _docstrings(cls: type) -> dict[str, str]:
    """A dataclass's field docstrings (the string after each field), read from its source."""
    tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    body = tree.body[0].body  # type: ignore[attr-defined]
    docs = {}
    for node, following in zip(body, body[1:], strict=False):
        if (
            isinstance(node, ast.AnnAssign)
            and isinstance(node.target, ast.Name)
            and isinstance(following, ast.Expr)
            and isinstance(following.value, ast.Constant)
            and isinstance(following.value.value, str)
        ):
            docs[node.target.id] = " ".join(following.value.value.split())
    return docs


def field_doc(key: str) -> str:
    """The docstring of configuration field `section.field`, on one line.

    Raises:
        ConfigError: no such field, or a field without a docstring.
    """
    section, _, name = key.partition(".")
    if section not in SECTIONS:
        raise ConfigError(f"{key}: unknown section {section!r}")
    doc = _docstrings(type(getattr(Config(), section))).get(name)
    if doc is None:
        raise ConfigError(f"{key}: no such documented configuration field")
    return doc
