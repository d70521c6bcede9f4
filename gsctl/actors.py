"""Actors and a learner in parallel (the Ape-X layout), on Ray.

`gsctl train --actors N` starts N Ray actors, each with its own `GraspSlideEnv` and a
copy of the Q-network. The learner (the training process) hands out the episodes in
order, with their seeds, epsilon and the latest published weights; an actor plays a
whole episode epsilon-greedily with the weights it was given and returns its
transitions. The learner takes the finished episodes in episode order, trains on every
transition (`train.updates_per_step` updates each), writes the steps.csv and
episodes.csv rows (with the actor's id and the weights' version it acted with) and a
checkpoint, and publishes its weights again every `train.publish_every` updates. While
the learner trains on one episode the actors already play the next ones, so the cores
are busy with simulation and learning at once.

Consequences, by design:
    - the training scenes are the sequential run's (the same episode seeds), but a run
      is not bit-reproducible: which weights an actor acts with depends on timing;
    - the learner trains only on whole episodes, so a checkpoint never holds part of an
      episode: after a crash, `--resume` replays the episodes that were in flight from
      their seeds, and no row is missing or written twice;
    - an actor that dies is started again and its episode played again; the run goes on.

Ray runs locally by default (`ray.init` on this machine with the CPUs gsctl may use,
started and stopped here), or joins a running cluster (`address`, e.g. "auto" or
"HOST:PORT" of `ray start --head`); docs/training.md has the cluster recipe.
"""

from __future__ import annotations

import logging
import os
import signal
import socket
import threading
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import ray
import torch
from ray.exceptions import RayActorError

from gsctl.actions import Outcome, succeeded
from gsctl.agents.factory import build_learner_for
from gsctl.agents.policy import EpsilonGreedyPolicy, Policy
from gsctl.agents.replay import Transition
from gsctl.config import Config, RewardConfig
from gsctl.errors import GsctlError
from gsctl.model.qnet import QNetwork
from gsctl.rollout import EpisodeHook, Step, run_episode
from gsctl.sim.env import GraspSlideEnv

ACTOR_STREAM = 11
"""Extra seed word of an actor's exploration stream for one episode."""


class ClusterError(GsctlError):
    """The Ray cluster cannot be reached or started."""


def usable_cpus() -> int:
    """CPUs this process may run on (its affinity mask, else the machine's count)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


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


PROBE_TIMEOUT_S = 5.0
"""How long to try a TCP connection to a cluster's HOST:PORT before giving up, seconds."""


def _probe(address: str) -> None:
    """Fail fast on a HOST:PORT nobody listens on (Ray itself retries for minutes)."""
    host, sep, port = address.rpartition(":")
    if not sep or not port.isdigit():
        raise ClusterError(f"--address: expected auto or HOST:PORT, got {address!r}")
    try:
        socket.create_connection((host or "127.0.0.1", int(port)), PROBE_TIMEOUT_S).close()
    except OSError as exc:
        raise ClusterError(f"cannot reach the Ray cluster at {address} ({exc})") from None


@contextmanager
def ray_session(address: str | None, cpus: int) -> Iterator[None]:
    """Ray for the duration of a command: a local instance with `cpus` CPUs on the
    loopback address (stopped on exit), or the running cluster at `address` ("auto", or
    HOST:PORT of its head node). Inside a session already open, nothing changes.

    Raises:
        ClusterError: the cluster at `address` cannot be reached.
    """
    if ray.is_initialized():
        yield
        return
    if address not in (None, "auto"):
        _probe(address)
    # Ray puts a crash handler of its own on SIGTERM; the command's handler (a `kill` stops
    # training as Ctrl-C does) goes back in place once Ray has started.
    on_term = signal.getsignal(signal.SIGTERM)
    try:
        if address is None:
            ray.init(
                num_cpus=cpus,
                include_dashboard=False,
                logging_level=logging.ERROR,
                log_to_driver=False,
                _node_ip_address="127.0.0.1",
            )
        else:
            ray.init(address=address, logging_level=logging.ERROR, log_to_driver=False)
    except (ConnectionError, RuntimeError, ValueError) as exc:
        where = address or "this machine"
        raise ClusterError(f"cannot reach the Ray cluster at {where} ({exc})") from None
    if callable(on_term) and threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, on_term)
    try:
        yield
    finally:
        ray.shutdown()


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

    @staticmethod
    def of(step: Step, rewards: RewardConfig) -> PlayedStep:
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
        return PlayedStep(transition, step.decision.q_value, step.decision.explored, step.outcome)


@dataclass(frozen=True)
class PlayedEpisode:
    """A whole episode played by an actor."""

    episode: int
    """Its index in the run."""
    actor: int
    """The actor that played it."""
    weights_version: int
    """The learner's update count when the weights it acted with were published."""
    objects: int
    """Objects at the start."""
    steps: tuple[PlayedStep, ...]
    """Every action, in order."""
    wall_s: float
    """The actor's wall-clock seconds for it."""


