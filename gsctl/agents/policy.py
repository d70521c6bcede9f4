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
from typing import Protocol, runtime_checkable

import numpy as np

from gsctl.actions import Action
from gsctl.config import ACTION_NAMES, TrainConfig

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


@runtime_checkable
class Policy(Protocol):
    """Anything that maps an observation to a decision."""

    def act(self, obs: Observation, rng: np.random.Generator) -> Decision:
        """Choose one action for `obs`, drawing any randomness from `rng`."""
        ...


def epsilon_at(episode: int, cfg: TrainConfig) -> float:
    """Exploration probability of a 0-based episode.

    Linear from `cfg.epsilon_start` at episode 0 to `cfg.epsilon_end` at
    `cfg.epsilon_decay_episodes`, constant after.
    """
    if cfg.epsilon_decay_episodes <= 0:
        return cfg.epsilon_end
    fraction = min(max(episode, 0) / cfg.epsilon_decay_episodes, 1.0)
    return cfg.epsilon_start + (cfg.epsilon_end - cfg.epsilon_start) * fraction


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


def epsilon_greedy(q: np.ndarray, epsilon: float, rng: np.random.Generator) -> Decision:
    """Epsilon-greedy choice over (3, R, H, W) Q maps (see the module docstring).

    With probability epsilon a uniformly random kind at its own argmax, else Eq. 3.
    Always draws one uniform number from rng (plus one integer when exploring).
    """
    if rng.random() < epsilon:
        action, value = best_in_kind(q, int(rng.integers(len(ACTION_NAMES))))
        return Decision(action, value, explored=True)
    action, value = greedy_action(q)
    return Decision(action, value, explored=False)


class LearnerPolicy:
    """A learner seen as a `Policy` at a fixed epsilon (0: greedy, for evaluation).

    Args:
        learner: Anything with `.act(obs, epsilon, rng) -> Decision` (GSLearner,
            SupervisedLearner).
        epsilon: Exploration probability.
    """

    def __init__(self, learner, epsilon: float = 0.0) -> None:
        self.learner = learner
        self.epsilon = epsilon

    def act(self, obs: Observation, rng: np.random.Generator) -> Decision:
        """The learner's epsilon-greedy decision."""
        return self.learner.act(obs, self.epsilon, rng)
