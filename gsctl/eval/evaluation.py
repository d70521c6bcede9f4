"""Greedy evaluation: the episodes of a protocol, their rows, and the summaries.

Metrics (docs/formats.md has one definition each; gsctl.loop.rollout.episode_metrics computes
them): success rate, grasp success, completion and action efficiency per episode; a
summary row averages each over the episodes where it is defined, with a 95% confidence
half-width (1.96 standard errors) beside it.

Reproducibility: episode i of category c under seed s always gets the same scene
and the same policy random stream, whichever policy runs and however many worker
processes share the work (`gsctl.loop.rollout.episode_seed`).

Every row carries the evaluation rules that acted (`rules`), so a figure is never
separated from them.
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import ray
import torch

from gsctl.agents.factory import build_learner_for
from gsctl.agents.greedy import GreedyQPolicy
from gsctl.agents.heuristic import HeuristicPolicy, RandomPolicy
from gsctl.agents.policy import Decision, Observation, Policy, epsilon_greedy
from gsctl.agents.replay import Transition
from gsctl.agents.rules import PAPER, parse_rules
from gsctl.core.cluster import node_id, ray_session
from gsctl.core.config import (
    BLOCKS,
    COMPLICATED,
    DENSITIES,
    EVAL_DENSITIES,
    OBJECT_SETS,
    PACKED,
    POLICIES,
    SCENARIO_SETS,
    SETTLED_SCENES,
    VPG_RANDOM,
    Z95,
    Config,
    ConfigError,
    clutter_category,
    clutter_of,
)
from gsctl.core.errors import GsctlError
from gsctl.core.presets import preset, with_feed
from gsctl.core.settings import with_settings
from gsctl.loop.rollout import (
    EpisodeHook,
    Step,
    episode_metrics,
    episode_seed,
    run_episode,
    step_fields,
)
from gsctl.model.qnet import QNetwork
from gsctl.scenes import object_sets
from gsctl.scenes.scenarios import load_scenario, scenario_set_files, vpg_meshes
from gsctl.scenes.shape_geometry import MESH, ObjectSpec, object_size
from gsctl.sim.env import GraspSlideEnv
from gsctl.train.checkpoints import DEFAULT_CHECKPOINT, CheckpointError, load_learned


class EvaluationError(GsctlError):
    """Bad evaluation input (unknown density or policy, missing files); the message names it."""


WORKER_RETRIES = 3
"""Times an episode is started on a fresh worker after its worker process died."""


@dataclass(frozen=True)
class EpisodeJob:
    """One evaluation episode to run."""

    category: str
    """Density name, a scenario set ('complicated', 'vpg-hard'), 'vpg-random' or 'scenario'."""
    scenario: str
    """Scenario file path, empty for random scenes."""
    episode: int
    """Episode index within the category."""
    seed: int
    """Seed of the scene and of the policy's random stream."""


def _mean_ci(values: Sequence[float]) -> tuple[float, float]:
    finite = [float(v) for v in values if v is not None and not math.isnan(float(v))]
    if not finite:
        return math.nan, math.nan
    mean = sum(finite) / len(finite)
    if len(finite) < 2:
        return mean, math.nan
    std = float(np.std(finite, ddof=1))
    return mean, Z95 * std / math.sqrt(len(finite))


def summarize(rows: Sequence[dict[str, Any]], categories: Sequence[str]) -> list[dict[str, Any]]:
    """One summary row per category (in the given order) from episode rows."""
    summary = []
    for category in categories:
        mine = [r for r in rows if r["category"] == category]
        if not mine:
            continue
        sr, sr_ci = _mean_ci([r["success_rate"] for r in mine])
        gs, gs_ci = _mean_ci([r["grasp_success"] for r in mine])
        comp, comp_ci = _mean_ci([1.0 if r["completed"] else 0.0 for r in mine])
        eff, eff_ci = _mean_ci([r["action_efficiency"] for r in mine])
        summary.append(
            {
                "category": category,
                "episodes": len(mine),
                "success_rate": sr,
                "grasp_success": gs,
                "completion": comp,
                "action_efficiency": eff,
                "success_rate_ci95": sr_ci,
                "grasp_success_ci95": gs_ci,
                "completion_ci95": comp_ci,
                "action_efficiency_ci95": eff_ci,
                "actions_mean": float(np.mean([r["actions"] for r in mine])),
                "wall_s_mean": float(np.mean([r["wall_s"] for r in mine])),
                "rules": mine[0].get("rules", ""),
            }
        )
    return summary


