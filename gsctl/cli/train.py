"""`gsctl train`: G&S (or the supervised baseline) in the simulated work cell, with a
progress bar on a terminal and a line per episode elsewhere."""

from __future__ import annotations

import signal
import sys
from contextlib import nullcontext
from enum import Enum
from pathlib import Path
from typing import Annotated, Any

import torch
import typer
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from gsctl.cli.base import (
    AddressOption,
    Method,
    PresetName,
    SetOption,
    ThreadsOption,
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
from gsctl.core.hosts import usable_cpus
from gsctl.core.presets import training_config
from gsctl.core.settings import Setting, field_doc
from gsctl.eval.evaluation import clock
from gsctl.train.run_folder import TrainingError, default_run_dir, stored_actors, stored_preset
from gsctl.train.tensorboard_log import TENSORBOARD_OFF, open_tensorboard
from gsctl.train.training import EpisodeReport, Trainer, TrainingInterrupted

FLAGS: dict[str, tuple[tuple[str, ...], bool]] = {
    "method": (("train.method",), False),
    "backbone": (("model.backbone",), False),
    "episodes": (("train.episodes", "train.epsilon_decay_episodes"), False),
    "objects": (("train.objects",), False),
    "objects_max": (("train.objects_max",), False),
    "packed_fraction": (("train.packed_fraction",), False),
    "seed": (("train.seed",), False),
    "lr": (("train.lr",), False),
    "no_slide_rewards": (("train.slide_rewards",), True),
    "no_depth": (("model.depth",), True),
    "slide_gain": (("train.slide_gain",), False),
    "demo_episodes": (("train.demo_episodes",), False),
    "demo_updates": (("train.demo_updates",), False),
    "pretrained": (("train.pretrained",), False),
    "double_q": (("train.double_q",), False),
    "device": (("train.device",), False),
    "init": (("train.init",), False),
    "gui": (("sim.gui",), False),
    "actors": (("train.actors",), False),
    "updates_per_step": (("train.updates_per_step",), False),
    "no_actor_bootstrap": (("train.actor_bootstrap",), True),
    "feed": (("sim.feed",), False),
    "object_set": (("sim.object_set",), False),
}
"""`gsctl train`'s options that are other names for configuration fields: parameter ->
(the fields it sets, whether a given flag sets them false). Each is a setting like
`--set`, checked by the field's own rules, and its help is the field's docstring."""


def flag(parameter: str, *decls: str, note: str = "", **kwargs: Any) -> Any:
    """The typer option of a FLAGS parameter: help from its field's docstring (and `note`)."""
    keys, negate = FLAGS[parameter]
    text = field_doc(keys[0])
    prefix = f"Sets {keys[0]} to false. " if negate else ""
    help_text = f"{prefix}{text} ({keys[0]}){note}"
    return typer.Option(*decls, help=help_text, **kwargs)


def flag_settings(values: dict[str, Any]) -> list[Setting]:
    """The settings of the FLAGS options a command line gave (None: not given), each with
    the option's name for errors."""
    settings: list[Setting] = []
    for parameter, (keys, negate) in FLAGS.items():
        value = values[parameter]
        if value is None or value is False:  # not given (a flag given is True)
            continue
        if negate:
            value = False
        option = "--" + parameter.replace("_", "-")
        text = value.value if isinstance(value, Enum) else value
        text = str(text).lower() if isinstance(text, bool) else str(text)
        settings += [(f"{key}={text}", option) for key in keys]
    return settings


@app.command()
def train(
    preset_name: Annotated[
        PresetName | None,
        typer.Option("--preset", help="Configuration preset (lite; with --resume the run's own)."),
    ] = None,
    method: Annotated[Method | None, flag("method")] = None,
    backbone: Annotated[str | None, flag("backbone")] = None,
    episodes: Annotated[
        int | None, flag("episodes", note="; also the epsilon decay's episodes")
    ] = None,
    objects: Annotated[int | None, flag("objects")] = None,
    objects_max: Annotated[int | None, flag("objects_max")] = None,
    packed_fraction: Annotated[float | None, flag("packed_fraction")] = None,
    seed: Annotated[int | None, flag("seed")] = None,
    lr: Annotated[float | None, flag("lr")] = None,
    no_slide_rewards: Annotated[bool, flag("no_slide_rewards", "--no-slide-rewards")] = False,
    no_depth: Annotated[bool, flag("no_depth", "--no-depth")] = False,
    slide_gain: Annotated[bool, flag("slide_gain", "--slide-gain")] = False,
    demo_episodes: Annotated[int | None, flag("demo_episodes")] = None,
    demo_updates: Annotated[int | None, flag("demo_updates")] = None,
    pretrained: Annotated[Path | None, flag("pretrained")] = None,
    double_q: Annotated[bool, flag("double_q", "--double-q")] = False,
    device: Annotated[str | None, flag("device")] = None,
    run_dir: Annotated[
        Path | None, typer.Option(help="Run folder (default runs/<method>-<preset>-<seed>-<time>).")
    ] = None,
    resume: Annotated[
        bool, typer.Option("--resume", help="Continue the run in --run-dir from its checkpoint.")
    ] = False,
    init: Annotated[Path | None, flag("init")] = None,
    quiet: Annotated[bool, typer.Option("--quiet", help="One log line per episode.")] = False,
    gui: Annotated[bool, flag("gui", "--gui")] = False,
    threads: ThreadsOption = None,
    actors: Annotated[
        int | None, flag("actors", note="; with --resume the run's own unless given")
    ] = None,
    updates_per_step: Annotated[int | None, flag("updates_per_step")] = None,
    no_actor_bootstrap: Annotated[bool, flag("no_actor_bootstrap", "--no-actor-bootstrap")] = False,
    address: AddressOption = None,
    feed: Annotated[str | None, flag("feed")] = None,
    object_set: Annotated[str | None, flag("object_set", "--object-set")] = None,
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
        if settings and resume:
            raise TrainingError(
                "--set changes a run's configuration; it cannot be combined with --resume"
            )
        given = flag_settings(dict(locals()))
        config = training_config(name, [*given, *(settings or [])])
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
            if trainer.replay_restarted:
                console.print(
                    f"note: no replay memory beside {trainer.run_dir}/checkpoints/latest.pt; "
                    "training goes on with an empty one (recorded in the card)"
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
