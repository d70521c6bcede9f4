"""The `gsctl` command line: thin typer commands over the library.

Each command parses its options, calls one library function and prints. Options that
several commands share are declared once below. Every user error derives from
`gsctl.errors.GsctlError`; here, and only here, it becomes one line on stderr and exit
code 1.
"""

from __future__ import annotations

import json
import math
import signal
import sys
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager, nullcontext
from datetime import datetime
from enum import StrEnum
from pathlib import Path
from typing import Annotated, Any

import torch
import typer
from rich import box
from rich.console import Console
from rich.markup import escape
from rich.measure import Measurement
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    ProgressColumn,
    Task,
    TaskID,
    TextColumn,
    TimeElapsedColumn,
)
from rich.table import Table
from rich.text import Text
from typer.core import TyperGroup

from gsctl import __version__
from gsctl.actors import ray_session, usable_cpus
from gsctl.agents.rules import describe_rules
from gsctl.bench import ProgressHook, bench_table, run_bench
from gsctl.checkpoints import DEFAULT_CHECKPOINT, ship_checkpoint
from gsctl.compare import VARIANTS, plan_compare, plan_table, run_compare
from gsctl.config import (
    BACKBONES,
    CATEGORIES,
    EVAL_DENSITIES,
    EXPORT_FORMATS,
    METHODS,
    PAPER_TABLE1,
    POLICIES,
    PRESETS,
    VPG_CATEGORIES,
    checked_backbone,
    preset,
    training_config,
    with_feed,
    with_settings,
)
from gsctl.errors import GsctlError
from gsctl.evaluation import (
    PolicySpec,
    ProgressLines,
    clock,
    plan_evaluation,
    policy_rules,
    policy_spec,
    run_evaluation,
)
from gsctl.export import export_checkpoint
from gsctl.paired import write_paired
from gsctl.pretrain import run_pretrain
from gsctl.recording import EpisodeRecorder
from gsctl.sim.scenario_check import check_scenario, render_scenario
from gsctl.sim.shapes import write_decomposition
from gsctl.tensorboard_log import TENSORBOARD_OFF, open_tensorboard
from gsctl.training import (
    EpisodeReport,
    Trainer,
    TrainingError,
    TrainingInterrupted,
    default_run_dir,
    stored_actors,
    stored_preset,
)
from gsctl.visualize import CURVE_AXES, check_video_path, write_training_curve
from gsctl.vpg import TABLE_HEADERS, import_cases, vpg_table

_USAGE_ERROR: type[Exception] = typer.BadParameter.__bases__[0]
"""click's UsageError, of the click that typer runs on (recent typers carry their own copy),
taken from typer.BadParameter, its subclass."""


class _OneLineUsageErrors(TyperGroup):
    """The command group whose usage errors (an unknown command or option, a value out of
    its choices or range) end as every other bad input does: one line, exit code 1."""

    def make_context(self, *args: Any, **kwargs: Any) -> Any:
        with _usage_errors():
            return super().make_context(*args, **kwargs)

    def invoke(self, ctx: Any) -> Any:
        with _usage_errors():
            return super().invoke(ctx)


@contextmanager
def _usage_errors() -> Iterator[None]:
    try:
        yield
    except _USAGE_ERROR as exc:
        if not exc.format_message():  # a group called bare: its help is already printed
            raise typer.Exit(exc.exit_code) from None
        where = exc.ctx.command_path if exc.ctx is not None else "gsctl"
        message = escape(f"{where}: {exc.format_message()} (see {where} --help)")
        err_console.print(f"[bold red]error:[/] {message}", highlight=False, soft_wrap=True)
        raise typer.Exit(1) from None