def plan_jobs(
    densities: Sequence[str],
    scenarios: Sequence[Path],
    episodes: int,
    seed: int,
    complicated_files: Sequence[Path] | None = None,
    set_files: Mapping[str, Sequence[Path]] | None = None,
) -> list[EpisodeJob]:
    """The episodes of an evaluation, in a fixed order.

    Random densities (of any object set: `min`, `random-min`; and `vpg-random`) get
    `episodes` episodes each. A scenario-set category (gsctl.core.config.SCENARIO_SETS)
    runs its files: `complicated` cycles through
    them for max(episodes, number of files) episodes so every file runs at least once;
    `vpg-hard` runs every file `episodes` times, round after round through the files.
    Each `--scenario` file gets `episodes` episodes.

    Args:
        set_files: the files of each scenario-set category in `densities`;
            `complicated_files` stands for `set_files["complicated"]`.
    """
    files_of = dict(set_files or {})
    if complicated_files is not None:
        files_of.setdefault(COMPLICATED, list(complicated_files))
    jobs: list[EpisodeJob] = []
    for density in densities:
        if density in SCENARIO_SETS:
            files = list(files_of.get(density) or [])
            if not files:
                raise EvaluationError(f"--density {density}: no scenario files found")
            per_file = SCENARIO_SETS[density].per_file
            count = episodes * len(files) if per_file else max(episodes, len(files))
            for i in range(count):
                path = files[i % len(files)]
                jobs.append(EpisodeJob(density, str(path), i, episode_seed(seed, density, i)))
        elif clutter_of(density) is not None or density in (PACKED, VPG_RANDOM):
            for i in range(episodes):
                jobs.append(EpisodeJob(density, "", i, episode_seed(seed, density, i)))
        else:
            raise EvaluationError(
                f"--density: unknown density {density!r}; expected one of "
                f"{', '.join(EVAL_DENSITIES)}"
            )
    for path in scenarios:
        name = f"scenario:{Path(path).stem}"
        for i in range(episodes):
            jobs.append(EpisodeJob("scenario", str(path), i, episode_seed(seed, name, i)))
    return jobs


def plan_evaluation(
    densities: Sequence[str],
    scenarios: Sequence[Path],
    episodes: int,
    seed: int,
    object_set: str = BLOCKS,
) -> tuple[list[EpisodeJob], list[str]]:
    """The episodes and summary categories of an evaluation of densities and files.

    Every scenario file (given, or of a scenario-set category such as `complicated`),
    every mesh of `vpg-random` and every object of the object sets used is validated
    first, so a bad file stops the evaluation before any episode runs.

    Args:
        densities: the categories (EVAL_DENSITIES, or clutter categories such as
            `random-min`).
        scenarios: scenario files.
        episodes: episodes per category (`plan_jobs`).
        seed: the evaluation seed.
        object_set: what the random clutter densities (min, medium, max) are made of:
            their categories become `clutter_category(object_set, density)`.

    Returns:
        The jobs (`plan_jobs`) and the categories of the summary, in order.

    Raises:
        ScenarioError: a scenario file or mesh that does not load.
        MeshError: an object of an object set that cannot be read or fitted.
        EvaluationError: an unknown density or object set.
    """
    if object_set not in OBJECT_SETS:
        raise EvaluationError(
            f"unknown object set {object_set!r}; expected one of {', '.join(OBJECT_SETS)}"
        )
    densities = [clutter_category(object_set, d) if d in DENSITIES else d for d in densities]
    clutter = [clutter_of(d) for d in densities]
    for chosen in dict.fromkeys(found[0] for found in clutter if found is not None):
        object_sets.object_set(chosen).check()
    for path in scenarios:
        load_scenario(path)
    set_files = {d: scenario_set_files(d) for d in densities if d in SCENARIO_SETS}
    for files in set_files.values():
        for path in files:
            load_scenario(path)
    if VPG_RANDOM in densities:
        for mesh in vpg_meshes():
            object_size(ObjectSpec(MESH, (0.0, 0.0, 0.0), mesh=str(mesh)))
    jobs = plan_jobs(densities, scenarios, episodes, seed, set_files=set_files)
    return jobs, [*densities, *(["scenario"] if scenarios else [])]


