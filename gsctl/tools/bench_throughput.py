"""The throughput part of `gsctl bench` (`--only throughput`): training iterations per hour
of the sequential loop and of actors on Ray, each trained for the same wall time."""

from __future__ import annotations

import math
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import torch

from gsctl.core.config import Config
from gsctl.core.hosts import usable_cpus
from gsctl.core.progress import ProgressHook
from gsctl.tools.bench_timing import BENCH_SEED
from gsctl.train.training import EpisodeReport, Trainer

THROUGHPUT_KEYS: tuple[str, ...] = (
    "iterations_per_hour_sequential",
    "iterations_per_hour_actors",
    "updates_per_hour_actors",
    "throughput_ratio",
    "throughput_seconds",
    "throughput_actors",
    "throughput_episodes_sequential",
    "throughput_episodes_actors",
    "throughput_learner_wait_fraction",
    "throughput_actor_busy_fraction",
)
"""The figures and settings of the "throughput" part (absent unless it is asked for)."""
THROUGHPUT_SECONDS = 300.0
"""Wall seconds of each of the two training runs of the throughput measurement."""


def _train_for(
    config: Config,
    seconds: float,
    folder: Path,
    log: Callable[[str], None] = lambda _: None,
    progress: ProgressHook | None = None,
    task: str = "training",
) -> tuple[Trainer, float]:
    """Train `config` in `folder` for about `seconds` of wall clock (the run stops after
    the first episode that ends past it); the trainer and the seconds.

    Each episode is a line to `log`, or, with `progress`, an update of `task` counted in
    whole seconds of the budget (a wall-clock budget: its seconds are what is left).
    """
    trainer = Trainer(config, folder)
    start = time.perf_counter()
    budget = max(1, round(seconds))
    if progress is not None:
        progress(task, 0, budget, "")

    def logged(report: EpisodeReport) -> None:
        elapsed = time.perf_counter() - start
        if progress is not None:
            note = f"episode {report.episode}, {report.row['iterations']} iterations"
            progress(task, min(budget, int(elapsed)), budget, note)
            return
        log(
            f"  episode {report.episode}: {report.row['iterations']} iterations, "
            f"{elapsed:.0f} of {seconds:.0f} s"
        )

    trainer.run(logged, stop=lambda: time.perf_counter() - start >= seconds)
    return trainer, time.perf_counter() - start


def measure_throughput(
    config: Config,
    seconds: float,
    log: Callable[[str], None],
    progress: ProgressHook | None = None,
) -> dict[str, float]:
    """Training iterations per hour of wall clock, sequential and with actors, in one run.

    Both train the preset from the same seed for the same wall time, torch on one thread
    in the learner (as training runs share the cores): first the sequential loop, then
    one actor per usable CPU on a local Ray instance (started and stopped inside the
    measured time, as a user's run starts it). An iteration is one collected transition;
    with actors each is trained on `updates_per_step` times.

    Returns:
        iterations_per_hour_sequential, iterations_per_hour_actors,
        updates_per_hour_actors, throughput_ratio (actors / sequential), the settings
        throughput_seconds, throughput_actors and the episodes each run learned from,
        and where the actors run's time went: throughput_learner_wait_fraction (of its
        wall time the learner waited for the next transition) and
        throughput_actor_busy_fraction (the actors' seconds in the episodes learned
        from, over actors x wall time; episodes still in flight at the end not counted).

    Each training episode is a line to `log`, or with `progress` an update of the task
    `throughput sequential` or `throughput actors` (in seconds of the budget).
    """
    actors = usable_cpus()
    base = config.with_overrides(train={"seed": BENCH_SEED, "episodes": 100_000, "device": "cpu"})
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with tempfile.TemporaryDirectory(prefix="gsctl-throughput-") as tmp:
            log(f"throughput: sequential training for {seconds:.0f} s ...")
            seq, seq_s = _train_for(
                base, seconds, Path(tmp) / "seq", log, progress, "throughput sequential"
            )
            seq_iterations, seq_episodes = int(seq.learner.iteration), seq.episode
            log(f"  {seq_iterations} iterations, {seq_episodes} episodes in {seq_s:.0f} s")
            log(f"throughput: {actors} actors and a learner for {seconds:.0f} s ...")
            parallel = base.with_overrides(train={"actors": actors})
            act, act_s = _train_for(
                parallel, seconds, Path(tmp) / "act", log, progress, "throughput actors"
            )
            act_iterations, act_episodes = int(act.learner.iteration), act.episode
            log(f"  {act_iterations} updates, {act_episodes} episodes in {act_s:.0f} s")
    finally:
        torch.set_num_threads(threads)
    per_step = parallel.train.updates_per_step
    sequential = 3600.0 * seq_iterations / seq_s
    with_actors = 3600.0 * act_iterations / per_step / act_s
    return {
        "iterations_per_hour_sequential": sequential,
        "iterations_per_hour_actors": with_actors,
        "updates_per_hour_actors": 3600.0 * act_iterations / act_s,
        "throughput_ratio": with_actors / sequential if sequential > 0 else math.nan,
        "throughput_seconds": seconds,
        "throughput_actors": actors,
        "throughput_episodes_sequential": seq_episodes,
        "throughput_episodes_actors": act_episodes,
        "throughput_learner_wait_fraction": act.waited_s / act_s,
        "throughput_actor_busy_fraction": act.played_s / (actors * act_s),
    }
