"""Evaluation rules: small objects that mask or choose over a greedy policy's Q maps.

The paper's greedy policy is Eq. 3, the argmax over all 3 x R pixel-wise maps. gsctl adds
rules of its own on top of it for evaluation (never for training). Each rule is one
class with one job; a policy holds an ordered list of them and, at every decision:

    1. applies every *mask* rule in turn (actions it rules out get -inf), then
    2. asks every *choice* rule in turn for an action; the first answer is taken,
       and when none answers, Eq. 3 over the masked maps is.

The order is fixed by `REGISTRY` (masks first, then choices), whatever the order a user
names them in. Every rule sees each executed action's outcome (`observe`) and forgets at
the start of an episode (`reset`).

A rule set is written as a spec string (`parse_rules`): comma-separated items, each a
named set (`paper`: no rule, the paper's own Eq. 3; `gsctl`: the five rules with the
values chosen on validation scenes, written out in `NAMED_SETS`), a rule name with an
optional `=value`, or `-name` to drop a rule named before. `RuleSet.spec` is the
canonical form that CSV rows, run.json and checkpoints carry: every rule with its value,
so a stored set never changes meaning. docs/rules.md lists the rules and how each was
chosen.

Adding a rule: one subclass of `Rule`, one entry in `REGISTRY`, one test.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from functools import partial
from typing import ClassVar

import numpy as np

from gsctl.agents.clearance import mask_blocked_grasps, open_jaw_clearance
from gsctl.agents.policy import Observation, best_slide, greedy_with_margin
from gsctl.core.actions import GRASP, Action, Outcome
from gsctl.core.config import Config, ConfigError

PAPER = "paper"
"""The named rule set of the paper's plain Eq. 3: no rule at all."""


@dataclass(frozen=True)
class RuleContext:
    """What a rule needs to know about the cell and the Q maps' grid."""

    rotations: int
    """R, the number of rotations of the Q maps."""
    pixel_size: float
    """Side of one heightmap pixel, metres."""
    config: Config
    """The whole configuration (the clearance rule reads the grasp's geometry from `sim`)."""

    @staticmethod
    def of(config: Config) -> RuleContext:
        """The context of a configuration's grid."""
        return RuleContext(config.model.rotations, config.workspace.pixel_size, config)


class Rule:
    """Base class of evaluation rules; every hook does nothing by default.

    Class attributes:
        name: the rule's name in a spec string.
        summary: one line on what it does, for `gsctl rules`.
        default: its value when the spec names it without one (None: it takes no value).
        candidates: whether it also applies to a policy that ranks a list of candidate
            actions instead of Q maps (the heuristic), through `forbids`.
    """

    name: ClassVar[str] = ""
    summary: ClassVar[str] = ""
    default: ClassVar[float | int | None] = None
    candidates: ClassVar[bool] = False

    def __init__(self, value: float | int | None, context: RuleContext) -> None:
        self.value = value
        self.context = context

    @staticmethod
    def check(value: float | int) -> str | None:
        """Why `value` is not allowed (None when it is); subclasses with a value override."""
        return None

    def reset(self) -> None:
        """A new episode starts: forget what was seen."""

    def observe(self, action: Action, outcome: Outcome) -> None:
        """See the outcome of an executed action."""

    def mask(self, q: np.ndarray, obs: Observation) -> np.ndarray:
        """(3, R, H, W) maps with ruled-out actions at -inf (`q` itself when none is)."""
        return q

    def choose(self, q: np.ndarray) -> tuple[Action, float] | None:
        """An action and its value chosen over the masked maps, or None to pass."""
        return None

    def forbids(self, action: Action) -> bool:
        """Whether a candidate action is ruled out (candidate-list policies)."""
        return False


