"""`--set section.field=value`: any configuration field from the command line, typed by
its default and checked against its range or choices."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import fields
from typing import Any

from gsctl.core.config import BACKBONES, FEEDS, METHODS, Config, ConfigError

SECTIONS: tuple[str, ...] = ("workspace", "sim", "rewards", "model", "train", "eval")
"""The sections of a Config that `--set section.field=value` can name."""

RANGES: dict[str, tuple[float, float]] = {
    "train.gamma": (0.0, 1.0),
    "train.epsilon_start": (0.0, 1.0),
    "train.epsilon_end": (0.0, 1.0),
    "train.packed_fraction": (0.0, 1.0),
    "sim.change_area_m2": (0.0, math.inf),
    "sim.change_height_m": (0.0, math.inf),
}
"""Closed ranges of the numeric fields that have one; `--set` checks them."""

CHOICES: dict[str, tuple[str, ...]] = {
    "train.method": METHODS,
    "train.null_target": ("bootstrap", "reward"),
    "sim.feed": FEEDS,
    "model.backbone": BACKBONES,
}
"""Allowed values of the text fields that have a fixed set; `--set` checks them."""


def _parse_scalar(text: str, default: Any, key: str) -> Any:
    if isinstance(default, bool):
        lowered = text.strip().lower()
        if lowered in ("true", "1", "yes", "on"):
            return True
        if lowered in ("false", "0", "no", "off"):
            return False
        raise ConfigError(f"--set {key}: expected true or false, got {text!r}")
    if isinstance(default, int):
        try:
            return int(text)
        except ValueError:
            raise ConfigError(f"--set {key}: expected an integer, got {text!r}") from None
    if isinstance(default, float):
        try:
            value = float(text)
        except ValueError:
            raise ConfigError(f"--set {key}: expected a number, got {text!r}") from None
        if not math.isfinite(value):
            raise ConfigError(f"--set {key}: expected a finite number, got {text!r}")
        return value
    return text


def parse_setting(text: str) -> tuple[str, str, Any]:
    """One `section.field=value` override, typed by the field's default.

    Args:
        text: e.g. "train.gamma=0.3"; a tuple field takes comma-separated items
            ("sim.perspective_eye=0.5,0,0.55").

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
    if isinstance(default, tuple):
        items = [item for item in raw.split(",") if item.strip()]
        if len(items) != len(default):
            raise ConfigError(
                f"--set {key}: expected {len(default)} comma-separated values, got {raw!r}"
            )
        value: Any = tuple(_parse_scalar(i, d, key) for i, d in zip(items, default, strict=True))
    else:
        value = _parse_scalar(raw, default, key)
    if key in RANGES:
        low, high = RANGES[key]
        if not low <= value <= high:
            raise ConfigError(f"--set {key}: expected {low:g} to {high:g}, got {raw!r}")
    if key in CHOICES and value not in CHOICES[key]:
        raise ConfigError(f"--set {key}: expected one of {', '.join(CHOICES[key])}, got {raw!r}")
    return section, name, value


def with_settings(config: Config, settings: Sequence[str]) -> Config:
    """`config` with every `section.field=value` of `settings` applied, in order.

    Raises:
        ConfigError: a setting that does not parse (see `parse_setting`).
    """
    sections: dict[str, dict[str, Any]] = {}
    for text in settings:
        section, name, value = parse_setting(text)
        sections.setdefault(section, {})[name] = value
    return config.with_overrides(**sections) if sections else config