def plan_novel(
    object_sets: Sequence[str], episodes: int, seed: int
) -> tuple[list[EpisodeJob], list[str]]:
    """The episodes and summary categories of `gsctl test-novel`: Table 1's densities (min,
    medium, max) on each object set in turn, `episodes` each (`random-min`, ...).

    Raises:
        EvaluationError: an unknown object set.
        MeshError: an object of a set that cannot be read or fitted.
    """
    for name in object_sets:
        if name not in OBJECT_SETS:
            raise EvaluationError(
                f"--object-set: expected one of {', '.join(OBJECT_SETS)}, got {name!r}"
            )
    chosen = dict.fromkeys(object_sets)
    return plan_evaluation([clutter_category(s, d) for s in chosen for d in DENSITIES], [],
                           episodes, seed)  # fmt: skip


def reset_options(job: EpisodeJob) -> dict[str, Any]:
    """The env.reset options that build this job's scene."""
    if job.scenario:
        return {"scenario": job.scenario}
    return {"density": job.category}


@dataclass(frozen=True)
class PolicySpec:
    """What policy to evaluate; picklable so worker processes can rebuild it."""

    kind: str
    """'learned', 'heuristic' or 'random'."""
    config: Config
    """Configuration of the environment (and network, for 'learned')."""
    checkpoint: str = ""
    """Checkpoint path for 'learned'."""
    device: str = "cpu"
    """Torch device for 'learned'."""
    learn: bool = False
    """Test-time learning for 'learned'."""
    settings: tuple[str, ...] = ()
    """The `--set section.field=value` overrides applied to `config` (run.json)."""


