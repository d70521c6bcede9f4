"""The throughput part of `gsctl bench` (`--only throughput`): training iterations per hour
of 0.2.0's learner, of today's sequential loop and of actors on Ray, each trained for the
same wall time."""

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
    "iterations_per_hour_reference",
    "iterations_per_hour_sequential",
    "iterations_per_hour_actors",
    "updates_per_hour_actors",
    "throughput_ratio",
    "speedup_vs_reference",
    "throughput_seconds",
    "throughput_actors",
    "throughput_episodes_reference",
    "throughput_episodes_sequential",
    "throughput_episodes_actors",
    "throughput_learner_wait_fraction",
    "throughput_actor_busy_fraction",
)
"""The figures and settings of the "throughput" part (absent unless it is asked for)."""
THROUGHPUT_SECONDS = 300.0
"""Wall seconds of each of the three training runs of the throughput measurement."""
REFERENCE: dict[str, dict[str, object]] = {"train": {"replay_targets": "recompute"}}
"""The settings that make the preset train as gsctl 0.2.0 did: the sequential loop with
every replayed target recomputed."""
FAST: dict[str, dict[str, object]] = {"train": {"replay_targets": "stored"}}
"""The settings of the faster learner, measured sequentially and with actors."""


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
    """Training iterations per hour of wall clock three ways, in one run.

    All three train the preset from the same seed for the same wall time, torch on one
    thread in the learner (as training runs share the cores): `reference`, 0.2.0's
    sequential learner (REFERENCE); `sequential`, the sequential loop with the faster
    learner (FAST); `actors`, the same with one actor per usable CPU on a local Ray
    instance (started and stopped inside the measured time, as a user's run starts it).
    An iteration is one collected transition; with actors each is trained on
    `updates_per_step` times.

    Returns:
        iterations_per_hour_reference, iterations_per_hour_sequential,
        iterations_per_hour_actors, updates_per_hour_actors, throughput_ratio (actors /
        sequential), speedup_vs_reference (actors / reference), the settings
        throughput_seconds, throughput_actors and the episodes each run learned from,
        and where the actors run's time went: throughput_learner_wait_fraction (of its
        wall time the learner waited for the next transition) and
        throughput_actor_busy_fraction (the actors' seconds in the episodes learned
        from, over actors x wall time; episodes still in flight at the end not counted).

    Each training episode is a line to `log`, or with `progress` an update of the task
    `throughput reference`, `throughput sequential` or `throughput actors` (in seconds
    of the budget).
    """
    actors = usable_cpus()
    base = config.with_overrides(train={"seed": BENCH_SEED, "episodes": 100_000, "device": "cpu"})
    runs = {
        "reference": base.with_overrides(train=REFERENCE["train"]),
        "sequential": base.with_overrides(train=FAST["train"]),
        "actors": base.with_overrides(train={**FAST["train"], "actors": actors}),
    }
    trained: dict[str, tuple[int, int, float]] = {}
    learner_waited_s = actors_played_s = 0.0
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with tempfile.TemporaryDirectory(prefix="gsctl-throughput-") as tmp:
            for name, run in runs.items():
                who = f"{actors} actors and a learner" if name == "actors" else f"{name} training"
                log(f"throughput: {who} for {seconds:.0f} s ...")
                trainer, wall = _train_for(
                    run, seconds, Path(tmp) / name, log, progress, f"throughput {name}"
                )
                trained[name] = (int(trainer.learner.iteration), trainer.episode, wall)
                if name == "actors":
                    learner_waited_s, actors_played_s = trainer.waited_s, trainer.played_s
                log(f"  {trained[name][0]} updates, {trainer.episode} episodes in {wall:.0f} s")
    finally:
        torch.set_num_threads(threads)
    per_step = runs["actors"].train.updates_per_step
    reference = 3600.0 * trained["reference"][0] / trained["reference"][2]
    sequential = 3600.0 * trained["sequential"][0] / trained["sequential"][2]
    updates, act_episodes, act_s = trained["actors"]
    with_actors = 3600.0 * updates / per_step / act_s
    return {
        "iterations_per_hour_reference": reference,
        "iterations_per_hour_sequential": sequential,
        "iterations_per_hour_actors": with_actors,
        "updates_per_hour_actors": 3600.0 * updates / act_s,
        "throughput_ratio": with_actors / sequential if sequential > 0 else math.nan,
        "speedup_vs_reference": with_actors / reference if reference > 0 else math.nan,
        "throughput_seconds": seconds,
        "throughput_actors": actors,
        "throughput_episodes_reference": trained["reference"][1],
        "throughput_episodes_sequential": trained["sequential"][1],
        "throughput_episodes_actors": act_episodes,
        "throughput_learner_wait_fraction": learner_waited_s / act_s,
        "throughput_actor_busy_fraction": actors_played_s / (actors * act_s),
    }
