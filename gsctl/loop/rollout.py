"""The one episode loop of gsctl, its outcomes and metrics, and the seed streams.

Training, evaluation, test-time learning and the benchmark all run episodes through
`run_episode`: reset the environment, then until it ends, ask the policy, step the
environment, turn the step's `info` into an `Outcome`, show it to the policy and to
every hook. What differs between them lives in the policy (greedy with rules,
epsilon-greedy, heuristic) and in the hooks (a learner's update and steps.csv row, a
video recorder, a timer).

Seed streams: every episode's scene and random stream come from `episode_seed`
(run seed, category name, episode index), so an episode is the same whichever policy
runs it and however many processes share the work. Training scenes use the category
`TRAIN_CATEGORY`, which no evaluation uses.
"""

from __future__ import annotations

import math
import time
import zlib
from collections.abc import Generator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from gsctl.agents.policy import Decision, Observation, Policy
from gsctl.core.actions import GRASP, Outcome, outcome_label
from gsctl.core.config import PACKED, Config
from gsctl.sim.env import GraspSlideEnv

TRAIN_CATEGORY = "train"
"""Category name that seeds training scenes (never used by evaluation)."""
PACKED_STREAM = 7
"""Extra seed word of the draw that decides whether a training episode is a packed grid."""


def episode_seed(seed: int, category: str, episode: int) -> int:
    """A 32-bit seed for episode `episode` of `category`, independent of policy and workers."""
    key = zlib.crc32(category.encode("utf-8"))
    return int(np.random.SeedSequence([seed, key, episode]).generate_state(1)[0])


def episode_objects(config: Config, seed: int) -> int:
    """Object count of the training clutter with episode seed `seed` (see TrainConfig)."""
    t = config.train
    if t.objects_max <= t.objects:
        return t.objects
    return int(np.random.default_rng([seed, t.objects_max]).integers(t.objects, t.objects_max + 1))


def training_reset_options(config: Config, seed: int) -> dict[str, Any]:
    """Reset options of the training episode with episode seed `seed` (see TrainConfig)."""
    fraction = config.train.packed_fraction
    if fraction > 0 and np.random.default_rng([seed, PACKED_STREAM]).random() < fraction:
        return {"density": PACKED}
    return {"objects": episode_objects(config, seed)}


def outcome_of(kind: int, info: Mapping[str, Any]) -> Outcome:
    """The Outcome of an executed primitive of `kind` from the environment's step info."""
    return Outcome(
        kind=kind,
        grasped=bool(info["grasped"]),
        placed=bool(info["placed"]),
        dropped=bool(info["dropped"]),
        changed=bool(info["changed"]),
        reason=str(info.get("reason", "")),
        lost=int(info.get("lost", 0)),
    )


@dataclass(frozen=True)
class Step:
    """One executed action of an episode, as the hooks see it."""

    index: int
    """0-based index of the action in its episode."""
    obs: Observation
    """Observation the decision was made on."""
    decision: Decision
    """What the policy chose."""
    reward: float
    """The environment's reward for it."""
    next_obs: Observation
    """Observation after the action."""
    terminated: bool
    """The workspace is empty (a terminal state for the targets)."""
    truncated: bool
    """The episode was cut off (action cap or too long without change)."""
    info: Mapping[str, Any]
    """The environment's step info."""
    outcome: Outcome
    """What the primitive did."""
    objects_before: int = -1
    """Objects in the workspace when the action started (-1: not known)."""


def step_fields(step: Step) -> dict[str, Any]:
    """The steps.csv columns that training and evaluation share, for one step."""
    action, outcome = step.decision.action, step.outcome
    return {
        "step": step.index,
        "action": action.name,
        "rotation": action.rotation,
        "row": action.row,
        "col": action.col,
        "q_value": step.decision.q_value,
        "reward": step.reward,
        "grasped": outcome.grasped,
        "placed": outcome.placed,
        "changed": outcome.changed,
        "reason": outcome.reason,
        "outcome": outcome_label(outcome),
        "objects_before": step.objects_before,
        "target": str(step.info.get("target", "")),
    }


class EpisodeHook:
    """Something that watches an episode: a learner, a recorder, a timer. Every method
    does nothing unless overridden."""

    def on_reset(self, env: GraspSlideEnv, policy: Policy, obs: Observation, info: Any) -> None:
        """The scene is built and the policy has started its episode."""

    def on_decision(self, env: GraspSlideEnv, index: int, decision: Decision) -> None:
        """Action `index` (0-based) was chosen and is about to run."""

    def on_step(self, env: GraspSlideEnv, policy: Policy, step: Step) -> None:
        """An action ran and the policy has seen its outcome."""