def policy_spec(
    policy: str,
    checkpoint: Path | None,
    preset_name: str,
    device: str = "auto",
    rules: str | None = None,
    learn: bool = False,
    gui: bool = False,
    feed: str | None = None,
    settings: Sequence[str] = (),
    object_set: str | None = None,
) -> PolicySpec:
    """The PolicySpec an evaluation command asks for.

    Args:
        policy: one of POLICIES.
        checkpoint: the learned policy's file (None: the shipped one).
        preset_name: the preset of the heuristic and random policies (a learned policy
            runs in its checkpoint's configuration).
        device: torch device of a learned policy ('auto' evaluates on the CPU).
        rules: evaluation rules (a gsctl.agents.rules spec); None keeps the checkpoint's
            (learned) or the preset's (heuristic, random).
        learn: test-time learning.
        gui: open PyBullet's window.
        feed: how the scenes' objects enter ("drop" or "belt"); None keeps the
            checkpoint's (learned) or the preset's.
        settings: `section.field=value` overrides of that configuration, applied last
            (a learned policy's `model` section is its checkpoint's and cannot be set).
        object_set: `sim.object_set` of the evaluation (None: blocks, whatever set a
            learned policy was trained on; `settings` may still set it).

    Raises:
        CheckpointError: the checkpoint is missing or unusable.
        ConfigError: unknown preset or bad rules.
        EvaluationError: unknown policy.
    """
    if policy not in POLICIES:
        raise EvaluationError(f"--policy: unknown policy {policy!r}; expected one of {POLICIES}")
    path = ""
    if policy == "learned":
        chosen = checkpoint or DEFAULT_CHECKPOINT
        if not Path(chosen).is_file():
            hint = (
                " (no shipped policy yet; train one with gsctl train)" if checkpoint is None else ""
            )
            raise CheckpointError(f"--checkpoint: {chosen} not found{hint}")
        config, _ = load_learned(chosen, "cpu")
        path = str(chosen)
        device = "cpu" if device == "auto" else device
    else:
        config = preset(preset_name)
        device = "cpu"
    overrides: dict[str, Any] = {"learn": learn}
    if rules is not None:
        overrides["rules"] = parse_rules(rules).spec
    config = with_feed(config.with_overrides(eval=overrides), feed)
    if object_set is not None:
        config = with_settings(config, [(f"sim.object_set={object_set}", "--object-set")])
    elif config.sim.object_set != BLOCKS:
        # The objects are the evaluation's to choose, as its scenes are: not the training's.
        config = config.with_overrides(sim={"object_set": BLOCKS})
    if gui:
        config = config.with_overrides(sim={"gui": True})
    for text in settings:
        if policy == "learned" and text.startswith("model."):
            raise ConfigError(
                f"--set {text.partition('=')[0]}: a learned policy's network is its "
                "checkpoint's; set sim, rewards, train or eval fields"
            )
    config = with_settings(config, settings)
    if "eval.rules" in {text.partition("=")[0] for text in settings}:
        config = config.with_overrides(eval={"rules": parse_rules(config.eval.rules).spec})
    return PolicySpec(
        kind=policy,
        config=config,
        checkpoint=path,
        device=device,
        learn=learn,
        settings=tuple(settings),
    )


def policy_rules(spec: PolicySpec) -> str:
    """The canonical spec of the evaluation rules that act for `spec` (docs/rules.md).

    A learned policy applies all of `config.eval.rules`, the heuristic those that apply
    to candidate lists (the guard); the random policy and test-time learning none.

    Raises:
        ConfigError: `config.eval.rules` does not parse.
    """
    rules = parse_rules(spec.config.eval.rules, "eval.rules")
    if spec.kind == "learned" and not spec.learn:
        return rules.spec
    if spec.kind == "heuristic":
        return rules.only_candidates().spec
    return PAPER


class TestTimeLearner(EpisodeHook):
    """Greedy policy that keeps learning during evaluation, as VPG does at test time.

    Every episode starts from the checkpoint's weights (so episodes stay independent
    and reproducible whatever the worker count); within an episode each action is
    followed by one learner update at `config.eval.learn_lr` (its `on_step`, as the
    episode's hook), so an action that changed nothing loses value and is not repeated
    forever from the same state. It acts by the plain Eq. 3: no evaluation rule.
    """

    __test__ = False  # not a pytest class, whatever its name

    def __init__(self, config: Config, qnet: QNetwork, device: str) -> None:
        self.config = config.with_overrides(train={"lr": config.eval.learn_lr})
        self.initial = copy.deepcopy(qnet.state_dict())
        self.device = torch.device(device)
        self.learner = build_learner_for(self.config, qnet, self.device)
        self.last_q: np.ndarray | None = None

    def start_episode(self) -> None:
        """Back to the checkpoint's weights, fresh optimizer and empty replay memory."""
        self.learner.qnet.load_state_dict(self.initial)
        self.learner = build_learner_for(self.config, self.learner.qnet, self.device)

    def act(self, obs: Observation, rng: np.random.Generator) -> Decision:
        """Greedy decision (epsilon 0) on the current weights."""
        self.last_q = self.learner.q_maps(obs)
        return epsilon_greedy(self.last_q, 0.0, rng)

    def record_outcome(self, action: Any, outcome: Any) -> None:
        """Outcomes reach the weights through the update in `on_step`."""

    def on_step(self, env: GraspSlideEnv, policy: Policy, step: Step) -> None:
        """One learner update on the transition just made."""
        self.learner.update(
            Transition(
                step.obs["color"],
                step.obs["height"],
                step.decision.action,
                step.reward,
                step.next_obs["color"],
                step.next_obs["height"],
                step.terminated,
            )  # fmt: skip
        )


