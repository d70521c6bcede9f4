"""Greedy evaluation episodes and their metrics (the paper's Table 1 and VPG's measures).

Metrics, one definition each (README, "Metrics"):
    success_rate      placed / actions, per episode (the paper's success rate);
    grasp_success     grasp_successes / grasps, per episode, where a grasp succeeds
                      when the jaw beam is broken after the lift (the object was
                      picked up, whether or not it reached the basket); undefined
                      (empty) for an episode without grasps;
    completed         1 when every object of the episode was placed;
    action_efficiency objects / actions, for completed episodes only (VPG).
A summary row averages each metric over the episodes where it is defined and
gives a 95% confidence half-width (1.96 standard errors) beside it.

Reproducibility: episode i of category c under seed s always gets the same scene
and the same policy random stream, whichever policy runs and however many worker
processes share the work (`episode_seed`).
"""

from __future__ import annotations

import math
import multiprocessing
import time
import zlib
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from gsctl.actions import GRASP
from gsctl.agents.clearance import mask_blocked_grasps, open_jaw_clearance
from gsctl.agents.policy import (
    Decision,
    GuardedPolicy,
    NullActionGuard,
    best_slide,
    failed_grasp_memory,
    greedy_with_margin,
    guard_for,
)
from gsctl.config import DENSITIES, PACKED, Config, ConfigError
from gsctl.errors import GsctlError
from gsctl.results import write_csv

EPISODE_COLUMNS: tuple[str, ...] = (
    "category",
    "scenario",
    "episode",
    "seed",
    "objects",
    "placed",
    "actions",
    "grasps",
    "grasp_successes",
    "slides",
    "slide_changes",
    "completed",
    "success_rate",
    "grasp_success",
    "wall_s",
    "action_efficiency",
    "removed",
    "policy",
    "end",
)
"""episodes.csv columns: the DESIGN.md contract first, then additions."""

SUMMARY_COLUMNS: tuple[str, ...] = (
    "category",
    "episodes",
    "success_rate",
    "grasp_success",
    "completion",
    "action_efficiency",
    "success_rate_ci95",
    "grasp_success_ci95",
    "completion_ci95",
    "action_efficiency_ci95",
    "actions_mean",
    "wall_s_mean",
)
"""summary.csv columns: the DESIGN.md contract first, then additions."""

POLICIES: tuple[str, ...] = ("learned", "heuristic", "random")
CATEGORIES: tuple[str, ...] = ("min", "medium", "max", "complicated")
Z95 = 1.96
"""Normal quantile of a two-sided 95% confidence interval."""


class EvaluationError(GsctlError):
    """Bad evaluation input (unknown density or policy, missing files); the message names it."""


@dataclass(frozen=True)
class EpisodeJob:
    """One evaluation episode to run."""

    category: str
    """Density name, 'complicated', or 'scenario'."""
    scenario: str
    """Scenario file path, empty for random clutter."""
    episode: int
    """Episode index within the category."""
    seed: int
    """Seed of the scene and of the policy's random stream."""


def episode_seed(seed: int, category: str, episode: int) -> int:
    """A 32-bit seed for episode `episode` of `category`, independent of policy and workers."""
    key = zlib.crc32(category.encode("utf-8"))
    return int(np.random.SeedSequence([seed, key, episode]).generate_state(1)[0])


def episode_metrics(
    objects: int,
    outcomes: Sequence[Any],
) -> dict[str, Any]:
    """Per-episode counts and metrics from its list of outcomes.

    Args:
        objects: objects in the scene at the start of the episode.
        outcomes: one `gsctl.actions.Outcome` (or an object with the same fields) per action.

    Returns:
        Dict with placed, actions, grasps, grasp_successes, slides, slide_changes,
        completed, success_rate, grasp_success (NaN without grasps) and
        action_efficiency (NaN unless completed).
    """
    from gsctl.actions import GRASP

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
        "success_rate": placed / actions if actions else 0.0,
        "grasp_success": grasp_successes / grasps if grasps else math.nan,
        "action_efficiency": objects / actions if completed and actions else math.nan,
    }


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
            }
        )
    return summary


