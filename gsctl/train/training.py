"""The training loop: environment <-> learner, CSV logs, checkpoints, resume.

A run folder's files are gsctl.train.run_folder's: config.json, steps.csv, episodes.csv,
demo.csv and checkpoints/ (latest.pt, the replay files, the numbered weights).

Resume restarts from latest.pt: the episode that was running when the process
died is replayed from its start (its rows are dropped from the logs), so the
logs continue without gaps or duplicates and the counters, epsilon, optimizer
and RNG streams continue as if the run had never stopped.

Demonstrations (`train.demo_episodes` > 0, the gs-demo variant; a departure from the
paper, in the spirit of DQfD, Hester et al. 2018): before the first training episode
the heuristic policy (gsctl.agents.heuristic, with the `guard` rule it is evaluated
with) plays that many episodes of the run's training clutter, from seeds of their own
(`DEMO_CATEGORY`); each episode's transitions, with the environment's own rewards,
enter the replay memory at its largest priority, and `demo.csv` gets one row per
episode. Then the learner makes `train.demo_updates` replay-only updates on them (its
ordinary loss: DQfD's large-margin term is left out), and training proper starts with
that memory and those weights. The demonstrations are not training episodes: they are
not in episodes.csv or the episode budget, and their updates count in the iterations.
The phase is checkpointed like the episodes (latest.pt and the replay files at episode 0,
after every demonstration and every `DEMO_SAVE_EVERY` updates, with its own counters
in `progress["demo"]`), so a resume continues it where it stopped and never plays or
trains on it twice.
"""

from __future__ import annotations

import json
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from gsctl.agents.factory import build_learner
from gsctl.agents.heuristic import HeuristicPolicy
from gsctl.agents.policy import EpsilonGreedyPolicy, Policy
from gsctl.agents.replay import Transition
from gsctl.agents.rules import parse_rules
from gsctl.core.actions import Outcome, outcome_label
from gsctl.core.cluster import ray_session
from gsctl.core.config import Config, ConfigError
from gsctl.core.hosts import machine_card, usable_cpus
from gsctl.core.results import CsvLog, atomic_write_text
from gsctl.core.schemas import DEMO_COLUMNS, TRAIN_EPISODE_COLUMNS, TRAIN_STEP_COLUMNS
from gsctl.loop.rollout import (
    TRAIN_CATEGORY,
    EpisodeHook,
    Step,
    episode_metrics,
    episode_seed,
    run_episode,
    training_reset_options,
)
from gsctl.sim.env import GraspSlideEnv
from gsctl.train.actors import (
    ActorEvent,
    ActorPool,
    EpisodeEnd,
    PlayedStep,
    checked_actors,
)
from gsctl.train.checkpoints import (
    CheckpointError,
    checkpoint_config,
    checkpoint_payload,
    load_checkpoint,
    save_torch,
)
from gsctl.train.replay_files import ReplayFiles
from gsctl.train.run_folder import (
    TrainingError,
    deferred_interrupts,
)
from gsctl.train.tensorboard_log import LogView

RUNNING_WINDOW = 50
"""Episodes averaged by the progress display's running success rates."""

DEMO_CATEGORY = "demo"
"""Category name that seeds the demonstration episodes (no training or evaluation scene)."""
DEMO_RULES = "guard"
"""The evaluation rules the demonstrating heuristic follows (its default in evaluation)."""
DEMO_SAVE_EVERY = 100
"""Demonstration updates between two checkpoints of the demonstration phase."""


class TrainingInterrupted(Exception):
    """Ctrl-C during training; the latest checkpoint is intact."""

    def __init__(self, run_dir: Path, episode: int) -> None:
        super().__init__(f"interrupted; {episode} episodes are saved in {run_dir}")
        self.run_dir = run_dir
        self.episode = episode