def build_policy(spec: PolicySpec) -> tuple[Policy, list[EpisodeHook]]:
    """The policy of a spec (loads the checkpoint for 'learned') and the hooks it needs
    on every episode (test-time learning updates through one)."""
    rules = parse_rules(spec.config.eval.rules, "eval.rules")
    if spec.kind == "heuristic":
        return HeuristicPolicy(spec.config, rules.build(spec.config, candidates=True)), []
    if spec.kind == "random":
        return RandomPolicy(spec.config), []
    if spec.kind == "learned":
        config, qnet = load_learned(spec.checkpoint, spec.device)
        config = config.with_overrides(eval=asdict(spec.config.eval))
        if spec.learn:
            learner = TestTimeLearner(config, qnet, spec.device)
            return learner, [learner]
        return GreedyQPolicy(qnet, rules.build(config)), []
    raise EvaluationError(f"--policy: unknown policy {spec.kind!r}; expected one of {POLICIES}")


class StepRows(EpisodeHook):
    """Collects the steps.csv fields of every action of an episode (`step_fields`)."""

    def __init__(self) -> None:
        self.rows: list[dict[str, Any]] = []

    def on_step(self, env: GraspSlideEnv, policy: Policy, step: Step) -> None:
        """Keep the step's fields."""
        self.rows.append(step_fields(step))


def evaluate_episode(
    env: GraspSlideEnv,
    policy: Policy,
    job: EpisodeJob,
    policy_name: str,
    rules: str,
    hooks: Sequence[EpisodeHook] = (),
) -> dict[str, Any]:
    """Run one greedy episode of `job` and return its episodes.csv row.

    The row's "steps" key (not an episodes.csv column) holds its steps.csv rows.
    """
    rng = np.random.default_rng(job.seed)
    steps = StepRows()
    result = run_episode(env, policy, job.seed, reset_options(job), rng, [*hooks, steps])
    objects = result.settled if job.category in SETTLED_SCENES else result.objects
    where = {
        "category": job.category,
        "scenario": Path(job.scenario).stem if job.scenario else "",
        "episode": job.episode,
        "seed": job.seed,
    }
    return {
        **where,
        **episode_metrics(objects, result.outcomes),
        "removed": result.removed,
        "policy": policy_name,
        "end": result.end,
        "rules": rules,
        "wall_s": result.wall_s,
        "node": "",
        "steps": [{**where, **fields} for fields in steps.rows],
    }


def _run_jobs(
    spec: PolicySpec,
    jobs: Sequence[EpisodeJob],
    hook: EpisodeHook | None = None,
    progress: Callable[[dict[str, Any]], None] | None = None,
) -> list[dict[str, Any]]:
    """The rows of `jobs` in this process; `hook` watches the first episode only."""
    policy, hooks = build_policy(spec)
    rules = policy_rules(spec)
    env = GraspSlideEnv(spec.config)
    rows = []
    try:
        for index, job in enumerate(jobs):
            watching = [*hooks, hook] if hook is not None and index == 0 else hooks
            rows.append(evaluate_episode(env, policy, job, spec.kind, rules, watching))
            if progress is not None:
                progress(rows[-1])
    finally:
        env.close()
    return rows


class EpisodeWorker:
    """A policy and an environment that play evaluation episodes (one Ray actor, torch
    on one thread)."""

    def __init__(self, spec: PolicySpec) -> None:
        torch.set_num_threads(1)
        self.spec = spec
        self.policy, self.hooks = build_policy(spec)
        self.rules = policy_rules(spec)
        self.env = GraspSlideEnv(spec.config)

    def play(self, job: EpisodeJob) -> dict[str, Any]:
        """The episodes.csv row of one job, naming the Ray node that played it."""
        row = evaluate_episode(self.env, self.policy, job, self.spec.kind, self.rules, self.hooks)
        return {**row, "node": node_id()}