@dataclass(frozen=True)
class EpisodeResult:
    """What an episode did."""

    objects: int
    """Objects in the scene at the start."""
    outcomes: tuple[Outcome, ...]
    """One outcome per action, in order."""
    end: str
    """'cleared' (workspace empty) or 'cut off'."""
    removed: int
    """Objects removed from the scene over the episode (placed or lost)."""
    wall_s: float
    """Wall-clock seconds, reset included."""
    settled: int = 0
    """Objects in the workspace when the first action starts (the drop has settled)."""


def run_episode(*args: Any, **kwargs: Any) -> EpisodeResult:
    """Run one episode from `env.reset(seed, options)` until it ends.

    Takes `episode_events`' arguments (env, policy, seed, options, rng, hooks) and runs
    its events through with nothing done between them.
    """
    events = episode_events(*args, **kwargs)
    while True:
        try:
            next(events)
        except StopIteration as end:
            return end.value


def episode_events(
    env: GraspSlideEnv,
    policy: Policy,
    seed: int,
    options: Mapping[str, Any],
    rng: np.random.Generator,
    hooks: Sequence[EpisodeHook] = (),
) -> Generator[Decision | Step, None, EpisodeResult]:
    """`run_episode`'s loop as a generator, for callers that act between its events.

    Yields each Decision (after the hooks' `on_decision`, before the action runs) and
    each Step (after the hooks' `on_step`); returns the EpisodeResult. An actor sends a
    step away as soon as the decision on its next state is known, while the next action
    is still to be simulated.

    Args:
        env: the environment.
        policy: chooses every action; it sees every outcome.
        seed: the scene's seed.
        options: reset options (objects, density or scenario).
        rng: the policy's random stream.
        hooks: called after the reset, before and after every action, in order.
    """
    start = time.perf_counter()
    obs, info = env.reset(seed=seed, options=dict(options))
    objects = int(info["objects"])
    settled = int(info.get("objects_left", objects))
    policy.start_episode()
    for hook in hooks:
        hook.on_reset(env, policy, obs, info)
    outcomes: list[Outcome] = []
    left = settled
    while True:
        decision = policy.act(obs, rng)
        for hook in hooks:
            hook.on_decision(env, len(outcomes), decision)
        yield decision
        next_obs, reward, terminated, truncated, info = env.step(decision.action)
        outcome = outcome_of(decision.action.kind, info)
        outcomes.append(outcome)
        policy.record_outcome(decision.action, outcome)
        step = Step(
            len(outcomes) - 1,
            obs,
            decision,
            float(reward),
            next_obs,
            bool(terminated),
            bool(truncated),
            info,
            outcome,
            objects_before=left,
        )
        left = int(info.get("objects_left", left))
        for hook in hooks:
            hook.on_step(env, policy, step)
        yield step
        obs = next_obs
        if terminated or truncated:
            break
    return EpisodeResult(
        objects=objects,
        outcomes=tuple(outcomes),
        end="cleared" if terminated else "cut off",
        removed=int(info.get("objects_removed", 0)),
        wall_s=time.perf_counter() - start,
        settled=settled,
    )


def episode_metrics(objects: int, outcomes: Sequence[Outcome]) -> dict[str, Any]:
    """Per-episode counts and metrics from its list of outcomes (docs/formats.md).

    Args:
        objects: objects in the scene at the start of the episode.
        outcomes: one Outcome per action.

    Returns:
        Dict with objects, placed, actions, grasps, grasp_successes, slides,
        slide_changes, completed, success_rate, grasp_success (NaN without grasps) and
        action_efficiency (NaN unless completed).
    """
    actions = len(outcomes)
    placed = sum(1 for o in outcomes if o.placed)
    grasps = sum(1 for o in outcomes if o.kind == GRASP)
    grasp_successes = sum(1 for o in outcomes if o.kind == GRASP and o.grasped)
    slides = actions - grasps
    slide_changes = sum(1 for o in outcomes if o.kind != GRASP and o.changed)
    completed = objects > 0 and placed >= objects
    return {
        "objects": objects,
        "placed": placed,
        "actions": actions,
        "grasps": grasps,
        "grasp_successes": grasp_successes,
        "slides": slides,
        "slide_changes": slide_changes,
        "completed": completed,
        **rates(objects, placed, actions, grasps, grasp_successes, completed),
    }


def rates(
    objects: int, placed: int, actions: int, grasps: int, grasp_successes: int, completed: bool
) -> dict[str, float]:
    """success_rate, grasp_success (NaN without grasps) and action_efficiency (NaN unless
    completed) from an episode's counts: the one definition of each (docs/formats.md)."""
    return {
        "success_rate": placed / actions if actions else 0.0,
        "grasp_success": grasp_successes / grasps if grasps else math.nan,
        "action_efficiency": objects / actions if completed and actions else math.nan,
    }
