"""`gsctl train`: G&S (or the supervised baseline) in the simulated work cell, with a
progress bar on a terminal and a line per episode elsewhere."""

from __future__ import annotations

import signal
import sys
from contextlib import nullcontext
from pathlib import Path
from typing import Annotated

import torch
import typer
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from gsctl.cli.base import (
    AddressOption,
    DeviceOption,
    FeedOption,
    GuiOption,
    Method,
    PresetName,
    SetOption,
    TimeLeftColumn,
    advance_to,
    app,
    console,
    err_console,
    fmt,
    interrupt,
    log_line,
    timed_task,
    user_errors,
)
from gsctl.core.cluster import ray_session
from gsctl.core.config import BACKBONES
from gsctl.core.hosts import usable_cpus
from gsctl.core.presets import training_config
from gsctl.core.settings import with_settings
from gsctl.eval.evaluation import clock
from gsctl.train.run_folder import TrainingError, default_run_dir, stored_actors, stored_preset
from gsctl.train.tensorboard_log import TENSORBOARD_OFF, open_tensorboard
from gsctl.train.training import EpisodeReport, Trainer, TrainingInterrupted


@app.command()
def train(
    preset_name: Annotated[
        PresetName | None,
        typer.Option("--preset", help="Configuration preset (lite; with --resume the run's own)."),
    ] = None,
    method: Annotated[
        Method, typer.Option(help="gs: deep Q-learning; baseline: binary classification.")
    ] = Method.gs,
    backbone: Annotated[
        str | None,
        typer.Option(help="Trunk: " + ", ".join(BACKBONES) + " (preset's)."),
    ] = None,
    episodes: Annotated[
        int | None, typer.Option(min=1, help="Training episodes (preset's default).")
    ] = None,
    objects: Annotated[
        int | None, typer.Option(min=1, help="Objects per training clutter.")
    ] = None,
    objects_max: Annotated[
        int | None,
        typer.Option(
            min=1, help="Draw each clutter's object count from --objects..this (mixed densities)."
        ),
    ] = None,
    packed_fraction: Annotated[
        float | None,
        typer.Option(
            help="Share of episodes, 0 to 1, that start from a packed grid instead of clutter."
        ),
    ] = None,
    seed: Annotated[int, typer.Option(help="Seed of the whole run.")] = 0,
    lr: Annotated[float | None, typer.Option(help="SGD learning rate, above 0 (preset's).")] = None,
    no_slide_rewards: Annotated[
        bool, typer.Option("--no-slide-rewards", help="Slides earn 0 (ablation).")
    ] = False,
    no_depth: Annotated[
        bool, typer.Option("--no-depth", help="RGB trunk only, no DDD trunk (ablation).")
    ] = False,
    slide_gain: Annotated[
        bool,
        typer.Option(
            "--slide-gain",
            help="A changing slide earns the rise of the network's best grasp value, "
            "clipped to [0, 0.5], instead of 0.5 (the gs-gain variant).",
        ),
    ] = False,
    demo_episodes: Annotated[
        int,
        typer.Option(
            min=0,
            help="Heuristic episodes put in the replay memory before training (gs-demo: 20).",
        ),
    ] = 0,
    demo_updates: Annotated[
        int | None,
        typer.Option(min=0, help="Updates on those demonstrations before training (1000)."),
    ] = None,
    pretrained: Annotated[
        Path | None,
        typer.Option(help="Trunk state dict for every trunk: ImageNet, or `gsctl pretrain`'s."),
    ] = None,
    double_q: Annotated[
        bool, typer.Option("--double-q", help="Target network for the bootstrap term.")
    ] = False,
    device: DeviceOption = "auto",
    run_dir: Annotated[
        Path | None, typer.Option(help="Run folder (default runs/<method>-<preset>-<seed>-<time>).")
    ] = None,
    resume: Annotated[
        bool, typer.Option("--resume", help="Continue the run in --run-dir from its checkpoint.")
    ] = False,
    init: Annotated[
        Path | None,
        typer.Option(
            help="Warm start a new run from this checkpoint's weights and episode counter."
        ),
    ] = None,
    quiet: Annotated[bool, typer.Option("--quiet", help="One log line per episode.")] = False,
    gui: GuiOption = False,
    threads: Annotated[
        int | None,
        typer.Option(min=1, help="CPU threads for torch (1 when other jobs share the cores)."),
    ] = None,
    actors: Annotated[
        int | None,
        typer.Option(
            min=0,
            help="Ray actors that play episodes while this process learns (0: the sequential "
            "loop, reproducible bit for bit; default 0, with --resume the run's own).",
        ),
    ] = None,
    updates_per_step: Annotated[
        int, typer.Option(min=1, help="Learner updates per collected transition.")
    ] = 1,
    no_actor_bootstrap: Annotated[
        bool,
        typer.Option(
            "--no-actor-bootstrap",
            help="With actors, evaluate every target's next state on the learner's current "
            "weights (as the paper) instead of taking max Q(s') from the actor's decision.",
        ),
    ] = False,
    address: AddressOption = None,
    feed: FeedOption = None,
    settings: SetOption = None,
) -> None:
    """Train G&S (or the supervised baseline) in the simulated work cell."""
    # `kill PID` stops a run as Ctrl-C does: saved up to its last finished episode, and
    # the Ray instance it started shut down.
    signal.signal(signal.SIGTERM, interrupt)
    if threads is not None:
        torch.set_num_threads(threads)
    with user_errors():
        if resume and run_dir is None:
            raise TrainingError("--resume needs --run-dir DIR (the run to continue)")
        if resume and init is not None:
            raise TrainingError("--init starts a new run; it cannot be combined with --resume")
        if preset_name is not None:
            name = preset_name.value
        else:
            name = (stored_preset(run_dir) if resume and run_dir else None) or "lite"
        config = training_config(
            name,
            method=method.value,
            seed=seed,
            device=device,
            backbone=backbone,
            episodes=episodes,
            objects=objects,
            objects_max=objects_max,
            packed_fraction=packed_fraction,
            lr=lr,
            slide_rewards=not no_slide_rewards,
            slide_gain=slide_gain,
            demo_episodes=demo_episodes,
            demo_updates=demo_updates,
            depth=not no_depth,
            pretrained=str(pretrained) if pretrained is not None else "",
            double_q=double_q,
            init=str(init) if init is not None else "",
            gui=gui,
            actors=actors or 0,
            updates_per_step=updates_per_step,
            actor_bootstrap=not no_actor_bootstrap,
            feed=feed,
        )
        if settings and resume:
            raise TrainingError(
                "--set changes a run's configuration; it cannot be combined with --resume"
            )
        config = with_settings(config, settings or [])
        folder = run_dir or default_run_dir(config)
        # With actors, Ray is reached before anything is written to the run folder.
        parallel = bool(actors) or (resume and actors is None and stored_actors(folder) > 0)
        with ray_session(address, usable_cpus()) if parallel else nullcontext():
            trainer = Trainer(config, folder, resume=resume, episodes=episodes, actors=actors)
            view = open_tensorboard(
                trainer.run_dir, trainer.episode, int(trainer.learner.iteration)
            )
            if view is None:
                console.print(TENSORBOARD_OFF, highlight=False, soft_wrap=True)
            else:
                trainer.views.append(view)
            trainer.log = log_line
            total = trainer.config.train.episodes
            console.print(
                f"training {trainer.config.train.method} ({trainer.config.preset}, "
                f"{trainer.config.model.backbone}) in {trainer.run_dir}: "
                f"episodes {trainer.episode}..{total}"
                + (f", {trainer.config.train.actors} actors" if trainer.config.train.actors else "")
            )
            try:
                _train_with_progress(trainer, quiet, address)
            except TrainingInterrupted as stop:
                err_console.print(
                    f"interrupted: {stop.episode} episodes saved; continue with "
                    f"gsctl train --resume --run-dir {stop.run_dir}"
                )
                raise typer.Exit(130) from None
        console.print(f"done: {trainer.episode} episodes in {trainer.run_dir}")
        if trainer.actors_wall_s > 0:
            wall, count = trainer.actors_wall_s, trainer.config.train.actors
            console.print(
                f"actors: {clock(wall)} of wall clock; the {count} actors played the "
                f"learned episodes for {trainer.played_s / (count * wall):.0%} of it, and "
                f"the learner waited for the next transition {trainer.waited_s / wall:.0%} of it"
            )