class ActionMemory:
    """Actions remembered on the current scene, with the positions they rule out.

    An action rules out every position of the same kind and rotation within `radius_px`
    pixels; a grasp also at the opposite rotation (the same jaw pose).

    Args:
        rotations: R, the number of rotations of the Q maps.
        radius_px: radius of the ruled-out disc around each remembered action, pixels.
    """

    def __init__(self, rotations: int, radius_px: float) -> None:
        self.rotations = rotations
        self.radius_px = radius_px
        self.actions: list[Action] = []

    def clear(self) -> None:
        """Forget every action."""
        self.actions.clear()

    def add(self, action: Action) -> None:
        """Remember an action."""
        self.actions.append(action)

    def _rotations_of(self, action: Action) -> set[int]:
        same = {action.rotation}
        if action.kind == GRASP and self.rotations % 2 == 0:
            same.add((action.rotation + self.rotations // 2) % self.rotations)
        return same

    def forbids(self, action: Action) -> bool:
        """Whether `action` is ruled out by a remembered one."""
        for done in self.actions:
            if action.kind != done.kind or action.rotation not in self._rotations_of(done):
                continue
            if (action.row - done.row) ** 2 + (action.col - done.col) ** 2 <= self.radius_px**2:
                return True
        return False

    def mask(self, q: np.ndarray) -> np.ndarray:
        """(3, R, H, W) Q maps with the ruled-out actions at -inf (a copy; `q` itself when
        nothing is ruled out, or when everything would be)."""
        if not self.actions:
            return q
        rows, cols = np.ogrid[: q.shape[2], : q.shape[3]]
        masked = q.copy()
        for done in self.actions:
            disc = (rows - done.row) ** 2 + (cols - done.col) ** 2 <= self.radius_px**2
            for rotation in self._rotations_of(done):
                masked[done.kind, rotation][disc] = -np.inf
        return masked if np.isfinite(masked).any() else q


def _positive(value: float | int) -> str | None:
    return None if value > 0 else "expected a value above 0"


class MemoryRule(Rule):
    """A rule that remembers actions on the current scene and rules them out, with the
    positions around them (`ActionMemory`); its value is that radius, metres.

    Subclasses say which outcome adds an action to the memory and which clears it
    (`remembers`).
    """

    check = staticmethod(_positive)

    def __init__(self, value: float | int | None, context: RuleContext) -> None:
        super().__init__(value, context)
        self.memory = ActionMemory(context.rotations, float(value) / context.pixel_size)

    def remembers(self, action: Action, outcome: Outcome) -> bool:
        """Whether `action` joins the memory (True) or the memory is cleared (False)."""
        raise NotImplementedError

    def reset(self) -> None:
        self.memory.clear()

    def observe(self, action: Action, outcome: Outcome) -> None:
        if self.remembers(action, outcome):
            self.memory.add(action)
        else:
            self.memory.clear()

    def mask(self, q: np.ndarray, obs: Observation) -> np.ndarray:
        return self.memory.mask(q)


class Guard(MemoryRule):
    """No action that changed nothing is repeated until the scene changes.

    A greedy policy is deterministic: after an action that changed nothing it sees the
    same heightmap and would choose the same action until the episode is cut off. The
    value is the radius, metres, of the positions ruled out around each such action.
    """

    name = "guard"
    summary = "skip an action that changed nothing (and its neighbours) until the scene changes"
    default = 0.02
    candidates = True

    def remembers(self, action: Action, outcome: Outcome) -> bool:
        # Any change of the scene makes every action worth trying again.
        return not outcome.changed

    def forbids(self, action: Action) -> bool:
        return self.memory.forbids(action)


class GraspClearance(Rule):
    """No grasp where an open finger would come down onto something.

    Uses `gsctl.agents.clearance.open_jaw_clearance` on the observed heightmap.
    """

    name = "grasp-clearance"
    summary = "never grasp where an open finger would land on something (heightmap geometry)"

    def __init__(self, value: float | int | None, context: RuleContext) -> None:
        super().__init__(value, context)
        self.clear = partial(
            open_jaw_clearance,
            rotations=context.rotations,
            pixel_size=context.pixel_size,
            sim=context.config.sim,
        )

    def mask(self, q: np.ndarray, obs: Observation) -> np.ndarray:
        return mask_blocked_grasps(q, self.clear(obs["height"]))


class AvoidFailedGrasps(MemoryRule):
    """No grasp that placed nothing is repeated until a grasp places or a slide runs.

    A failed grasp usually nudges its object, so the guard sees a new scene and would let
    the same grasp be tried again. The value is the radius, metres, as for the guard.
    """

    name = "avoid-failed-grasps"
    summary = "do not repeat a grasp that placed nothing until a grasp places or a slide runs"
    default = 0.02

    def remembers(self, action: Action, outcome: Outcome) -> bool:
        return action.kind == GRASP and not outcome.placed


class SlideAfterFailedGrasps(Rule):
    """After K grasps in a row that lifted nothing, the best slide, whatever the grasps'
    values. Any other action starts the count again."""

    name = "slide-after-failed-grasps"
    summary = "take the best slide after K grasps in a row that lifted nothing"
    default = 3
    check = staticmethod(_positive)

    def __init__(self, value: float | int | None, context: RuleContext) -> None:
        super().__init__(value, context)
        self.failed = 0

    def reset(self) -> None:
        self.failed = 0

    def observe(self, action: Action, outcome: Outcome) -> None:
        self.failed = self.failed + 1 if action.kind == GRASP and not outcome.grasped else 0

    def choose(self, q: np.ndarray) -> tuple[Action, float] | None:
        return best_slide(q) if self.failed >= int(self.value) else None


class SlideMargin(Rule):
    """The best grasp unless the best slide beats it by more than the margin (Q units).

    A grasp that succeeds places an object at once, a slide only prepares one; where a
    small network's noisy values are close, the grasp is the better bet.
    """

    name = "slide-margin"
    summary = "slide only when the best slide's Q beats the best grasp's by more than Q"
    default = 0.1

    @staticmethod
    def check(value: float | int) -> str | None:
        return None if value >= 0 else "expected a value of at least 0"

    def choose(self, q: np.ndarray) -> tuple[Action, float] | None:
        return greedy_with_margin(q, float(self.value))


REGISTRY: tuple[type[Rule], ...] = (
    Guard,
    GraspClearance,
    AvoidFailedGrasps,
    SlideAfterFailedGrasps,
    SlideMargin,
)
"""Every rule, in the order a policy applies them (masks first, then choices)."""

_BY_NAME: dict[str, type[Rule]] = {rule.name: rule for rule in REGISTRY}

NAMED_SETS: dict[str, tuple[tuple[str, float | int | None], ...]] = {
    PAPER: (),
    "gsctl": (
        ("guard", 0.02),
        ("grasp-clearance", None),
        ("avoid-failed-grasps", 0.02),
        ("slide-after-failed-grasps", 3),
        ("slide-margin", 0.1),
    ),
}
"""Named rule sets: the paper's Eq. 3, and the five rules at the values chosen on
validation scenes (docs/rules.md). Written out rather than derived from `REGISTRY`, so
that a rule added later, or a default changed, leaves what `gsctl` means as it was: a
policy shipped with `gsctl` is evaluated as it was measured."""


def _format_value(value: float | int | None) -> str:
    if value is None:
        return ""
    if isinstance(value, int):
        return str(value)
    return f"{value:g}"


def _parse_value(rule: type[Rule], text: str, where: str) -> float | int | None:
    if rule.default is None:
        raise ConfigError(f"{where}: rule {rule.name!r} takes no value, got {text!r}")
    kind = int if isinstance(rule.default, int) else float
    try:
        value = kind(text)
    except ValueError:
        expected = "an integer" if kind is int else "a number"
        raise ConfigError(f"{where}: {rule.name}={text}: expected {expected}") from None
    if isinstance(value, float) and not math.isfinite(value):
        raise ConfigError(f"{where}: {rule.name}={text}: expected a finite number")
    problem = rule.check(value)
    if problem is not None:
        raise ConfigError(f"{where}: {rule.name}={text}: {problem}")
    return value


@dataclass(frozen=True)
class RuleSet:
    """A parsed rule set: (name, value) pairs in `REGISTRY` order."""

    items: tuple[tuple[str, float | int | None], ...]
    """The rules and their values, in the order they are applied."""

    @property
    def spec(self) -> str:
        """The canonical spec, what CSV rows, run.json and checkpoints store: every rule in
        application order with its value written out (`guard=0.02,grasp-clearance,...`),
        so that it means the same whatever defaults or named sets a later gsctl has;
        `paper` when empty."""
        if not self.items:
            return PAPER
        parts = []
        for name, value in self.items:
            parts.append(name if value is None else f"{name}={_format_value(value)}")
        return ",".join(parts)

    @property
    def name(self) -> str:
        """How tables print the set: a named set's name when it is one, else `spec`."""
        for set_name, items in NAMED_SETS.items():
            if items == self.items:
                return set_name
        return self.spec

    def build(self, config: Config, candidates: bool = False) -> list[Rule]:
        """Fresh rule objects for one policy (each holds its own episode memory).

        Args:
            config: the configuration whose grid the policy's maps are on.
            candidates: only the rules that apply to candidate-list policies.
        """
        items = self.only_candidates().items if candidates else self.items
        context = RuleContext.of(config)
        return [_BY_NAME[name](value, context) for name, value in items]

    def only_candidates(self) -> RuleSet:
        """The rules of this set that apply to candidate-list policies."""
        return RuleSet(tuple(item for item in self.items if _BY_NAME[item[0]].candidates))


def parse_rules(spec: str, where: str = "--rules") -> RuleSet:
    """Parse a spec string (see the module docstring) into a RuleSet.

    Args:
        spec: e.g. "paper", "gsctl", "guard,slide-margin=0.2", "gsctl,-grasp-clearance".
        where: the option or file field the spec came from, for error messages.

    Raises:
        ConfigError: an unknown set or rule, a bad value, or `-name` of a rule not given.
    """
    chosen: dict[str, float | int | None] = {}
    known = ", ".join([*NAMED_SETS, *_BY_NAME])
    for raw in spec.split(","):
        item = raw.strip()
        if not item:
            continue
        if item in NAMED_SETS:
            chosen.update(NAMED_SETS[item])
            continue
        if item.startswith("-"):
            name = item[1:]
            if name not in _BY_NAME:
                raise ConfigError(f"{where}: unknown rule {name!r}; expected one of {known}")
            if name not in chosen:
                raise ConfigError(f"{where}: -{name} drops a rule that was not given before it")
            del chosen[name]
            continue
        name, sep, text = item.partition("=")
        name = name.strip()
        if name not in _BY_NAME:
            raise ConfigError(f"{where}: unknown rule {name!r}; expected one of {known}")
        rule = _BY_NAME[name]
        chosen[name] = _parse_value(rule, text.strip(), where) if sep else rule.default
    ordered = tuple((rule.name, chosen[rule.name]) for rule in REGISTRY if rule.name in chosen)
    return RuleSet(ordered)


def describe_rules() -> list[tuple[str, str, str]]:
    """(name, default value, summary) of every rule, in application order, then the named
    sets as (name, "", what they hold)."""
    rows = [(rule.name, _format_value(rule.default) or "-", rule.summary) for rule in REGISTRY]
    rows.append((PAPER, "", "no rule: the paper's Eq. 3, the argmax over all 3 x R maps"))
    rows.append(
        ("gsctl", "", "the five rules above at their defaults (chosen on validation scenes)")
    )
    return rows


class RuledPolicy:
    """What a policy that holds evaluation rules does around each episode and action:
    the rules forget at an episode's start and see every outcome."""

    rules: list[Rule]

    def start_episode(self) -> None:
        """A new scene: every rule forgets."""
        for rule in self.rules:
            rule.reset()

    def record_outcome(self, action: Action, outcome: Outcome) -> None:
        """Show every rule what the executed action did."""
        for rule in self.rules:
            rule.observe(action, outcome)


def apply_rules(rules: Sequence[Rule], q: np.ndarray, obs: Observation) -> np.ndarray:
    """The Q maps after every rule's mask, in order."""
    for rule in rules:
        q = rule.mask(q, obs)
    return q


def choose(rules: Sequence[Rule], q: np.ndarray) -> tuple[Action, float] | None:
    """The first choice rule's answer over (already masked) maps, or None."""
    for rule in rules:
        choice = rule.choose(q)
        if choice is not None:
            return choice
    return None