def plan_jobs(
    densities: Sequence[str],
    scenarios: Sequence[Path],
    episodes: int,
    seed: int,
    complicated_files: Sequence[Path] | None = None,
) -> list[EpisodeJob]:
    """The episodes of an evaluation, in a fixed order.

    Random densities get `episodes` episodes each; `complicated` cycles through
    its files for max(episodes, number of files) episodes so every file runs at
    least once; each `--scenario` file gets `episodes` episodes.
    """
    jobs: list[EpisodeJob] = []
    for density in densities:
        if density == "complicated":
            files = list(complicated_files or [])
            if not files:
                raise EvaluationError("--density complicated: no scenario files found")
            for i in range(max(episodes, len(files))):
                path = files[i % len(files)]
                jobs.append(EpisodeJob("complicated", str(path), i, episode_seed(seed, density, i)))
        elif density in DENSITIES or density == PACKED:
            for i in range(episodes):
                jobs.append(EpisodeJob(density, "", i, episode_seed(seed, density, i)))
        else:
            raise EvaluationError(
                f"--density: unknown density {density!r}; expected one of "
                f"{', '.join((*DENSITIES, 'complicated', PACKED))}"
            )
    for path in scenarios:
        name = f"scenario:{Path(path).stem}"
        for i in range(episodes):
            jobs.append(EpisodeJob("scenario", str(path), i, episode_seed(seed, name, i)))
    return jobs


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


class GreedyQPolicy(GuardedPolicy):
    """Acts at the argmax of a Q-network's 3 x R maps (Eq. 3, with `slide_margin`, see
    gsctl.agents.policy.greedy_with_margin), skipping what `guard` rules out; after
    `slide_after_failed_grasps` grasps in a row that lifted nothing (0: never) it takes
    its best slide instead. With `clearance` (heightmap -> (R, H, W) bool, such as
    gsctl.agents.clearance.open_jaw_clearance) it never grasps where the open fingers
    would land on something; with a `failed` memory (a NullActionGuard of the grasps that
    placed nothing, cleared when a grasp places an object or a slide runs) it does not
    repeat those grasps. Keeps the last maps (unmasked) for pictures."""

    def __init__(
        self,
        qnet: Any,
        guard: Any = None,
        slide_margin: float = 0.0,
        slide_after_failed_grasps: int = 0,
        clearance: Callable[[np.ndarray], np.ndarray] | None = None,
        failed: NullActionGuard | None = None,
    ) -> None:
        self.qnet = qnet
        self.clearance = clearance
        self.guard = guard
        self.slide_margin = slide_margin
        self.slide_after_failed_grasps = slide_after_failed_grasps
        self.failed = failed
        self.failed_grasps = 0
        self.last_q: np.ndarray | None = None

    def start_episode(self) -> None:
        """A new scene: the guard and the failed-grasp memory forget, the count restarts."""
        super().start_episode()
        if self.failed is not None:
            self.failed.reset()
        self.failed_grasps = 0

    def record_outcome(
        self, action: Any, changed: bool, grasped: bool = False, placed: bool = False
    ) -> None:
        """Tell the guard; count grasps in a row that lifted nothing, remember grasps that
        placed nothing."""
        super().record_outcome(action, changed, grasped, placed)
        is_grasp = action.kind == GRASP
        self.failed_grasps = self.failed_grasps + 1 if is_grasp and not grasped else 0
        if self.failed is not None:
            # The memory's "changed" is what ends a streak of failed grasps.
            self.failed.record(action, changed=not (is_grasp and not placed))

    def act(self, obs: dict[str, np.ndarray], rng: np.random.Generator) -> Any:
        """Greedy decision for one observation."""
        q = self.qnet.q_maps(obs["color"], obs["height"])
        self.last_q = q
        allowed = q if self.guard is None else self.guard.mask(q)
        if self.clearance is not None:
            allowed = mask_blocked_grasps(allowed, self.clearance(obs["height"]))
        if self.failed is not None:
            allowed = self.failed.mask(allowed)
        limit = self.slide_after_failed_grasps
        slide = best_slide(allowed) if 0 < limit <= self.failed_grasps else None
        action, value = slide or greedy_with_margin(allowed, self.slide_margin)
        return Decision(action, value, False)


