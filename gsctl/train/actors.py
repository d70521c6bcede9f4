"""Actors and a learner in parallel (the Ape-X layout), on Ray.

`gsctl train --actors N` starts N Ray actors, each with its own `GraspSlideEnv` and a
copy of the Q-network. The learner (the training process) hands out the episodes in
order, with their seeds and epsilon. An actor plays its episode epsilon-greedily and
sends every transition back as soon as it can be trained on (a Ray streaming
generator); before every decision it loads the weights the learner published last (a
`WeightBoard` actor holds them). The learner trains on each transition as it arrives,
from whichever actor (`train.updates_per_step` updates each), and publishes its weights
every `train.publish_every` updates, so an actor's next decisions already know what
its last actions taught the network, as in the sequential loop. An episode's
steps.csv rows and its episodes.csv row are written when it has ended and every
earlier episode has too, so the logs stay in episode order; each row records the actor
and the weights' version (the learner's update count) it acted with.

Consequences, by design:
    - the training scenes are the sequential run's (the same episode seeds), but a run
      is not bit-reproducible: which weights an action is chosen with, and in which
      order the learner trains on two actors' transitions, depend on timing;
    - a checkpoint counts whole episodes only, and holds the updates already made on
      the first transitions of the episodes still in flight; after a crash, `--resume`
      plays those episodes again from their seeds (no episode row is missing or written
      twice), and the updates on their first attempt stay in the weights and the replay
      memory without steps.csv rows;
    - an actor that dies is started again and its episode played again from its start;
      the run goes on (the updates on the lost attempt stay, as after a crash).

Ray runs locally by default (`ray.init` on this machine with the CPUs gsctl may use,
started and stopped here), or joins a running cluster (`address`, e.g. "auto" or
"HOST:PORT" of `ray start --head`), in a session of gsctl.core.cluster.ray_session;
docs/training.md has the cluster recipe.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Generator, Iterator
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import ray
import torch
from ray.exceptions import RayActorError

from gsctl.agents.factory import build_learner_for
from gsctl.agents.policy import Decision, EpsilonGreedyPolicy, Observation, Policy
from gsctl.agents.replay import Transition
from gsctl.core.actions import Action, Outcome, succeeded
from gsctl.core.cluster import node_id
from gsctl.core.config import Config, RewardConfig
from gsctl.core.hosts import usable_cpus
from gsctl.loop.rollout import EpisodeResult, Step, episode_events
from gsctl.model.qnet import QNetwork
from gsctl.sim.env import GraspSlideEnv

ACTOR_STREAM = 11
"""Extra seed word of an actor's exploration stream for one episode."""


def checked_actors(actors: int, address: str | None) -> int:
    """How many actors to start: on this machine at most one per usable CPU (the learner
    shares the cores), with a warning when more were asked for."""
    if address is not None or actors <= usable_cpus():
        return actors
    warnings.warn(
        f"--actors {actors}: this machine has {usable_cpus()} usable CPUs; "
        f"using {usable_cpus()} actors",
        stacklevel=2,
    )
    return usable_cpus()


@dataclass(frozen=True)
class PlayedStep:
    """One action an actor played, as the learner trains on and logs it."""

    transition: Transition
    """What the learner trains on."""
    q_value: float
    """The network's value at the chosen action."""
    explored: bool
    """The epsilon branch chose the action kind."""
    outcome: Outcome
    """What the primitive did."""
    future: float | None = None
    """max_a Q(s', a) as the actor's next decision saw s' (`train.actor_bootstrap`); None:
    the learner evaluates s' itself (the sequential loop, the last action of an episode)."""
    weights_version: int = -1
    """The learner's update count when the weights that chose the action were published
    (-1: an actor's own initial weights)."""
    objects_before: int = -1
    """Objects in the workspace when the action started (-1: not known)."""
    target: str = ""
    """The kind of object under the action's pixel before it ran; empty over the belt."""

    @staticmethod
    def of(step: Step, rewards: RewardConfig, weights_version: int = -1) -> PlayedStep:
        """The played step of an episode loop's step (`success` as `rewards` judges it)."""
        transition = Transition(
            color=step.obs["color"],
            height=step.obs["height"],
            action=step.decision.action,
            reward=step.reward,
            next_color=step.next_obs["color"],
            next_height=step.next_obs["height"],
            done=step.terminated,
            success=succeeded(step.outcome, rewards),
        )
        return PlayedStep(
            transition,
            step.decision.q_value,
            step.decision.explored,
            step.outcome,
            weights_version=weights_version,
            objects_before=step.objects_before,
            target=str(step.info.get("target", "")),
        )