@dataclass
class EpisodeReport:
    """What the progress display shows after each episode."""

    episode: int
    """Index of the episode that just finished."""
    episodes: int
    """Total episodes of the run."""
    row: dict[str, Any]
    """Its episodes.csv row."""
    running_success: float
    """Mean success rate over the last RUNNING_WINDOW episodes."""
    running_grasp: float
    """Mean grasp success over the last RUNNING_WINDOW episodes (NaN if no grasps)."""


def epsilon_for(config: Config, episode: int) -> float:
    """Linear decay from epsilon_start to epsilon_end over epsilon_decay_episodes."""
    t = config.train
    frac = min(1.0, episode / max(1, t.epsilon_decay_episodes))
    return t.epsilon_start + frac * (t.epsilon_end - t.epsilon_start)


def resolve_device(name: str) -> torch.device:
    """'auto' -> cuda when available else cpu; 'cuda' without a GPU raises TrainingError."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise TrainingError("--device cuda: no CUDA device is available; use cpu or auto")
    if name not in ("cpu", "cuda"):
        raise TrainingError(f"--device: unknown device {name!r}; expected auto, cpu or cuda")
    return torch.device(name)


class Trainer(EpisodeHook):
    """One training run in one folder; `run()` trains until config.train.episodes.

    It watches its own episodes as their hook: after every action it builds the
    transition, makes the learner's update and writes the steps.csv row.
    """

    def __init__(
        self,
        config: Config,
        run_dir: Path,
        resume: bool = False,
        episodes: int | None = None,
        actors: int | None = None,
    ) -> None:
        """Args:
        config: the run's configuration (on resume only its preset and device are used).
        run_dir: the run folder.
        resume: continue the run in `run_dir` from its latest checkpoint.
        episodes: on resume, a new total episode budget (None keeps the stored one).
        actors: on resume, a new number of actors (None keeps the stored one).
        """
        self.run_dir = Path(run_dir)
        self.ckpt_dir = self.run_dir / "checkpoints"
        self.replay_files = ReplayFiles(self.ckpt_dir)
        self.device = resolve_device(config.train.device)
        if resume:
            config = self._resume_config(config, episodes, actors)
        elif (self.run_dir / "config.json").exists():
            raise TrainingError(
                f"{self.run_dir}: already holds a run; use --resume to continue it "
                "or choose another --run-dir"
            )
        self.config = config
        self.learner = build_learner(config, self.device)
        self.rng = np.random.default_rng(config.train.seed)
        self.episode = 0
        self.wall_s = 0.0
        self.history: deque[dict[str, Any]] = deque(maxlen=RUNNING_WINDOW)
        self.epsilon = epsilon_for(config, self.episode)
        """Exploration probability of the episode being run."""
        self.losses: list[float] = []
        """Update losses of the episode being run."""
        self.waited_s = 0.0
        """With actors: wall seconds this process spent waiting for an episode to learn
        from (not saved; the throughput benchmark reads it)."""
        self.played_s = 0.0
        """With actors: the actors' wall seconds for the episodes learned (not saved)."""
        self.actors_wall_s = 0.0
        """With actors: wall seconds of this process's actors run so far, Ray's start
        included (not saved)."""
        self.views: list[LogView] = []
        """Views of the logs (TensorBoard) shown every steps.csv and episodes.csv row."""
        self.log: Callable[[str], None] = lambda line: None
        """Receives a line per demonstration episode and per demonstration checkpoint."""
        self.demo = {"episodes": 0, "updates": 0}
        """Demonstration episodes played and demonstration updates made (see the module
        docstring); saved in the checkpoints' progress."""
        self.replay_restarts: list[int] = []
        """Episodes at which a resume found no replay memory beside a latest.pt that had
        one (its files were not kept) and training went on with an empty memory; saved in
        the checkpoints' progress and written into the training card."""
        self.replay_restarted = False
        """This resume found no replay memory and starts with an empty one."""
        if resume:
            self._restore()
            # A new budget or number of actors is the run's from now on: a later --resume
            # without them keeps them.
            text = config.to_json() + "\n"
            if (self.run_dir / "config.json").read_text() != text:
                atomic_write_text(self.run_dir / "config.json", text)
        else:
            if config.train.init:
                self._warm_start(Path(config.train.init))
            self.run_dir.mkdir(parents=True, exist_ok=True)
            atomic_write_text(self.run_dir / "config.json", config.to_json() + "\n")

        def keep(row: dict[str, str]) -> bool:
            return int(row["episode"]) < self.episode

        self.steps_log = CsvLog(self.run_dir / "steps.csv", TRAIN_STEP_COLUMNS, keep)
        self.episodes_log = CsvLog(self.run_dir / "episodes.csv", TRAIN_EPISODE_COLUMNS, keep)

    def _resume_config(self, requested: Config, episodes: int | None, actors: int | None) -> Config:
        path = self.run_dir / "config.json"
        if not path.is_file():
            raise TrainingError(f"{self.run_dir}: no config.json here; nothing to resume")
        if not (self.ckpt_dir / "latest.pt").is_file():
            raise TrainingError(f"{self.run_dir}: no checkpoints/latest.pt; nothing to resume")
        try:
            stored = Config.from_dict(json.loads(path.read_text()), source=str(path))
        except (json.JSONDecodeError, ConfigError) as exc:
            raise TrainingError(f"{path}: not a gsctl run configuration ({exc})") from None
        if stored.preset != requested.preset:
            raise TrainingError(
                f"{self.run_dir}: this run uses preset {stored.preset!r}, not {requested.preset!r}"
            )
        # Only the budget, the device and the actors may change on resume; the method stays.
        train: dict[str, Any] = {"device": requested.train.device}
        if episodes is not None:
            train["episodes"] = episodes
        if actors is not None:
            train["actors"] = actors
        return stored.with_overrides(train=train)

    def _restore(self) -> None:
        latest = self.ckpt_dir / "latest.pt"
        data = load_checkpoint(latest, map_location=str(self.device))
        if data["config"].get("preset") != self.config.preset:
            raise CheckpointError(f"{latest}: checkpoint of another preset")
        if "learner" not in data:
            raise CheckpointError(
                f"{latest}: weights only (no optimizer or counters), so the run cannot be "
                f"resumed; start a new run from it with --init {latest}"
            )
        learner_state = dict(data["learner"])
        progress = data["progress"]
        replay = self.replay_files.load(progress["episode"], progress.get("replay_token"))
        self.replay_restarts = [int(e) for e in progress.get("replay_restarts", [])]
        if replay is not None:
            learner_state["replay"] = replay["replay"]
        elif "replay_token" in progress:
            self.replay_restarted = True
            if self.replay_restarts[-1:] != [int(progress["episode"])]:  # resumed there again
                self.replay_restarts.append(int(progress["episode"]))
        learner_state["network"] = data["model"]
        try:
            self.learner.load_state_dict(learner_state)
        except (RuntimeError, KeyError, ValueError) as exc:
            raise CheckpointError(f"{latest}: does not fit this run's network ({exc})") from None
        self.episode = int(progress["episode"])
        self.wall_s = float(progress["wall_s"])
        self.rng.bit_generator.state = progress["rng"]
        torch.set_rng_state(progress["torch_rng"])
        self.history.extend(progress.get("history", []))
        # A checkpoint without the counters was written before any demonstration phase.
        train = self.config.train
        done = {"episodes": train.demo_episodes, "updates": train.demo_updates}
        self.demo = {k: int(v) for k, v in progress.get("demo", done).items()}

    def _warm_start(self, path: Path) -> None:
        data = load_checkpoint(path, map_location=str(self.device))
        stored = checkpoint_config(data, path)
        for section in ("workspace", "model"):
            if getattr(stored, section) != getattr(self.config, section):
                raise CheckpointError(
                    f"{path}: its {section} settings differ from this run's "
                    f"(preset {stored.preset!r}); --init needs the same network"
                )
        if stored.train.method != self.config.train.method:
            raise CheckpointError(
                f"{path}: a {stored.train.method!r} checkpoint, not {self.config.train.method!r}"
            )
        try:
            self.learner.qnet.load_state_dict(data["model"])
        except (RuntimeError, KeyError) as exc:
            raise CheckpointError(f"{path}: does not fit this run's network ({exc})") from None
        if getattr(self.learner, "target_net", None) is not None:
            self.learner.sync_target()
        progress = data.get("progress", {})
        self.episode = int(progress.get("episode", 0))
        self.wall_s = float(progress.get("wall_s", 0.0))
        self.learner.iteration = int(progress.get("iteration", 0))
        # A fresh stream per warm start keeps the run reproducible from (seed, checkpoint).
        self.rng = np.random.default_rng([self.config.train.seed, self.episode])

    def _save(self, numbered: bool = True) -> None:
        """latest.pt and the replay files, and (`numbered`, every checkpoint_every episodes)
        the numbered weights."""
        progress = {
            "episode": self.episode,
            "iteration": int(self.learner.iteration),
            "wall_s": self.wall_s,
            "torch_threads": torch.get_num_threads(),
            "machine": {k: v for k, v in machine_card().items() if k != "torch_threads"},
            "rng": self.rng.bit_generator.state,
            "torch_rng": torch.get_rng_state(),
            "history": list(self.history),
            "demo": dict(self.demo),
            "replay_restarts": list(self.replay_restarts),
        }
        learner_state = self.learner.state_dict()
        replay = learner_state.pop("replay", None)
        learner_state.pop("network", None)  # stored once, as the checkpoint's "model"
        if replay is not None:
            # The replay index first: latest.pt, written last, names the index it belongs to.
            progress["replay_token"] = self.replay_files.save(self.episode, replay)
        payload = checkpoint_payload(
            self.config, self.learner.qnet.state_dict(), learner_state, progress
        )
        save_torch(payload, self.ckpt_dir / "latest.pt")
        every = self.config.train.checkpoint_every
        if numbered and every > 0 and self.episode % every == 0:
            numbered = {k: v for k, v in payload.items() if k != "learner"}
            save_torch(numbered, self.ckpt_dir / f"episode_{self.episode:05d}.pt")

    def run_episode(self) -> dict[str, Any]:
        """Train through one episode; log its steps; return its episodes.csv row."""
        cfg = self.config
        self.epsilon = epsilon_for(cfg, self.episode)
        self.losses: list[float] = []
        seed = episode_seed(cfg.train.seed, TRAIN_CATEGORY, self.episode)
        policy = EpsilonGreedyPolicy(self.learner, self.epsilon)
        version = int(self.learner.iteration)
        result = run_episode(
            self.env, policy, seed, training_reset_options(cfg, seed), self.rng, hooks=(self,)
        )
        metrics = episode_metrics(result.objects, result.outcomes)
        row = {
            "episode": self.episode,
            **{k: metrics[k] for k in TRAIN_EPISODE_COLUMNS if k in metrics},
            "epsilon": self.epsilon,
            "wall_s": result.wall_s,
            "iterations": int(self.learner.iteration),
            "loss_mean": float(np.mean(self.losses)) if self.losses else float("nan"),
            "actor": "",
            "weights_version": version,
            "node": "",
        }
        self.wall_s += result.wall_s
        return row

    def on_step(self, env: GraspSlideEnv, policy: Policy, step: Step) -> None:
        """The learner's update on the step's transition, and its steps.csv row."""
        # The decision was made on the weights before this step's update.
        played = PlayedStep.of(step, self.config.rewards, int(self.learner.iteration))
        loss, row = self._train_on(played, step.index, self.episode, self.epsilon, "")
        self.losses.append(loss)
        self._log_step(row)

    def _train_on(
        self, step: PlayedStep, index: int, episode: int, epsilon: float, actor: int | str
    ) -> tuple[float, dict[str, Any]]:
        """`updates_per_step` learner updates for one transition; the first update's loss
        and the transition's steps.csv row."""
        progress = self.episode / max(1, self.config.train.episodes)
        loss = float(self.learner.update(step.transition, progress, step.future))
        for _ in range(self.config.train.updates_per_step - 1):
            self.learner.update(None, progress)
        action, outcome = step.transition.action, step.outcome
        row = {
            "episode": episode,
            "step": index,
            "action": action.name,
            "rotation": action.rotation,
            "row": action.row,
            "col": action.col,
            "q_value": step.q_value,
            "reward": step.transition.reward,
            "grasped": outcome.grasped,
            "placed": outcome.placed,
            "changed": outcome.changed,
            "epsilon": epsilon,
            "loss": loss,
            "explored": step.explored,
            "iteration": int(self.learner.iteration),
            "reason": outcome.reason,
            "actor": actor,
            "weights_version": step.weights_version,
            "outcome": outcome_label(outcome),
            "objects_before": step.objects_before,
            "target": step.target,
        }
        return loss, row

    def _log_step(self, row: dict[str, Any]) -> None:
        """Write a steps.csv row and show it to the views."""
        self.steps_log.write(row)
        for view in self.views:
            view.step(row)

    def _finish_episode(
        self,
        row: dict[str, Any],
        on_episode: Callable[[EpisodeReport], None] | None,
        steps: Sequence[dict[str, Any]] = (),
    ) -> None:
        """Log a finished episode (and `steps`, its steps.csv rows not yet written), count
        it and save the checkpoint."""
        with deferred_interrupts():
            for step in steps:
                self._log_step(step)
            self.episodes_log.write(row)
            self.history.append(
                {"success_rate": row["success_rate"], "grasp_success": row["grasp_success"]}
            )
            self.episode += 1
            self._save()
        for view in self.views:
            view.episode(row)
        if on_episode is not None:
            on_episode(self._report(row))

    def run(
        self,
        on_episode: Callable[[EpisodeReport], None] | None = None,
        address: str | None = None,
        stop: Callable[[], bool] | None = None,
    ) -> int:
        """Train until config.train.episodes; returns the number of episodes done.

        Args:
            on_episode: called after every finished episode.
            address: with `train.actors`, the Ray cluster to join (None: a local one).
            stop: asked after every finished episode; True ends the run there.

        Raises:
            TrainingInterrupted: on Ctrl-C; everything up to the last finished
                episode is saved.
            ClusterError: with actors, the Ray cluster cannot be reached.
        """
        try:
            if self.demo_pending():
                self._run_demos()
            if self.config.train.actors > 0:
                self._run_with_actors(on_episode, address, stop)
            else:
                self._run_sequential(on_episode, stop)
        except KeyboardInterrupt:
            raise TrainingInterrupted(self.run_dir, self.episode) from None
        finally:
            self.steps_log.close()
            self.episodes_log.close()
            for view in self.views:
                view.close()
        return self.episode

    def demo_pending(self) -> bool:
        """Whether demonstration episodes or updates are still to come."""
        train = self.config.train
        return train.demo_episodes > 0 and (
            self.demo["episodes"] < train.demo_episodes or self.demo["updates"] < train.demo_updates
        )

    def _run_demos(self) -> None:
        """The demonstration phase (see the module docstring), from where it stopped."""
        cfg = self.config
        total, updates = cfg.train.demo_episodes, cfg.train.demo_updates
        if not (self.ckpt_dir / "latest.pt").is_file():
            self._save(numbered=False)  # a stop inside the first demonstration resumes too
        if self.demo["episodes"] < total:
            env = GraspSlideEnv(cfg, seed=cfg.train.seed)
            policy = HeuristicPolicy(cfg, parse_rules(DEMO_RULES).build(cfg, candidates=True))

            def keep(row: dict[str, str]) -> bool:
                return int(row["demo_episode"]) < self.demo["episodes"]

            try:
                with CsvLog(self.run_dir / "demo.csv", DEMO_COLUMNS, keep) as log:
                    while self.demo["episodes"] < total:
                        self._demonstrate(env, policy, log)
            finally:
                env.close()
        progress = self.episode / max(1, cfg.train.episodes)
        losses: list[float] = []
        clock = time.perf_counter()
        while self.demo["updates"] < updates:
            losses.append(float(self.learner.update(None, progress)))
            self.demo["updates"] += 1
            if self.demo["updates"] % DEMO_SAVE_EVERY == 0 or self.demo["updates"] == updates:
                now = time.perf_counter()
                self.wall_s += now - clock  # the run's wall clock counts the phase too
                clock = now
                with deferred_interrupts():
                    self._save(numbered=False)
                self.log(
                    f"demonstration updates {self.demo['updates']}/{updates}: loss "
                    f"{np.nanmean(losses):.4f} (since the last line)"
                )
                losses = []

    def _demonstrate(self, env: GraspSlideEnv, policy: HeuristicPolicy, log: CsvLog) -> None:
        """One demonstration episode into the replay memory, its demo.csv row, a checkpoint."""
        cfg = self.config
        index = self.demo["episodes"]
        seed = episode_seed(cfg.train.seed, DEMO_CATEGORY, index)
        collector = _Demonstrations(cfg)
        rng = np.random.default_rng(seed)  # the heuristic draws nothing; the loop wants one
        result = run_episode(
            env, policy, seed, training_reset_options(cfg, seed), rng, hooks=(collector,)
        )
        metrics = episode_metrics(result.objects, result.outcomes)
        row = {
            "demo_episode": index,
            "seed": seed,
            **{k: metrics[k] for k in DEMO_COLUMNS if k in metrics},
            "reward_sum": float(sum(t.reward for t in collector.transitions)),
            "wall_s": result.wall_s,
        }
        self.wall_s += result.wall_s
        with deferred_interrupts():
            for transition in collector.transitions:
                self.learner.replay.add(transition)  # the largest priority: replayed soon
            log.write(row)
            self.demo["episodes"] += 1
            self._save(numbered=False)
        self.log(
            f"demonstration {index + 1}/{cfg.train.demo_episodes}: placed {row['placed']}/"
            f"{row['objects']} in {row['actions']} actions ({len(self.learner.replay)} "
            "transitions in replay)"
        )

    def _run_sequential(
        self, on_episode: Callable[[EpisodeReport], None] | None, stop: Callable[[], bool] | None
    ) -> None:
        self.env = GraspSlideEnv(self.config, seed=self.config.train.seed)
        try:
            while self.episode < self.config.train.episodes:
                self._finish_episode(self.run_episode(), on_episode)
                if stop is not None and stop():
                    break
        finally:
            self.env.close()

    def _publish(self, pool: ActorPool) -> None:
        """The learner's weights to the actors, as version `learner.iteration`."""
        weights = {k: v.detach().cpu() for k, v in self.learner.qnet.state_dict().items()}
        pool.publish(weights, int(self.learner.iteration))

    def _run_with_actors(
        self,
        on_episode: Callable[[EpisodeReport], None] | None,
        address: str | None,
        stop: Callable[[], bool] | None,
    ) -> None:
        """Actors play the episodes; this process trains on every transition as it
        arrives and logs the episodes in order (see gsctl.train.actors)."""
        cfg = self.config
        total = cfg.train.episodes
        actors = checked_actors(cfg.train.actors, address)
        started = time.perf_counter()
        with ray_session(address, usable_cpus()):
            pool = ActorPool(cfg, actors)
            self._publish(pool)
            handed_out = self.episode
            flights: dict[int, _InFlight] = {}
            ended: dict[int, tuple[_InFlight, ActorEvent]] = {}

            def hand_out() -> None:
                nonlocal handed_out
                while pool.idle and handed_out < total:
                    seed = episode_seed(cfg.train.seed, TRAIN_CATEGORY, handed_out)
                    epsilon = epsilon_for(cfg, handed_out)
                    pool.start(handed_out, seed, training_reset_options(cfg, seed), epsilon)
                    flights[handed_out] = _InFlight(epsilon)
                    handed_out += 1

            try:
                clock = time.perf_counter()
                while self.episode < total:
                    hand_out()
                    waiting = time.perf_counter()
                    events = pool.poll(timeout=None)
                    self.waited_s += time.perf_counter() - waiting
                    for event in events:
                        flight = flights[event.episode]
                        if event.item is None:  # its actor died: the episode starts again
                            flights[event.episode] = _InFlight(flight.epsilon)
                        elif isinstance(event.item, EpisodeEnd):
                            ended[event.episode] = (flights.pop(event.episode), event)
                            self.played_s += event.item.wall_s
                            hand_out()  # its actor is idle: give it work before training
                        else:
                            self._train_in_flight(flight, event)
                            if self.learner.iteration - pool.version >= cfg.train.publish_every:
                                self._publish(pool)
                    stopped = False
                    while self.episode in ended and not stopped:
                        flight, event = ended.pop(self.episode)
                        now = time.perf_counter()
                        self.wall_s += now - clock
                        clock = now
                        row = self._episode_row(flight, event)
                        self._finish_episode(row, on_episode, flight.rows)
                        stopped = stop is not None and stop()
                    self.actors_wall_s = time.perf_counter() - started
                    if stopped:
                        break
            finally:
                pool.close()

    def _train_in_flight(self, flight: _InFlight, event: ActorEvent) -> None:
        """Train on a step of an episode in flight; keep its row for the episode's end."""
        step = event.item
        assert isinstance(step, PlayedStep)
        index = len(flight.outcomes)
        loss, row = self._train_on(step, index, event.episode, flight.epsilon, event.actor)
        if not flight.rows:
            flight.weights_version = step.weights_version
        flight.rows.append(row)
        flight.outcomes.append(step.outcome)
        flight.losses.append(loss)

    def _episode_row(self, flight: _InFlight, event: ActorEvent) -> dict[str, Any]:
        """The episodes.csv row of an episode an actor has ended."""
        end = event.item
        assert isinstance(end, EpisodeEnd)
        metrics = episode_metrics(end.objects, flight.outcomes)
        return {
            "episode": event.episode,
            **{k: metrics[k] for k in TRAIN_EPISODE_COLUMNS if k in metrics},
            "epsilon": flight.epsilon,
            "wall_s": end.wall_s,
            "iterations": int(flight.rows[-1]["iteration"]) if flight.rows else "",
            "loss_mean": float(np.mean(flight.losses)) if flight.losses else float("nan"),
            "actor": event.actor,
            "weights_version": flight.weights_version,
            "node": end.node,
        }

    def _report(self, row: dict[str, Any]) -> EpisodeReport:
        sr = [h["success_rate"] for h in self.history]
        gs = [h["grasp_success"] for h in self.history if h["grasp_success"] == h["grasp_success"]]
        return EpisodeReport(
            episode=self.episode - 1,
            episodes=self.config.train.episodes,
            row=row,
            running_success=float(np.mean(sr)) if sr else float("nan"),
            running_grasp=float(np.mean(gs)) if gs else float("nan"),
        )


@dataclass
class _InFlight:
    """What the learner keeps of an episode an actor is playing."""

    epsilon: float
    """Its exploration probability."""
    rows: list[dict[str, Any]] = field(default_factory=list)
    """steps.csv rows of the steps trained on, written when the episode is."""
    outcomes: list[Outcome] = field(default_factory=list)
    """Outcome of every step trained on."""
    losses: list[float] = field(default_factory=list)
    """Update loss of every step trained on."""
    weights_version: int = -1
    """The weights' version of its first action."""


class _Demonstrations(EpisodeHook):
    """Keeps every transition of a demonstration episode, with its real reward."""

    def __init__(self, config: Config) -> None:
        self.config = config
        self.transitions: list[Transition] = []

    def on_step(self, env: GraspSlideEnv, policy: Policy, step: Step) -> None:
        self.transitions.append(PlayedStep.of(step, self.config.rewards).transition)
