"""gsctl's Python API: a policy, an environment and an evaluation in a few calls.

    import gsctl
    policy = gsctl.load_policy()                    # checkpoints/gs-lite.pt
    env = gsctl.make_env(config=policy.config, density="min")
    summary = gsctl.evaluate(densities=["min"], episodes=5)

These names are exported by `gsctl` itself (docs/api.md). They wrap the modules the
command line runs (gsctl.eval.evaluation, gsctl.train.checkpoints, gsctl.sim.env), so a
policy acts here exactly as under `gsctl eval`. Torch and pybullet are imported inside the
functions, when first called.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from gsctl.core.errors import GsctlError
from gsctl.sim.gym_env import make_env

if TYPE_CHECKING:
    from gsctl.agents.greedy import GreedyQPolicy
    from gsctl.core.actions import Action
    from gsctl.core.config import Config

__all__ = ["GreedyPolicy", "evaluate", "load_policy", "make_env"]


class GreedyPolicy:
    """A learned policy acting greedily: Eq. 3 over its Q maps after its evaluation rules.

    Built by `load_policy`. The rules that remember outcomes (failed grasps, actions that
    changed nothing; docs/rules.md) learn them from `observe`; call `reset` at the start
    of every episode.

    Attributes:
        config: the checkpoint's configuration, evaluation rules included; an environment
            for this policy is `make_env(config=policy.config, ...)`.
        rules: the rules that act, as a canonical spec ("paper", "gsctl", ...).
        checkpoint: the checkpoint file.
    """

    def __init__(self, policy: GreedyQPolicy, config: Config, rules: str, checkpoint: Path) -> None:
        self._policy = policy
        self.config = config
        self.rules = rules
        self.checkpoint = checkpoint
        self._last: Action | None = None
        # The greedy policy draws no random number; its interface takes a stream anyway.
        self._rng = np.random.default_rng(0)

    @property
    def last_q(self) -> np.ndarray | None:
        """The Q maps of the last `act`, (3, R, H, W) float32, before any rule; None before."""
        return self._policy.last_q

    def reset(self) -> None:
        """A new episode: forget what the rules remembered of the last one."""
        self._policy.start_episode()
        self._last = None

    def act(self, obs: Mapping[str, np.ndarray]) -> Action:
        """The action for one observation.

        Args:
            obs: {"color": (H, W, 3) uint8, "height": (H, W) float32 metres above the
                belt}, H = W = config.workspace.pixels (the environment's observation).

        Returns:
            The gsctl.core.actions.Action to pass to `env.step`.

        Raises:
            GsctlError: an observation of another shape than the network's.
        """
        n = self.config.workspace.pixels
        color, height = obs.get("color"), obs.get("height")
        if (
            not isinstance(color, np.ndarray)
            or not isinstance(height, np.ndarray)
            or color.shape != (n, n, 3)
            or height.shape != (n, n)
        ):
            shapes = tuple(getattr(v, "shape", None) for v in (color, height))
            raise GsctlError(
                f"obs: expected color ({n}, {n}, 3) and height ({n}, {n}) arrays, got shapes "
                f"{shapes[0]} and {shapes[1]} (an environment of another preset? use "
                "make_env(config=policy.config))"
            )
        self._last = self._policy.act(obs, self._rng).action
        return self._last

    def observe(self, info: Mapping[str, Any]) -> None:
        """What the last action did: the `info` that `env.step` returned for it.

        Raises:
            GsctlError: no action was chosen since the last `reset`.
        """
        if self._last is None:
            raise GsctlError("observe: no action to observe; call act first")
        from gsctl.loop.rollout import outcome_of

        self._policy.record_outcome(self._last, outcome_of(self._last.kind, info))


def load_policy(
    path: str | Path | None = None, *, rules: str | None = None, device: str = "cpu"
) -> GreedyPolicy:
    """A checkpoint as a greedy policy, acting as `gsctl eval --checkpoint PATH` does.

    Args:
        path: a gsctl checkpoint; None: the shipped gsctl.train.checkpoints.DEFAULT_CHECKPOINT.
        rules: evaluation rules (a spec of docs/rules.md, e.g. "paper" or "gsctl");
            None: the rules stored in the checkpoint.
        device: torch device, "cpu" or "cuda".

    Raises:
        CheckpointError: a missing or unusable checkpoint.
        ConfigError: rules that do not parse.
    """
    from gsctl.eval.evaluation import build_policy, policy_rules, policy_spec

    spec = policy_spec("learned", Path(path) if path is not None else None, "lite", device, rules)
    policy, _ = build_policy(spec)
    return GreedyPolicy(policy, spec.config, policy_rules(spec), Path(spec.checkpoint))


def evaluate(
    policy: str = "learned",
    *,
    checkpoint: str | Path | None = None,
    densities: str | Sequence[str] | None = None,
    scenarios: Sequence[str | Path] = (),
    episodes: int = 10,
    seed: int = 1000,
    rules: str | None = None,
    preset: str = "lite",
    feed: str | None = None,
    workers: int = 1,
    out: str | Path | None = None,
) -> list[dict[str, Any]]:
    """A greedy evaluation, as `gsctl eval`: the same episodes, seeds and rows.

    Args:
        policy: "learned", "heuristic" or "random".
        checkpoint: the learned policy's file (None: the shipped one).
        densities: "min", "medium", "max", "complicated", "packed", "vpg-hard",
            "vpg-random", or several; with neither densities nor scenarios: "max".
        scenarios: scenario TOML files, `episodes` episodes each.
        episodes: episodes per density (per file for scenarios), at least 1.
        seed: evaluation seed; episode i of a category always gets the same scene.
        rules: evaluation rules (None: the checkpoint's, or the preset's for the heuristic).
        preset: configuration of the heuristic and random policies (a learned policy runs
            in its checkpoint's).
        feed: "drop" or "belt"; None keeps the checkpoint's or preset's.
        workers: parallel episode processes (Ray actors above 1); the rows do not change.
        out: a folder to write episodes.csv, summary.csv and run.json into (docs/formats.md);
            None writes nothing.

    Returns:
        One summary.csv row per category, as a dict (success_rate, grasp_success,
        completion, action_efficiency, their *_ci95 half-widths, actions_mean,
        wall_s_mean, rules, ...).

    Raises:
        GsctlError: any bad argument, named as the command line names its option.
    """
    from gsctl.eval.evaluation import evaluate as evaluate_jobs
    from gsctl.eval.evaluation import plan_evaluation, policy_spec, summarize
    from gsctl.eval.folders import run_evaluation

    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
        raise GsctlError(f"episodes: expected at least 1, got {episodes!r}")
    if workers < 1:
        raise GsctlError(f"workers: expected at least 1, got {workers!r}")
    chosen = [densities] if isinstance(densities, str) else list(densities or [])
    files = [Path(f) for f in scenarios]
    jobs, categories = plan_evaluation(chosen or ([] if files else ["max"]), files, episodes, seed)
    spec = policy_spec(
        policy, Path(checkpoint) if checkpoint is not None else None, preset, "auto", rules,
        feed=feed,
    )  # fmt: skip
    if out is not None:
        command = f"gsctl.evaluate(policy={policy!r}, episodes={episodes}, seed={seed})"
        return run_evaluation(spec, jobs, categories, Path(out), command, workers)
    return summarize(evaluate_jobs(spec, jobs, workers), categories)