@dataclass(frozen=True)
class EpisodeEnd:
    """The last thing an actor sends for an episode, after its last step."""

    objects: int
    """Objects at the start."""
    wall_s: float
    """The actor's wall-clock seconds for it, reset included."""
    node: str = ""
    """The Ray node the actor ran on (gsctl.core.cluster.node_id)."""


@dataclass(frozen=True)
class ActorEvent:
    """What `ActorPool.poll` hands the learner: a step or the end of an episode, or
    (`item` None) the news that the episode starts again because its actor died."""

    episode: int
    """The episode's index in the run."""
    actor: int
    """The actor playing it."""
    item: PlayedStep | EpisodeEnd | None
    """A step, the episode's end, or None: played again from its start."""


def as_arrays(state: dict[str, torch.Tensor]) -> dict[str, np.ndarray | torch.Tensor]:
    """A CPU state dict in the form that Ray moves fastest: numpy arrays, which its
    object store takes and hands back without pickling their data (a lite network's
    3.8 MB in about 5 ms each way, against about 25 ms as tensors). Tensors of a dtype
    numpy lacks (bfloat16) stay tensors."""
    return {
        k: v if v.dtype == torch.bfloat16 else v.detach().cpu().numpy() for k, v in state.items()
    }


def as_tensors(state: dict[str, np.ndarray | torch.Tensor]) -> dict[str, torch.Tensor]:
    """`as_arrays`' state dict as tensors again (copies: the object store's arrays are
    read-only)."""
    return {
        k: torch.from_numpy(np.array(v)) if isinstance(v, np.ndarray) else v
        for k, v in state.items()
    }


class WeightBoard:
    """The latest published weights, where every actor looks them up before it decides
    (one Ray actor without a CPU of its own).

    The weights travel as a Ray object; the board holds its reference inside a list, so
    that asking for the version alone does not fetch them.
    """

    def __init__(self) -> None:
        self.version = -1
        self.holder: list[Any] = []

    def publish(self, version: int, holder: list[Any]) -> None:
        """Make `holder[0]` (an ObjectRef of a state dict) the weights of `version`."""
        self.version, self.holder = version, holder

    def latest(self) -> tuple[int, list[Any]]:
        """(version, [ObjectRef]) of the latest weights; (-1, []) before the first."""
        return self.version, self.holder


class _FreshWeights(Policy):
    """An actor's policy: loads the latest published weights before every decision."""

    def __init__(self, actor: EpisodeActor, policy: Policy) -> None:
        self.actor = actor
        self.policy = policy

    def start_episode(self) -> None:
        self.policy.start_episode()

    def act(self, obs: Observation, rng: np.random.Generator) -> Decision:
        self.actor.refresh()
        return self.policy.act(obs, rng)

    def record_outcome(self, action: Action, outcome: Outcome) -> None:
        self.policy.record_outcome(action, outcome)


class EpisodeActor:
    """An environment and a network copy that play episodes step by step (one Ray actor).

    Args:
        config: the run's configuration, as `Config.to_dict`.
        actor: this actor's id.
        board: the `WeightBoard` actor the learner publishes to.
    """

    def __init__(self, config: dict[str, Any], actor: int, board: Any) -> None:
        torch.set_num_threads(1)
        self.config = Config.from_dict(config)
        self.actor = actor
        self.board = board
        qnet = QNetwork(self.config.model, self.config.workspace.pixels)
        # The learner object only acts here (its epsilon-greedy choice, its value scale).
        self.learner = build_learner_for(self.config, qnet, torch.device("cpu"))
        self.env = GraspSlideEnv(self.config, seed=self.config.train.seed)
        self.version = -1

    def refresh(self) -> None:
        """Load the board's weights if they are newer than the ones held."""
        version, holder = ray.get(self.board.latest.remote())
        if version != self.version and holder:
            self.learner.qnet.load_state_dict(as_tensors(ray.get(holder[0])))
            self.version = version

    def play(
        self, episode: int, seed: int, options: dict[str, Any], epsilon: float
    ) -> Iterator[PlayedStep | EpisodeEnd]:
        """Play episode `episode` from `env.reset(seed, options)`, yielding each step as
        soon as it can be trained on, then an EpisodeEnd (a Ray streaming generator).

        Each decision is made with the latest published weights (see `played_steps`
        for when a step leaves).
        """
        rng = np.random.default_rng([seed, ACTOR_STREAM])
        policy = _FreshWeights(self, EpsilonGreedyPolicy(self.learner, epsilon))
        events = episode_events(self.env, policy, seed, options, rng)
        result = yield from played_steps(events, self.config, lambda: self.version)
        yield EpisodeEnd(result.objects, result.wall_s, node_id())


