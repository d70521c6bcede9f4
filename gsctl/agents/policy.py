"""Decisions, the policy protocol, and epsilon-greedy selection over Q maps.

Greedy selection is the paper's Eq. 3: the action is the maximum over all
3 x R pixel-wise maps (grasp, left slide, right slide at every rotation).

Exploration (probability epsilon): a uniformly random action *kind*, executed
at that kind's own best rotation and pixel (its argmax over R x H x W). This is
the choice of VPG (Zeng et al. 2018), which this method builds on, and it is
made for two reasons:
    - what the agent must discover is *which primitive* pays off (grasp now, or
      slide first so that a later grasp succeeds): the paper's question. Random
      kinds try the slides the greedy policy would not pick yet;
    - a fully random pixel and rotation almost always lands on empty belt
      (a 10-object clutter covers a small fraction of the 3 x R x H x W actions),
      costing a slow simulated action for a reward of 0 that teaches little.
      Pixel-level variety still comes from the untrained network's noisy maps.
The draw can pick the greedy kind too; `Decision.explored` says that the
exploration branch was taken, whatever kind it drew.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from gsctl.core.actions import GRASP, LEFT_SLIDE, RIGHT_SLIDE, Action, Outcome
from gsctl.core.config import ACTION_NAMES

Observation = Mapping[str, np.ndarray]
"""An observation: {"color": (H, W, 3) uint8, "height": (H, W) float32 metres}."""


@dataclass(frozen=True)
class Decision:
    """What a policy chose and why."""

    action: Action
    """The action to execute."""
    q_value: float
    """The network's value at the chosen action (nan for non-learning policies)."""
    explored: bool
    """The epsilon branch chose the action kind at random."""
    best_value: float = float("nan")
    """The largest value over all 3 x R maps, max_a Q(s, a), whatever was chosen (the
    bootstrap term of the step that led to s); nan for non-learning policies."""


class Policy(Protocol):
    """What the rollout loop drives: a new episode, a decision, the outcome it had."""

    def start_episode(self) -> None:
        """A new scene: forget anything remembered of the last episode."""
        ...

    def act(self, obs: Observation, rng: np.random.Generator) -> Decision:
        """Choose one action for `obs`, drawing any randomness from `rng`."""
        ...

    def record_outcome(self, action: Action, outcome: Outcome) -> None:
        """See what the executed action did."""
        ...


def _argmax(maps: np.ndarray) -> tuple[int, ...]:
    """Index of the largest finite value (first on ties); non-finite values never win."""
    finite = np.where(np.isfinite(maps), maps, -np.inf)
    flat = int(np.argmax(finite))
    if not np.isfinite(finite.flat[flat]):
        raise ValueError("Q maps hold no finite value")
    return tuple(int(i) for i in np.unravel_index(flat, maps.shape))


def _check_maps(q: np.ndarray) -> None:
    if q.ndim != 4 or q.shape[0] != len(ACTION_NAMES):
        raise ValueError(f"Q maps must have shape (3, R, H, W), got {q.shape}")


def best_in_kind(q: np.ndarray, kind: int) -> tuple[Action, float]:
    """The best rotation and pixel of one action kind (non-finite values never win).

    Args:
        q: (3, R, H, W) Q maps.
        kind: Action kind (0 grasp, 1 left slide, 2 right slide).

    Returns:
        The action at the kind's argmax (first on ties) and its value.
    """
    _check_maps(q)
    rotation, row, col = _argmax(q[kind])
    return Action(int(kind), rotation, row, col), float(q[kind, rotation, row, col])


def greedy_action(q: np.ndarray) -> tuple[Action, float]:
    """Eq. 3: the argmax over all 3 x R maps (first on ties; non-finite never wins), its value."""
    _check_maps(q)
    kind, rotation, row, col = _argmax(q)
    return Action(kind, rotation, row, col), float(q[kind, rotation, row, col])


def greedy_with_margin(q: np.ndarray, slide_margin: float) -> tuple[Action, float]:
    """Eq. 3 with a bias toward grasping: the best grasp, unless the best slide's value
    exceeds it by more than `slide_margin` (then that slide). A margin of 0 is exactly
    `greedy_action`; non-finite values never win.

    A grasp that succeeds places an object at once, while a slide only prepares one, and
    the Q values of a small network trained on a few hundred episodes are noisy: where
    the two are close, the grasp is the better bet for objects placed per action.

    Args:
        q: (3, R, H, W) Q maps.
        slide_margin: Q units a slide must win by, >= 0.

    Returns:
        The chosen action and its value.
    """
    _check_maps(q)
    if not np.isfinite(q[GRASP]).any():
        return greedy_action(q)
    grasp, grasp_value = best_in_kind(q, GRASP)
    slide = best_slide(q)
    if slide is not None and slide[1] > grasp_value + slide_margin:
        return slide
    return grasp, grasp_value


def best_slide(q: np.ndarray) -> tuple[Action, float] | None:
    """The best left or right slide of (3, R, H, W) Q maps and its value (left on ties);
    None when no slide value is finite."""
    _check_maps(q)
    slides = [best_in_kind(q, k) for k in (LEFT_SLIDE, RIGHT_SLIDE) if np.isfinite(q[k]).any()]
    return max(slides, key=lambda best: best[1]) if slides else None


def epsilon_greedy(q: np.ndarray, epsilon: float, rng: np.random.Generator) -> Decision:
    """Epsilon-greedy choice over (3, R, H, W) Q maps (see the module docstring).

    With probability epsilon a uniformly random kind at its own argmax, else Eq. 3.
    Always draws one uniform number from rng (plus one integer when exploring).
    """
    if rng.random() < epsilon:
        action, value = best_in_kind(q, int(rng.integers(len(ACTION_NAMES))))
        return Decision(action, value, explored=True, best_value=float(np.nanmax(q)))
    action, value = greedy_action(q)
    return Decision(action, value, explored=False, best_value=value)


class Actor(Protocol):
    """A learner as the loops see it: epsilon-greedy decisions over its Q maps."""

    def act(self, obs: Observation, epsilon: float, rng: np.random.Generator) -> Decision:
        """An epsilon-greedy decision for `obs`."""
        ...


class EpsilonGreedyPolicy:
    """A learner acting epsilon-greedily at a fixed epsilon (training sets one per episode).

    Args:
        learner: anything with `.act(obs, epsilon, rng) -> Decision` (GSLearner,
            SupervisedLearner).
        epsilon: exploration probability.
    """

    def __init__(self, learner: Actor, epsilon: float) -> None:
        self.learner = learner
        self.epsilon = epsilon

    def start_episode(self) -> None:
        """Nothing to forget: the learner's state is its own."""

    def act(self, obs: Observation, rng: np.random.Generator) -> Decision:
        """The learner's epsilon-greedy decision."""
        return self.learner.act(obs, self.epsilon, rng)

    def record_outcome(self, action: Action, outcome: Outcome) -> None:
        """Outcomes reach the learner through its update, not here."""