class TestTimeLearner:
    """Greedy policy that keeps learning during evaluation, as VPG does at test time.

    Every episode starts from the checkpoint's weights (so episodes stay independent
    and reproducible whatever the worker count); within an episode each action is
    followed by one learner update at `config.eval.learn_lr`, so an action that
    changed nothing loses value and is not repeated forever from the same state.
    """

    def __init__(self, config: Config, qnet: Any, device: str) -> None:
        import copy

        import torch

        from gsctl.training import build_learner_for

        self.config = config.with_overrides(train={"lr": config.eval.learn_lr})
        self.initial = copy.deepcopy(qnet.state_dict())
        self.device = torch.device(device)
        self.learner = build_learner_for(self.config, qnet, self.device)
        self.last_q: np.ndarray | None = None

    def start_episode(self) -> None:
        """Back to the checkpoint's weights, fresh optimizer and empty replay memory."""

        from gsctl.training import build_learner_for

        self.learner.qnet.load_state_dict(self.initial)
        self.learner = build_learner_for(self.config, self.learner.qnet, self.device)

    def act(self, obs: dict[str, np.ndarray], rng: np.random.Generator) -> Any:
        """Greedy decision (epsilon 0) on the current weights."""
        from gsctl.agents.policy import epsilon_greedy

        self.last_q = self.learner.q_maps(obs)
        return epsilon_greedy(self.last_q, 0.0, rng)

    def observe(
        self, obs: dict[str, np.ndarray], decision: Any, reward: float, next_obs: Any, done: bool
    ) -> None:
        """One learner update on the transition just made."""
        from gsctl.agents.replay import Transition

        self.learner.update(
            Transition(
                obs["color"],
                obs["height"],
                decision.action,
                reward,
                next_obs["color"],
                next_obs["height"],
                done,
            )  # fmt: skip
        )


def checkpoint_config(data: dict[str, Any], checkpoint: str | Path) -> Config:
    """The Config stored in a loaded checkpoint (fields added since it was saved take their
    defaults); a config that does not parse raises CheckpointError naming the file."""
    from gsctl.results import CheckpointError

    try:
        return Config.from_dict(data["config"], source=f"{checkpoint}: config")
    except ConfigError as exc:
        raise CheckpointError(str(exc)) from None


def load_learned(checkpoint: str, device: str = "cpu") -> tuple[Config, Any]:
    """Config and Q-network of a checkpoint, weights loaded, in eval mode."""
    import torch

    from gsctl.model.qnet import QNetwork
    from gsctl.results import CheckpointError, load_checkpoint

    data = load_checkpoint(Path(checkpoint), map_location=device)
    config = checkpoint_config(data, checkpoint)
    qnet = QNetwork(config.model, config.workspace.pixels)
    try:
        qnet.load_state_dict(data["model"])
    except RuntimeError as exc:
        first = str(exc).strip().splitlines()[0]
        raise CheckpointError(
            f"{checkpoint}: weights do not match the network its config describes ({first})"
        ) from None
    qnet.to(torch.device(device)).eval()
    return config, qnet


def clearance_for(config: Config) -> Callable[[np.ndarray], np.ndarray] | None:
    """The open-jaw clearance test `config.eval.grasp_clearance` asks for (None when off)."""
    if not config.eval.grasp_clearance:
        return None
    return partial(
        open_jaw_clearance,
        rotations=config.model.rotations,
        pixel_size=config.workspace.pixel_size,
        sim=config.sim,
    )


def build_policy(spec: PolicySpec) -> Any:
    """The policy object of a spec (loads the checkpoint for 'learned')."""
    from gsctl.agents.heuristic import HeuristicPolicy, RandomPolicy

    if spec.kind == "heuristic":
        return HeuristicPolicy(spec.config, guard_for(spec.config))
    if spec.kind == "random":
        return RandomPolicy(spec.config)
    if spec.kind == "learned":
        config, qnet = load_learned(spec.checkpoint, spec.device)
        config = config.with_overrides(eval=asdict(spec.config.eval))
        if spec.learn:
            return TestTimeLearner(config, qnet, spec.device)
        return GreedyQPolicy(
            qnet,
            guard_for(config),
            config.eval.slide_margin,
            config.eval.slide_after_failed_grasps,
            clearance=clearance_for(config),
            failed=failed_grasp_memory(config),
        )
    raise EvaluationError(f"--policy: unknown policy {spec.kind!r}; expected one of {POLICIES}")


EpisodeHook = Callable[[Any, int, dict[str, np.ndarray], Any, Any, float, dict[str, Any]], None]
"""Called after reset (step 0, decision None) and after each action:
(env, step, obs before the action, decision, policy, reward, info)."""