class _Collector(EpisodeHook):
    """Keeps every step of an episode as the learner needs it.

    With `train.actor_bootstrap`, each step carries the best value of the decision that
    followed it, made on its own next state: the learner's target needs no pass over s'.
    """

    def __init__(self, config: Config) -> None:
        self.config = config
        self.steps: list[PlayedStep] = []

    def on_step(self, env: GraspSlideEnv, policy: Policy, step: Step) -> None:
        if self.config.train.actor_bootstrap and self.steps:
            last = self.steps[-1].transition
            if last.next_color is step.obs["color"] and last.next_height is step.obs["height"]:
                self.steps[-1] = replace(self.steps[-1], future=step.decision.best_value)
        self.steps.append(PlayedStep.of(step, self.config.rewards))


class EpisodeActor:
    """An environment and a network copy that play whole episodes (one Ray actor).

    Args:
        config: the run's configuration, as `Config.to_dict`.
        actor: this actor's id.
    """

    def __init__(self, config: dict[str, Any], actor: int) -> None:
        torch.set_num_threads(1)
        self.config = Config.from_dict(config)
        self.actor = actor
        qnet = QNetwork(self.config.model, self.config.workspace.pixels)
        # The learner object only acts here (its epsilon-greedy choice, its value scale).
        self.learner = build_learner_for(self.config, qnet, torch.device("cpu"))
        self.env = GraspSlideEnv(self.config, seed=self.config.train.seed)
        self.version = -1

    def play(
        self,
        episode: int,
        seed: int,
        options: dict[str, Any],
        epsilon: float,
        weights: dict[str, torch.Tensor],
        version: int,
    ) -> PlayedEpisode:
        """Play episode `episode` from `env.reset(seed, options)` with these weights."""
        if version != self.version:
            self.learner.qnet.load_state_dict(weights)
            self.version = version
        collector = _Collector(self.config)
        rng = np.random.default_rng([seed, ACTOR_STREAM])
        policy = EpsilonGreedyPolicy(self.learner, epsilon)
        result = run_episode(self.env, policy, seed, options, rng, (collector,))
        return PlayedEpisode(
            episode, self.actor, version, result.objects, tuple(collector.steps), result.wall_s
        )


@dataclass
class _Assignment:
    episode: int
    actor: int
    args: tuple[Any, ...]


class ActorPool:
    """N remote `EpisodeActor`s and the episodes they are playing.

    Episodes are started with `start`, in any order; `next_finished` waits for one that
    has finished and `poll` collects those that have (both restart an actor that died
    and play its episode again).

    Args:
        config: the run's configuration.
        actors: how many actors.
    """

    def __init__(self, config: Config, actors: int) -> None:
        self.config = config
        self._remote = ray.remote(num_cpus=1, max_restarts=0)(EpisodeActor)
        self.actors = [self._start(i) for i in range(actors)]
        self.idle = list(range(actors))
        self.running: dict[ray.ObjectRef, _Assignment] = {}
        self._ready: list[PlayedEpisode] = []
        self.restarts = 0

    def _start(self, actor: int) -> Any:
        return self._remote.remote(self.config.to_dict(), actor)

    def start(self, episode: int, *args: Any) -> None:
        """Give episode `episode` (with `EpisodeActor.play`'s other arguments) to an idle
        actor."""
        actor = self.idle.pop(0)
        ref = self.actors[actor].play.remote(episode, *args)
        self.running[ref] = _Assignment(episode, actor, args)

    def next_finished(self) -> PlayedEpisode:
        """Wait for one running episode to finish and return it (its actor is idle again)."""
        while True:
            played = self.poll(timeout=None)
            if played:
                self._ready.extend(played[1:])
                return played[0]

    def poll(self, timeout: float | None = 0.0) -> list[PlayedEpisode]:
        """The running episodes that have finished, waiting at most `timeout` seconds for
        one (None: until one has); their actors are idle again.

        An actor that died (killed, out of memory) is started again and plays its episode
        again, so its episode is not among them.
        """
        if self._ready:
            ready, self._ready = self._ready, []
            return ready
        if not self.running:
            return []
        refs = list(self.running)
        if timeout is None or timeout > 0:
            ray.wait(refs, num_returns=1, timeout=timeout)  # until one has finished
        done, _ = ray.wait(refs, num_returns=len(refs), timeout=0)
        finished = []
        for ref in done:
            assignment = self.running.pop(ref)
            try:
                finished.append(ray.get(ref))
            except RayActorError:
                self.restarts += 1
                self.actors[assignment.actor] = self._start(assignment.actor)
                ref = self.actors[assignment.actor].play.remote(
                    assignment.episode, *assignment.args
                )
                self.running[ref] = assignment
                continue
            self.idle.append(assignment.actor)
        return finished

    def close(self) -> None:
        """Stop every actor."""
        for actor in self.actors:
            ray.kill(actor)
        self.running.clear()