app = typer.Typer(
    cls=_OneLineUsageErrors,
    name="gsctl",
    help="Grasp & Slide: learn to grasp and slide objects out of clutter (UR5, PyBullet).",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
scenario_app = typer.Typer(help="Validate and look at scenario files.", no_args_is_help=True)
app.add_typer(scenario_app, name="scenario")

TABLE_WIDTH = 140
"""Console width when output is not a terminal (logs, pipes), so tables are not squeezed."""
console = Console(width=None if sys.stdout.isatty() else TABLE_WIDTH)
err_console = Console(stderr=True, width=None if sys.stderr.isatty() else TABLE_WIDTH)


def _choices(name: str, values: Sequence[str]) -> type[StrEnum]:
    """A typer choice type over config's names (one source for the names)."""
    return StrEnum(name, {value: value for value in values})


PresetName = _choices("PresetName", PRESETS)
Method = _choices("Method", METHODS)
Density = _choices("Density", EVAL_DENSITIES)
PolicyName = _choices("PolicyName", POLICIES)
ExportFormat = _choices("ExportFormat", EXPORT_FORMATS)

# --------------------------------------------------------------- options shared by commands

CheckpointOption = Annotated[
    Path | None, typer.Option(help="Checkpoint file (default: checkpoints/gs-lite.pt).")
]
PresetOption = Annotated[
    PresetName, typer.Option("--preset", help="Preset (for evaluation: of heuristic/random).")
]
SeedOption = Annotated[int, typer.Option(help="Evaluation seed.")]
OutOption = Annotated[Path | None, typer.Option(help="Output folder for the CSV files.")]
PolicyOption = Annotated[PolicyName, typer.Option(help="Policy to evaluate.")]
WorkersOption = Annotated[
    int | None,
    typer.Option(
        min=1,
        help="Parallel episode processes, Ray actors when above 1 (default: the CPUs gsctl "
        "may use here; 1 runs in this process). The rows are the same for any number.",
    ),
]
LearnOption = Annotated[
    bool, typer.Option("--learn", help="Test-time learning within each episode (VPG).")
]
DeviceOption = Annotated[str, typer.Option(help="auto, cpu or cuda.")]
GuiOption = Annotated[bool, typer.Option("--gui", help="Open PyBullet's window.")]
FeedOption = Annotated[
    str | None,
    typer.Option(
        help="How objects enter: drop (over the workspace) or belt (carried in on the belt "
        "until the IR beam breaks, the paper's way); default: the preset's or checkpoint's."
    ),
]
AddressOption = Annotated[
    str | None,
    typer.Option(
        help="Ray cluster for the parallel work: auto or HOST:PORT of its head node "
        "(default: a local Ray instance, started and stopped here)."
    ),
]
SetOption = Annotated[
    list[str] | None,
    typer.Option(
        "--set",
        metavar="SECTION.FIELD=VALUE",
        help="Any configuration field, section.field=value (e.g. train.gamma=0.3); "
        "repeatable, applied after the other options (docs/formats.md#config-json).",
    ),
]
QuietOption = Annotated[
    bool, typer.Option("--quiet", help="No progress bar or lines; the table and files only.")
]
RulesOption = Annotated[
    str | None,
    typer.Option(
        "--rules",
        help="Evaluation rules: 'paper' (the paper's plain Eq. 3), 'gsctl' (every rule at its "
        "validated value), or names with optional =value, e.g. guard,slide-margin=0.2 or "
        "gsctl,-grasp-clearance; see `gsctl rules` (default: the checkpoint's, else 'guard').",
    ),
]


@contextmanager
def user_errors() -> Iterator[None]:
    """Turn gsctl's user errors into `error: <message>` and exit code 1."""
    try:
        yield
    except GsctlError as exc:
        message = escape(str(exc))
        err_console.print(f"[bold red]error:[/] {message}", highlight=False, soft_wrap=True)
        raise typer.Exit(1) from None


def _command_line() -> str:
    return "gsctl " + " ".join(sys.argv[1:])


def _stamp() -> str:
    return datetime.now().strftime("%Y%m%d-%H%M%S")


def _fmt(value: Any, digits: int = 3) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "-"
    if isinstance(value, float):
        return f"{value:.{digits}f}"
    return str(value)


def _log(text: str) -> None:
    console.print(text, highlight=False)


def version_callback(value: bool) -> None:
    if value:
        console.print(f"gsctl {__version__}")
        raise typer.Exit()


@app.callback()
def main(
    version: Annotated[
        bool,
        typer.Option("--version", callback=version_callback, is_eager=True, help="Print version."),
    ] = False,
) -> None:
    """Grasp & Slide: learn to grasp and slide objects out of clutter (UR5, PyBullet)."""


# ---------------------------------------------------------------------------- train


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
    signal.signal(signal.SIGTERM, _interrupt)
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
            trainer.log = _log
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


def _interrupt(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt


def _train_with_progress(trainer: Trainer, quiet: bool, address: str | None) -> None:
    def line(report: EpisodeReport) -> str:
        row = report.row
        return (
            f"ep {report.episode}: placed {row['placed']}/{row['objects']} in {row['actions']} "
            f"actions, success {_fmt(report.running_success)} grasp {_fmt(report.running_grasp)} "
            f"(last 50), eps {row['epsilon']:.3f}, loss {_fmt(row['loss_mean'], 4)}, "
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
        _TimeLeftColumn(),
        TextColumn("{task.description}"),
    )
    with Progress(*columns, console=console) as progress:
        task = _timed_task(progress, trainer.config.train.episodes, trainer.episode)

        def on_episode(report: EpisodeReport) -> None:
            _advance_to(
                progress,
                task,
                report.episode + 1,
                description=(
                    f"success {_fmt(report.running_success)} grasp {_fmt(report.running_grasp)} "
                    f"eps {report.row['epsilon']:.3f} loss {_fmt(report.row['loss_mean'], 4)}"
                ),
            )

        trainer.run(on_episode, address)


# ----------------------------------------------------------------------- evaluation


SUMMARY_HEADERS = ("category", "episodes", "success\nrate", "grasp\nsuccess", "completion",
                   "action\nefficiency", "actions", "s / ep")  # fmt: skip
"""Headers of the printed summary table (two lines where that keeps it in 80 columns)."""


def _summary_table(
    title: str,
    summary: list[dict[str, Any]],
    width: int,
    reference: Mapping[str, tuple[float, float]] | None = None,
) -> Table:
    """The summary rows as a table that fits `width` columns: with each metric's 95%
    confidence half-width where there is room, else the means alone (summary.csv has all);
    `reference` adds a column of published success rate / grasp success per category."""
    for with_ci in (True, False):
        table = _summary_rows(title, summary, with_ci, reference)
        # Measured unconstrained: the widest the table would like to be.
        if Measurement.get(console, console.options.update_width(10_000), table).maximum <= width:
            return table
    table.caption = "means; their 95% confidence intervals are in summary.csv"
    return table


def _summary_rows(
    title: str,
    summary: list[dict[str, Any]],
    with_ci: bool,
    reference: Mapping[str, tuple[float, float]] | None = None,
) -> Table:
    table = Table(
        title=title, box=box.SIMPLE_HEAD, show_edge=False, pad_edge=False, collapse_padding=True
    )
    for name in SUMMARY_HEADERS:
        table.add_column(name, justify="left" if name == "category" else "right", no_wrap=True)
    if reference is not None:
        table.add_column("paper", justify="right", no_wrap=True)
    for row in summary:

        def cell(key: str, row: dict[str, Any] = row) -> str:
            ci = row.get(f"{key}_ci95") if with_ci else None
            text = _fmt(row[key])
            return text if text == "-" or ci is None or ci != ci else f"{text} ± {ci:.3f}"

        cells = [
            row["category"],
            str(row["episodes"]),
            cell("success_rate"),
            cell("grasp_success"),
            cell("completion"),
            cell("action_efficiency"),
            _fmt(row["actions_mean"], 1),
            _fmt(row["wall_s_mean"], 1),
        ]
        if reference is not None:
            published = reference.get(row["category"])
            cells.append("-" if published is None else f"{published[0]:.2f} / {published[1]:.2f}")
        table.add_row(*cells)
    return table


@contextmanager
def _episode_progress(
    title: str, total: int, quiet: bool = False
) -> Iterator[Callable[[dict[str, Any]], None]]:
    """What to call with each finished episode's row: a progress bar on a terminal, one
    plain line per episode otherwise (a log, a pipe, nohup), nothing when `quiet`."""
    if quiet:
        yield lambda row: None
        return
    if not sys.stdout.isatty():
        yield ProgressLines(title, total, _log)
        return
    columns = (TextColumn(f"[bold]{title}"), BarColumn(), MofNCompleteColumn(),
               TimeElapsedColumn(), _TimeLeftColumn())  # fmt: skip
    with Progress(*columns, console=console) as progress:
        task = _timed_task(progress, total)
        done = 0

        def advance(row: dict[str, Any]) -> None:
            nonlocal done
            done += 1
            _advance_to(progress, task, done)

        yield advance


class _TimeLeftColumn(ProgressColumn):
    """Time left at the mean pace of the task's units so far, counted down between them.

    Rich's own estimate averages over the last 30 s only, and shows none when a unit (a
    training episode, a long evaluation episode) takes longer; this is the estimate of
    the plain lines instead (`ProgressLines`). Tasks made by `_timed_task` and moved by
    `_advance_to` carry it.
    """

    def render(self, task: Task) -> Text:
        """`M:SS left`, or `-:-- left` before the first unit is done."""
        at, left = task.fields.get("left") or (0.0, None)
        if task.finished:
            text = clock(0)
        elif left is None:
            text = "-:--"
        else:
            text = clock(max(0.0, left - (time.monotonic() - at)))
        return Text(f"{text} left", style="progress.remaining")


def _timed_task(bar: Progress, total: int, completed: int = 0, **fields: Any) -> TaskID:
    """A task of `bar` whose time left `_TimeLeftColumn` shows; a continued run starts
    part done (`completed`), and its pace counts from here."""
    return bar.add_task(
        fields.pop("description", ""),
        total=total,
        completed=completed,
        first=completed,
        since=time.monotonic(),
        left=None,
        **fields,
    )


def _advance_to(bar: Progress, task_id: TaskID, completed: int, **fields: Any) -> None:
    """Move a `_timed_task` to `completed` units done, with its new time left."""
    task = next(t for t in bar.tasks if t.id == task_id)
    total = fields.get("total", task.total) or 0
    now = time.monotonic()
    done = completed - task.fields["first"]
    pace = (now - task.fields["since"]) / done if done > 0 else None
    left = (now, pace * (total - completed)) if pace is not None else None
    bar.update(task_id, completed=completed, left=left, **fields)


@contextmanager
def _work_progress(quiet: bool) -> Iterator[tuple[Callable[[str], None], ProgressHook | None]]:
    """The `log` and `progress` of a long command's library function (compare, bench,
    pretrain): on a terminal, the log's lines above one bar per task (done / total,
    elapsed, time left, a note on the last unit); otherwise the log alone, to which the
    library then writes a plain line per finished unit (a log, a pipe, nohup); with
    `quiet`, nothing."""
    if quiet:
        yield (lambda line: None), None
        return
    if not sys.stdout.isatty():
        yield _log, None
        return
    columns = (
        TextColumn("{task.fields[name]}", style="bold", markup=False),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        _TimeLeftColumn(),
        TextColumn("{task.description}", markup=False),
    )
    with Progress(*columns, console=console) as bar:
        tasks: dict[str, TaskID] = {}

        def advance(task: str, done: int, total: int, note: str) -> None:
            if task not in tasks:
                tasks[task] = _timed_task(bar, total, done, description=note, name=task)
            _advance_to(bar, tasks[task], done, total=total, description=note)

        yield _log, advance


def _evaluate(
    spec: PolicySpec,
    jobs: list[Any],
    categories: list[str],
    out: Path,
    workers: int | None,
    title: str,
    recorder: EpisodeRecorder | None = None,
    address: str | None = None,
    quiet: bool = False,
) -> list[dict[str, Any]]:
    """Run the evaluation with progress (default workers: the usable CPUs); its summary."""
    if recorder is not None:
        workers = 1  # pictures and videos are taken in this process
    elif workers is None:
        workers = usable_cpus()
    with _episode_progress(title, len(jobs), quiet) as on_row:
        summary = run_evaluation(
            spec, jobs, categories, out, _command_line(), workers, recorder, on_row, address
        )
    if recorder is not None:
        recorder.close()
    return summary


def _evaluate_and_print(
    spec: PolicySpec,
    jobs: list[Any],
    categories: list[str],
    out: Path,
    workers: int | None,
    title: str,
    recorder: EpisodeRecorder | None = None,
    address: str | None = None,
    quiet: bool = False,
    reference: Mapping[str, tuple[float, float]] | None = None,
) -> None:
    summary = _evaluate(spec, jobs, categories, out, workers, title, recorder, address, quiet)
    heading = f"{title} ({spec.kind}, rules {policy_rules(spec)})"
    console.print(_summary_table(heading, summary, console.width, reference))
    console.print(f"wrote {out / 'episodes.csv'} and {out / 'summary.csv'}")


@app.command("eval")
def eval_command(
    checkpoint: CheckpointOption = None,
    density: Annotated[
        list[Density] | None, typer.Option(help="Clutter density (repeatable).")
    ] = None,
    scenario: Annotated[
        list[Path] | None, typer.Option(help="Scenario TOML file (repeatable).")
    ] = None,
    episodes: Annotated[
        int, typer.Option(min=1, help="Episodes per density (per file for scenarios and vpg-hard).")
    ] = 10,
    seed: SeedOption = 1000,
    out: OutOption = None,
    policy: PolicyOption = PolicyName.learned,
    preset_name: PresetOption = PresetName.lite,
    record: Annotated[
        Path | None,
        typer.Option(
            help="Video of the first episode, beside it the heightmaps and each action: "
            "FILE.mp4 (H.264 where OpenCV has it, else VP9) or FILE.webm (VP9)."
        ),
    ] = None,
    heatmaps: Annotated[
        Path | None, typer.Option(help="Folder for one Q-map PNG per decision (first episode).")
    ] = None,
    workers: WorkersOption = None,
    learn: LearnOption = False,
    rules: RulesOption = None,
    device: DeviceOption = "auto",
    gui: GuiOption = False,
    address: AddressOption = None,
    feed: FeedOption = None,
    quiet: QuietOption = False,
    settings: SetOption = None,
) -> None:
    """Evaluate a policy greedily on clutter densities and scenario files."""
    with user_errors():
        if record is not None:
            check_video_path(record)  # before any work: a video that cannot be written
        if heatmaps is not None and policy.value != "learned":
            raise GsctlError("--heatmaps: Q maps exist only for --policy learned")
        densities = [d.value for d in density or []]
        files = list(scenario or [])
        jobs, categories = plan_evaluation(
            densities or ([] if files else ["max"]), files, episodes, seed
        )
        spec = policy_spec(
            policy.value,
            checkpoint,
            preset_name.value,
            device,
            rules,
            learn,
            gui,
            feed,
            settings or [],
        )
        folder = out or Path("results") / f"eval-{policy.value}-{_stamp()}"
        recorder = EpisodeRecorder(record, heatmaps) if record or heatmaps else None
        _evaluate_and_print(
            spec, jobs, categories, folder, workers, "eval", recorder, address, quiet
        )


app.command("evaluate", help="Alias of `gsctl eval`.")(eval_command)


@app.command("test-clutter")
def test_clutter(
    checkpoint: CheckpointOption = None,
    episodes: Annotated[int, typer.Option(min=1, help="Episodes per density.")] = 30,
    seed: SeedOption = 1000,
    out: OutOption = None,
    policy: PolicyOption = PolicyName.learned,
    preset_name: PresetOption = PresetName.lite,
    workers: WorkersOption = None,
    learn: LearnOption = False,
    rules: RulesOption = None,
    device: DeviceOption = "auto",
    address: AddressOption = None,
    feed: FeedOption = None,
    quiet: QuietOption = False,
    settings: SetOption = None,
) -> None:
    """The paper's Table 1: min, medium, max clutter and the complicated scenarios."""
    with user_errors():
        jobs, categories = plan_evaluation(list(CATEGORIES), [], episodes, seed)
        spec = policy_spec(
            policy.value,
            checkpoint,
            preset_name.value,
            device,
            rules,
            learn,
            feed=feed,
            settings=settings or [],
        )
        folder = out or Path("results") / f"test-clutter-{policy.value}-{_stamp()}"
        _evaluate_and_print(
            spec,
            jobs,
            categories,
            folder,
            workers,
            "test-clutter",
            address=address,
            quiet=quiet,
            reference=PAPER_TABLE1,
        )


@app.command()
def paired(
    a: Annotated[Path, typer.Argument(help="Evaluation folder (eval, test-clutter, test-vpg).")],
    b: Annotated[Path, typer.Argument(help="Evaluation folder measured with the same --seed.")],
    out: Annotated[
        Path | None,
        typer.Option(help="CSV file to write (default: results/paired-<time>.csv)."),
    ] = None,
) -> None:
    """Compare two evaluations of the same scenes episode by episode (A - B, standard error)."""
    with user_errors():
        path = out or Path("results") / f"paired-{_stamp()}.csv"
        rows = write_paired(a, b, path)
        console.print(_paired_table(rows, a, b))
        console.print(f"wrote {path}")


def _paired_table(rows: list[dict[str, Any]], a: Path, b: Path) -> Table:
    table = Table(
        title=f"A = {a} ({rows[0]['a']}), B = {b} ({rows[0]['b']})",
        box=box.SIMPLE_HEAD,
        show_edge=False,
        pad_edge=False,
    )
    for name in ("category", "metric", "pairs", "A", "B", "A - B", "± 95%", "A ahead / B ahead"):
        table.add_column(name, justify="left" if name in ("category", "metric") else "right")
    for row in rows:
        table.add_row(
            row["category"],
            row["metric"].replace("_", " "),
            str(row["pairs"]),
            _fmt(row["a_mean"]),
            _fmt(row["b_mean"]),
            _fmt(row["difference"]),
            _fmt(row["difference_ci95"]),
            f"{row['a_ahead']} / {row['b_ahead']}",
        )
    return table


@app.command("test-vpg")
def test_vpg(
    checkpoint: CheckpointOption = None,
    episodes: Annotated[
        int,
        typer.Option(
            min=1, help="Runs of each of the 11 hard cases (VPG: 10), and random clutters."
        ),
    ] = 10,
    seed: SeedOption = 1000,
    out: OutOption = None,
    policy: PolicyOption = PolicyName.learned,
    preset_name: PresetOption = PresetName.lite,
    workers: WorkersOption = None,
    learn: LearnOption = False,
    rules: RulesOption = None,
    device: DeviceOption = "auto",
    address: AddressOption = None,
    feed: FeedOption = None,
    quiet: QuietOption = False,
    settings: SetOption = None,
) -> None:
    """VPG's Tables I and II: 30 random blocks and its 11 hard cases, beside VPG and SPOT."""
    with user_errors():
        jobs, categories = plan_evaluation(list(VPG_CATEGORIES), [], episodes, seed)
        spec = policy_spec(
            policy.value,
            checkpoint,
            preset_name.value,
            device,
            rules,
            learn,
            feed=feed,
            settings=settings or [],
        )
        folder = out or Path("results") / f"test-vpg-{policy.value}-{_stamp()}"
        summary = _evaluate(
            spec, jobs, categories, folder, workers, "test-vpg", address=address, quiet=quiet
        )
        heading = f"VPG's Tables I and II ({spec.kind}, rules {policy_rules(spec)})"
        table = Table(title=heading, box=box.SIMPLE_HEAD, show_edge=False, pad_edge=False)
        for name in TABLE_HEADERS:
            table.add_column(name, justify="right" if "%" in name else "left", no_wrap=True)
        for row in vpg_table(summary, f"gsctl, {spec.kind}"):
            table.add_row(*row)
        console.print(table)
        console.print(f"wrote {folder / 'episodes.csv'} and {folder / 'summary.csv'}")


@app.command("rules")
def rules_command() -> None:
    """List the evaluation rules, their default values and the named rule sets."""
    table = Table(title="evaluation rules (applied in this order; docs/rules.md)")
    for name in ("rule", "default", "what it does"):
        table.add_column(name)
    for name, default, summary in describe_rules():
        table.add_row(name, default, summary)
    console.print(table)


# ---------------------------------------------------------------- compare / export / bench


@app.command()
def compare(
    variants: Annotated[list[str], typer.Argument(help=" ".join(VARIANTS))],
    preset_name: Annotated[PresetName, typer.Option("--preset", help="Preset.")] = PresetName.lite,
    episodes: Annotated[
        int | None, typer.Option(min=1, help="Training episodes per learned variant.")
    ] = None,
    eval_episodes: Annotated[
        int, typer.Option(min=1, help="Evaluation episodes per density.")
    ] = 10,
    seed: Annotated[int, typer.Option(help="Seed of training and evaluation.")] = 0,
    out: Annotated[Path | None, typer.Option(help="Output folder.")] = None,
    from_runs: Annotated[
        list[Path] | None,
        typer.Option("--from", help="Existing run folder to reuse instead of training."),
    ] = None,
    pretrained: Annotated[
        Path | None,
        typer.Option(help="Trunk weights (ImageNet or gsctl pretrain's), DenseNet-style trunk."),
    ] = None,
    pretrained_resnet: Annotated[
        Path | None,
        typer.Option(help="Trunk weights of the ResNet-style trunk (resnet; else from scratch)."),
    ] = None,
    plan: Annotated[
        bool, typer.Option("--plan", help="Print the runs it would train or reuse, and stop.")
    ] = False,
    jobs: Annotated[int, typer.Option(min=1, help="Variants trained in parallel.")] = 1,
    no_eval: Annotated[
        bool, typer.Option("--no-eval", help="Compare the training curves only (no evaluation).")
    ] = False,
    rules: RulesOption = None,
    address: AddressOption = None,
    feed: FeedOption = None,
    quiet: QuietOption = False,
    settings: SetOption = None,
) -> None:
    """Train and evaluate variants side by side (G&S, baseline, ResNet, ablations).

    A variant takes settings after its name: resnet@train.gamma=0.3@train.seed=1.
    """
    signal.signal(signal.SIGTERM, _interrupt)  # `kill PID` saves and stops as Ctrl-C does
    with user_errors():
        config = with_feed(preset(preset_name.value), feed)
        if rules is not None:
            config = config.with_overrides(eval={"rules": rules})
        config = with_settings(config, settings or [])
        folder = out or Path("results") / f"compare-{_stamp()}"
        if plan:
            learned = plan_compare(
                variants,
                config,
                episodes,
                seed,
                folder,
                list(from_runs or []),
                str(pretrained) if pretrained else "",
                _log,
                str(pretrained_resnet) if pretrained_resnet else "",
            )
            console.print(plan_table(learned, config, folder))
            return
        with _work_progress(quiet) as (log, progress):
            table = run_compare(
                variants,
                config,
                episodes=episodes,
                eval_episodes=eval_episodes,
                seed=seed,
                out=folder,
                from_runs=list(from_runs or []),
                pretrained=str(pretrained) if pretrained else "",
                jobs=jobs,
                log=log,
                evaluate_variants=not no_eval,
                address=address,
                pretrained_resnet=str(pretrained_resnet) if pretrained_resnet else "",
                progress=progress,
                command=_command_line(),
            )
        console.print(table)
        console.print(f"wrote {folder}")


@app.command()
def export(
    out: Annotated[Path, typer.Option(help="Output model file.")],
    export_format: Annotated[
        ExportFormat, typer.Option("--format", help="torchscript or onnx.")
    ] = ExportFormat.torchscript,
    checkpoint: CheckpointOption = None,
) -> None:
    """Export the Q-network (all FCNs and rotations) with a JSON manifest."""
    with user_errors():
        manifest = export_checkpoint(checkpoint or DEFAULT_CHECKPOINT, export_format.value, out)
        check = json.loads(manifest.read_text())["export_check"]
        console.print(
            f"wrote {out} and {manifest} (against PyTorch: max |dQ| "
            f"{check['max_abs_diff']:.3g}, tolerance {check['tolerance']:g})"
        )


@app.command()
def bench(
    preset_name: Annotated[PresetName, typer.Option("--preset", help="Preset.")] = PresetName.lite,
    backbone: Annotated[
        str | None,
        typer.Option(
            help="Trunk to measure instead of the preset's: " + ", ".join(BACKBONES) + "."
        ),
    ] = None,
    device: Annotated[str, typer.Option(help="auto, cpu or cuda.")] = "cpu",
    repeat: Annotated[int, typer.Option(min=1, help="Repetitions of each measurement.")] = 5,
    json_path: Annotated[Path | None, typer.Option("--json", help="Write results as JSON.")] = None,
    only: Annotated[
        list[str] | None,
        typer.Option(
            help="Measure only these parts: decision, train, sim, memory, throughput "
            "(repeatable; default all but throughput, which trains for minutes)."
        ),
    ] = None,
    seconds: Annotated[
        float,
        typer.Option(min=10.0, help="Wall seconds of each training run of --only throughput."),
    ] = 300.0,
    quiet: QuietOption = False,
) -> None:
    """Measure decision, training-step and simulation speed, and the optimisation ratios."""
    with user_errors():
        config = preset(preset_name.value)
        if backbone is not None:
            config = config.with_overrides(model={"backbone": checked_backbone(backbone)})
        with _work_progress(quiet) as (log, progress):
            results = run_bench(
                config,
                device=device,
                repeat=repeat,
                json_path=json_path,
                log=log,
                only=only,
                throughput_seconds=seconds,
                progress=progress,
            )
        console.print(bench_table(results))
        if json_path is not None:
            console.print(f"wrote {json_path}")


@app.command()
def curve(
    runs: Annotated[
        list[Path],
        typer.Argument(
            help="Run folders or episodes.csv files; several are joined in episode order "
            "(a run warm-started from another continues its episode numbers)."
        ),
    ],
    out: Annotated[Path, typer.Option(help="PNG file to write.")],
    window: Annotated[int, typer.Option(min=1, help="Moving-average window, episodes.")] = 50,
    overlay: Annotated[
        bool,
        typer.Option("--overlay", help="Each run its own curves on one figure (to compare runs)."),
    ] = False,
    x: Annotated[
        str, typer.Option("--x", help="Horizontal axis: " + " or ".join(CURVE_AXES) + ".")
    ] = "episode",
) -> None:
    """Draw a training curve (success rate, grasp success vs episode) from episodes.csv."""
    with user_errors():
        write_training_curve(runs, out, window, overlay, x)
        console.print(f"wrote {out}")


@app.command()
def ship(
    run: Annotated[Path, typer.Argument(help="Training run folder.")],
    out: Annotated[Path, typer.Option(help="Checkpoint file to write (its card beside it).")],
    results: Annotated[
        Path | None, typer.Option(help="Evaluation folder whose summary goes into the card.")
    ] = None,
    full: Annotated[
        bool, typer.Option("--full", help="Keep optimizer and counters, so it can be resumed.")
    ] = False,
    rules: RulesOption = None,
) -> None:
    """Write a run's weights as a deployable checkpoint with its training card."""
    with user_errors():
        card = ship_checkpoint(run, out, results, full, rules)
        console.print(f"wrote {out} and {card}")


@app.command()
def pretrain(
    backbone: Annotated[str, typer.Option(help="Trunk to pretrain: dense_lite or res_lite.")],
    out: Annotated[Path, typer.Option(help="State-dict file to write; its card is FILE.json.")],
    preset_name: Annotated[
        PresetName, typer.Option("--preset", help="Preset: heightmap grid and trunk width.")
    ] = PresetName.lite,
    samples: Annotated[int, typer.Option(min=1, help="Training samples to render.")] = 6000,
    heldout: Annotated[int, typer.Option(min=1, help="Held-out samples to render.")] = 1000,
    epochs: Annotated[int, typer.Option(min=1, help="Passes over the training samples.")] = 12,
    seed: Annotated[int, typer.Option(help="Seed of the data and the training.")] = 0,
    data: Annotated[
        Path | None,
        typer.Option(help="Rendered samples (.npz): read when present, else written there."),
    ] = None,
    threads: Annotated[int | None, typer.Option(min=1, help="CPU threads for torch.")] = None,
    force: Annotated[bool, typer.Option("--force", help="Replace an existing FILE.")] = False,
    quiet: QuietOption = False,
) -> None:
    """Pretrain a CPU trunk on rendered heightmaps; the file loads with --pretrained."""
    if threads is not None:
        torch.set_num_threads(threads)
    with user_errors():
        with _work_progress(quiet) as (log, progress):
            card = run_pretrain(
                backbone,
                out,
                preset_name.value,
                samples=samples,
                heldout=heldout,
                epochs=epochs,
                seed=seed,
                force=force,
                data=data,
                command=_command_line(),
                log=log,
                progress=progress,
            )
        console.print(f"wrote {out} and {card}")


# ------------------------------------------------------------------------- scenarios


@scenario_app.command("check")
def scenario_check(
    files: Annotated[list[Path], typer.Argument(help="Scenario TOML files.")],
    preset_name: Annotated[PresetName, typer.Option("--preset", help="Preset.")] = PresetName.lite,
) -> None:
    """Validate scenario files: format, shapes, workspace bounds, and that they settle."""
    with user_errors():
        config = preset(preset_name.value)
        for path in files:
            scene = check_scenario(path, config.workspace, config.sim)
            console.print(f"ok  {path}: {scene.name} ({len(scene.objects)} objects)")


@scenario_app.command("show")
def scenario_show(
    file: Annotated[Path, typer.Argument(help="Scenario TOML file.")],
    out: Annotated[Path, typer.Option(help="PNG file to write.")],
    preset_name: Annotated[PresetName, typer.Option("--preset", help="Preset.")] = PresetName.lite,
) -> None:
    """Picture of the settled scene: camera view, colour and height heightmaps."""
    with user_errors():
        config = preset(preset_name.value)
        render_scenario(file, out, config.workspace, config.sim)
        console.print(f"wrote {out}")


@scenario_app.command("import-vpg")
def scenario_import_vpg(
    cases: Annotated[list[Path], typer.Argument(help="VPG test-case files (test-10-obj-NN.txt).")],
    out: Annotated[Path, typer.Option(help="Folder for the scenario files and the meshes.")],
    meshes: Annotated[
        Path | None,
        typer.Option(help="Folder of VPG's meshes (default: blocks/ beside the cases' folder)."),
    ] = None,
) -> None:
    """Convert VPG's simulation test cases into scenario files, with their meshes."""
    with user_errors():
        for case in import_cases(cases, out, meshes, decompose=write_decomposition):
            for note in case.notes:
                console.print(f"note: {note}", highlight=False, soft_wrap=True)
            console.print(f"wrote {out / case.name}.toml ({len(case.objects)} objects)")
