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

from gsctl.actions import GRASP, LEFT_SLIDE, RIGHT_SLIDE, Action
from gsctl.config import ACTION_NAMES, Config, TrainConfig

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


class NullActionGuard:
    """Keeps a greedy policy from repeating an action that changed nothing.

    A deterministic policy that sees the same heightmap again chooses the same action
    again, and an action that changed nothing leaves the same heightmap: without a memory
    the episode loops until it is cut off for lack of change. The physics repeats itself
    closely enough that such an action does nothing again on an unchanged scene, so until
    the scene changes the guard rules it out, with every position of the same kind and
    rotation within `radius_px` (a grasp also at the opposite rotation, the same jaw
    pose). Any change of the scene clears the memory: on a new scene every action is
    worth trying again.

    Args:
        rotations: R, the number of rotations of the Q maps.
        radius_px: radius of the ruled-out disc around each remembered action, pixels.
    """

    def __init__(self, rotations: int, radius_px: float) -> None:
        self.rotations = rotations
        self.radius_px = radius_px
        self.blocked: list[Action] = []

    def reset(self) -> None:
        """Forget everything (a new episode)."""
        self.blocked.clear()

    def record(self, action: Action, changed: bool) -> None:
        """Note an executed action and whether it changed the scene."""
        if changed:
            self.blocked.clear()
        else:
            self.blocked.append(action)

    def _rotations_of(self, action: Action) -> set[int]:
        same = {action.rotation}
        if action.kind == GRASP and self.rotations % 2 == 0:
            same.add((action.rotation + self.rotations // 2) % self.rotations)
        return same

    def forbids(self, action: Action) -> bool:
        """Whether `action` is ruled out on the current (unchanged) scene."""
        for done in self.blocked:
            if action.kind != done.kind or action.rotation not in self._rotations_of(done):
                continue
            if (action.row - done.row) ** 2 + (action.col - done.col) ** 2 <= self.radius_px**2:
                return True
        return False

    def mask(self, q: np.ndarray) -> np.ndarray:
        """(3, R, H, W) Q maps with the ruled-out actions at -inf (a copy; `q` itself when
        nothing is ruled out, or when everything would be)."""
        _check_maps(q)
        if not self.blocked:
            return q
        rows, cols = np.ogrid[: q.shape[2], : q.shape[3]]
        masked = q.copy()
        for done in self.blocked:
            disc = (rows - done.row) ** 2 + (cols - done.col) ** 2 <= self.radius_px**2
            for rotation in self._rotations_of(done):
                masked[done.kind, rotation][disc] = -np.inf
        return masked if np.isfinite(masked).any() else q


class GuardedPolicy:
    """What a policy with an optional `guard` (NullActionGuard or None) tells it; the
    evaluation loop calls these around every episode and action."""

    guard: NullActionGuard | None = None

    def start_episode(self) -> None:
        """A new scene: the guard forgets."""
        if self.guard is not None:
            self.guard.reset()

    def record_outcome(
        self, action: Action, changed: bool, grasped: bool = False, placed: bool = False
    ) -> None:
        """Tell the guard what the executed action did (`grasped`: a grasp lifted an
        object, `placed`: it reached the basket; policies that remember failed grasps
        use them)."""
        if self.guard is not None:
            self.guard.record(action, changed)


def _action_memory(config: Config) -> NullActionGuard:
    """A NullActionGuard over `config`'s rotations and `eval.guard_radius_m`."""
    return NullActionGuard(
        config.model.rotations, config.eval.guard_radius_m / config.workspace.pixel_size
    )


def guard_for(config: Config) -> NullActionGuard | None:
    """The guard `config.eval` asks for (None when `eval.guard` is off)."""
    return _action_memory(config) if config.eval.guard else None


def failed_grasp_memory(config: Config) -> NullActionGuard | None:
    """The memory of grasps that placed nothing `config.eval` asks for (None when
    `eval.avoid_failed_grasps` is off); it rules out the same positions as the guard."""
    return _action_memory(config) if config.eval.avoid_failed_grasps else None