def evaluate(
    spec: PolicySpec,
    jobs: Sequence[EpisodeJob],
    workers: int = 1,
    hook: EpisodeHook | None = None,
    progress: Callable[[dict[str, Any]], None] | None = None,
    address: str | None = None,
) -> list[dict[str, Any]]:
    """Run every job with the spec's policy and return the episode rows in job order.

    With `workers` > 1, that many Ray actors (each its own process, PyBullet client and
    policy) on a local Ray instance, or on the cluster at `address`, take the jobs one
    at a time as they become free; every episode is seeded on its own, so the rows are
    the same as with one worker. `progress` sees each row as its episode finishes.
    `hook` (pictures, videos) runs only in-process, on the first job.

    Raises:
        ClusterError: the cluster at `address` cannot be reached.
    """
    if workers <= 1 or len(jobs) <= 1:
        return _run_jobs(spec, jobs, hook, progress)
    workers = min(workers, len(jobs))
    rows: list[dict[str, Any] | None] = [None] * len(jobs)
    lost = [0] * len(jobs)
    with ray_session(address, workers):
        actor = ray.remote(num_cpus=1)(EpisodeWorker)
        idle = [actor.remote(spec) for _ in range(workers)]
        running: dict[Any, tuple[Any, int]] = {}
        waiting = list(range(len(jobs)))
        while waiting or running:
            while idle and waiting:
                worker, index = idle.pop(), waiting.pop(0)
                running[worker.play.remote(jobs[index])] = (worker, index)
            (ref,), _ = ray.wait(list(running), num_returns=1)
            worker, index = running.pop(ref)
            try:
                rows[index] = ray.get(ref)
            except ray.exceptions.RayActorError:
                # The worker process died (killed, out of memory): a new one plays the
                # episode again from its seed, so its row is the one it would have been.
                lost[index] += 1
                if lost[index] >= WORKER_RETRIES:
                    raise EvaluationError(
                        f"episode {jobs[index].episode} of {jobs[index].category}: its worker "
                        f"died {lost[index]} times; stopped"
                    ) from None
                idle.append(actor.remote(spec))
                waiting.insert(0, index)
                continue
            idle.append(worker)
            if progress is not None:
                progress(rows[index])
        for worker in idle:
            ray.kill(worker)
    return [row for row in rows if row is not None]


def clock(seconds: float) -> str:
    """Seconds as H:MM:SS, or M:SS under an hour."""
    minutes, secs = divmod(int(round(seconds)), 60)
    hours, minutes = divmod(minutes, 60)
    return f"{hours}:{minutes:02d}:{secs:02d}" if hours else f"{minutes}:{secs:02d}"


class ProgressLines:
    """One plain line per finished episode, for logs where no progress bar shows: what
    the episode did, how many of the run's episodes are done, and an estimate of the
    time left (the mean time per finished episode so far).

    Args:
        title: what the line starts with (the command, or the variant being evaluated).
        total: the episodes of the run.
        write: where each line goes.
    """

    def __init__(self, title: str, total: int, write: Callable[[str], None]) -> None:
        self.title = title
        self.total = total
        self.write = write
        self.done = 0
        self.start = time.perf_counter()

    def __call__(self, row: Mapping[str, Any]) -> None:
        """Report one finished episode's episodes.csv row."""
        self.done += 1
        elapsed = time.perf_counter() - self.start
        left = elapsed / self.done * (self.total - self.done)
        where = row["scenario"] or f"episode {row['episode']}"
        self.write(
            f"{self.title} {self.done}/{self.total}: {row['category']} {where}: placed "
            f"{row['placed']}/{row['objects']} in {row['actions']} actions, "
            f"{row['wall_s']:.0f} s; {clock(elapsed)} elapsed, about {clock(left)} left"
        )