def run_episode(
    env: Any,
    policy: Any,
    job: EpisodeJob,
    policy_name: str,
    hook: EpisodeHook | None = None,
) -> dict[str, Any]:
    """Run one greedy episode and return its episodes.csv row."""
    from gsctl.actions import Outcome

    start = time.perf_counter()
    rng = np.random.default_rng(job.seed)
    obs, info = env.reset(seed=job.seed, options=reset_options(job))
    objects = int(info["objects"])
    if hasattr(policy, "start_episode"):
        policy.start_episode()
    if hook is not None:
        hook(env, 0, obs, None, policy, 0.0, info)
    outcomes: list[Outcome] = []
    end = "terminated"
    while True:
        decision = policy.act(obs, rng)
        next_obs, reward, terminated, truncated, info = env.step(decision.action)
        outcomes.append(
            Outcome(
                kind=decision.action.kind,
                grasped=bool(info["grasped"]),
                placed=bool(info["placed"]),
                dropped=bool(info["dropped"]),
                changed=bool(info["changed"]),
                reason=str(info.get("reason", "")),
                lost=int(info.get("lost", 0)),
            )
        )
        if hasattr(policy, "record_outcome"):
            policy.record_outcome(
                decision.action,
                bool(info["changed"]),
                grasped=bool(info["grasped"]),
                placed=bool(info["placed"]),
            )
        if hasattr(policy, "observe"):
            policy.observe(obs, decision, float(reward), next_obs, bool(terminated))
        if hook is not None:
            hook(env, len(outcomes), obs, decision, policy, float(reward), info)
        obs = next_obs
        if terminated or truncated:
            end = "cleared" if terminated else "cut off"
            break
    row = {
        "category": job.category,
        "scenario": Path(job.scenario).stem if job.scenario else "",
        "episode": job.episode,
        "seed": job.seed,
        **episode_metrics(objects, outcomes),
        "removed": int(info.get("objects_removed", 0)),
        "policy": policy_name,
        "end": end,
        "wall_s": time.perf_counter() - start,
    }
    return row


def _run_jobs(spec: PolicySpec, jobs: Sequence[EpisodeJob]) -> list[dict[str, Any]]:
    from gsctl.sim.env import GraspSlideEnv

    policy = build_policy(spec)
    env = GraspSlideEnv(spec.config)
    try:
        return [run_episode(env, policy, job, spec.kind) for job in jobs]
    finally:
        env.close()


def _worker(args: tuple[PolicySpec, list[EpisodeJob]]) -> list[dict[str, Any]]:
    import torch

    torch.set_num_threads(1)
    spec, jobs = args
    return _run_jobs(spec, jobs)


def evaluate(
    spec: PolicySpec,
    jobs: Sequence[EpisodeJob],
    workers: int = 1,
    hook: EpisodeHook | None = None,
    progress: Callable[[dict[str, Any]], None] | None = None,
) -> list[dict[str, Any]]:
    """Run every job with the spec's policy and return the episode rows in job order.

    With `workers` > 1 the jobs are dealt round-robin to that many processes (each
    its own PyBullet client); every episode is seeded on its own, so the rows are
    the same as with one worker. `hook` (pictures, videos) runs only in-process,
    on the first job.
    """
    if workers <= 1 or len(jobs) <= 1:
        from gsctl.sim.env import GraspSlideEnv

        policy = build_policy(spec)
        env = GraspSlideEnv(spec.config)
        rows = []
        try:
            for index, job in enumerate(jobs):
                row = run_episode(env, policy, job, spec.kind, hook if index == 0 else None)
                rows.append(row)
                if progress is not None:
                    progress(row)
        finally:
            env.close()
        return rows
    workers = min(workers, len(jobs))
    shares = [list(jobs[i::workers]) for i in range(workers)]
    context = multiprocessing.get_context("spawn")
    with context.Pool(workers) as pool:
        results = pool.map(_worker, [(spec, share) for share in shares])
    by_job: dict[tuple[str, str, int], dict[str, Any]] = {}
    for share, rows in zip(shares, results, strict=True):
        for job, row in zip(share, rows, strict=True):
            by_job[(job.category, job.scenario, job.episode)] = row
    ordered = [by_job[(j.category, j.scenario, j.episode)] for j in jobs]
    if progress is not None:
        for row in ordered:
            progress(row)
    return ordered


def write_results(
    out: Path, rows: Sequence[dict[str, Any]], categories: Sequence[str]
) -> list[dict[str, Any]]:
    """Write out/episodes.csv and out/summary.csv (atomically); returns the summary rows."""
    summary = summarize(rows, categories)
    write_csv(Path(out) / "episodes.csv", EPISODE_COLUMNS, rows)
    write_csv(Path(out) / "summary.csv", SUMMARY_COLUMNS, summary)
    return summary