def _train_with_progress(trainer: Trainer, quiet: bool, address: str | None) -> None:
    def line(report: EpisodeReport) -> str:
        row = report.row
        return (
            f"ep {report.episode}: placed {row['placed']}/{row['objects']} in {row['actions']} "
            f"actions, success {fmt(report.running_success)} grasp {fmt(report.running_grasp)} "
            f"(last 50), eps {row['epsilon']:.3f}, loss {fmt(row['loss_mean'], 4)}, "
            f"{row['wall_s']:.1f}s"
        )

    if quiet or not sys.stdout.isatty():
        trainer.run(
            lambda report: console.print(line(report), highlight=False, soft_wrap=True), address
        )
        return
    columns = (
        TextColumn("[bold]train"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TimeLeftColumn(),
        TextColumn("{task.description}"),
    )
    with Progress(*columns, console=console) as progress:
        task = timed_task(progress, trainer.config.train.episodes, trainer.episode)

        def on_episode(report: EpisodeReport) -> None:
            advance_to(
                progress,
                task,
                report.episode + 1,
                description=(
                    f"success {fmt(report.running_success)} grasp {fmt(report.running_grasp)} "
                    f"eps {report.row['epsilon']:.3f} loss {fmt(report.row['loss_mean'], 4)}"
                ),
            )

        trainer.run(on_episode, address)