def played_steps(
    events: Generator[Decision | Step, None, EpisodeResult],
    config: Config,
    version: Callable[[], int],
) -> Generator[PlayedStep, None, EpisodeResult]:
    """An episode's `episode_events` as the steps the learner trains on; returns the
    EpisodeResult.

    Each step leaves as soon as it can: with `train.actor_bootstrap` when the decision on
    its next state is made (carrying that decision's best value, its bootstrap term),
    while the next action is still to be simulated; without, right after it ran. The
    last action's next state is never decided on: it leaves without a future.

    Args:
        events: the episode loop's events.
        config: the run's configuration (its rewards and `train.actor_bootstrap`).
        version: the weights' version now (read when a step has run: the one that chose
            it, since weights are only loaded before a decision).
    """
    bootstrap = config.train.actor_bootstrap
    held: PlayedStep | None = None
    while True:
        try:
            event = next(events)
        except StopIteration as end:
            result = end.value
            break
        if isinstance(event, Decision):
            if held is not None and bootstrap:  # the decision on the held step's next state
                yield replace(held, future=event.best_value)
                held = None
        else:
            held = PlayedStep.of(event, config.rewards, version())
            if not bootstrap:
                yield held
                held = None
    if held is not None:
        yield held
    return result


@dataclass
class _Assignment:
    episode: int
    actor: int
    args: tuple[Any, ...]


class ActorPool:
    """N remote `EpisodeActor`s, the episodes they are playing and the weights they read.

    Episodes are started with `start`, in any order; `poll` collects the steps and
    episode ends that have arrived (an actor that died is started again and its episode
    played again from its start); `publish` puts new weights on the board.

    Args:
        config: the run's configuration.
        actors: how many actors.
    """

    def __init__(self, config: Config, actors: int) -> None:
        self.config = config
        self.board = ray.remote(num_cpus=0)(WeightBoard).remote()
        self._remote = ray.remote(num_cpus=1, max_restarts=0)(EpisodeActor)
        self.actors = [self._start(i) for i in range(actors)]
        self.idle = list(range(actors))
        self.running: dict[Any, _Assignment] = {}
        """Each playing actor's step stream (a Ray ObjectRefGenerator) and its episode."""
        self.restarts = 0
        self.version = -1
        """The version last published."""
        self._weights: Any = None  # the latest weights' ObjectRef, kept alive here too

    def _start(self, actor: int) -> Any:
        return self._remote.remote(self.config.to_dict(), actor, self.board)

    def publish(self, weights: dict[str, torch.Tensor], version: int) -> None:
        """Make `weights` (a state dict on the CPU) the actors' weights from their next
        decision on."""
        self._weights = ray.put(as_arrays(weights))
        self.board.publish.remote(version, [self._weights])
        self.version = version

    def start(self, episode: int, *args: Any) -> None:
        """Give episode `episode` (with `EpisodeActor.play`'s other arguments) to an idle
        actor."""
        self._play(_Assignment(episode, self.idle.pop(0), args))

    def _play(self, assignment: _Assignment) -> None:
        actor = self.actors[assignment.actor]
        stream = actor.play.options(num_returns="streaming").remote(
            assignment.episode, *assignment.args
        )
        self.running[stream] = assignment

    def poll(self, timeout: float | None = 0.0) -> list[ActorEvent]:
        """What has arrived from the playing actors, waiting at most `timeout` seconds for
        something (None: until something has); at most one item per actor, in each
        actor's order. An actor whose episode has ended is idle again.
        """
        if not self.running:
            return []
        streams = list(self.running)
        if timeout is None or timeout > 0:
            ray.wait(streams, num_returns=1, timeout=timeout)  # until one has something
        ready, _ = ray.wait(streams, num_returns=len(streams), timeout=0)
        events = []
        for stream in ready:
            assignment = self.running[stream]
            try:
                # A stream is dropped at its EpisodeEnd, so `next` always has an item.
                item = ray.get(next(stream))
            except RayActorError:
                self.restarts += 1
                del self.running[stream]
                self.actors[assignment.actor] = self._start(assignment.actor)
                self._play(assignment)
                events.append(ActorEvent(assignment.episode, assignment.actor, None))
                continue
            if isinstance(item, EpisodeEnd):
                del self.running[stream]
                self.idle.append(assignment.actor)
            events.append(ActorEvent(assignment.episode, assignment.actor, item))
        return events

    def close(self) -> None:
        """Stop every actor and the board."""
        for actor in self.actors:
            ray.kill(actor)
        ray.kill(self.board)
        self.running.clear()
