"""The `gsctl` command line's application: the typer app, its console and error handling,
the options several commands share, and the progress display of the long commands.

Each command (gsctl.cli.train, .evaluate, .compare, .tools) parses its options, calls one
library function and prints. Every user error derives from `gsctl.core.errors.GsctlError`;
in the command line, and only there, it becomes one line on stderr and exit code 1
(`user_errors`), as a usage error does (`_OneLineUsageErrors`).
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from datetime import datetime
from enum import StrEnum
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.markup import escape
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
from rich.text import Text
from typer.core import TyperGroup

from gsctl import __version__
from gsctl.core.config import EVAL_DENSITIES, EXPORT_FORMATS, METHODS, POLICIES, PRESETS
from gsctl.core.errors import GsctlError
from gsctl.core.progress import ProgressHook
from gsctl.eval.evaluation import ProgressLines, clock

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
ObjectSetOption = Annotated[
    str | None,
    typer.Option(
        "--object-set",
        help="What the random clutter (min, medium, max) is made of: blocks (the paper's 10 "
        "shapes), random, daily or mixed (docs/novel.md); default blocks, whatever a policy "
        "was trained on. Its categories are then named random-min, ...",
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
ThreadsOption = Annotated[
    int | None,
    typer.Option(min=1, help="CPU threads for torch (1 when other jobs share the cores)."),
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


def command_line() -> str:
    return "gsctl " + " ".join(sys.argv[1:])


def stamp() -> str:
    return datetime.now().strftime("%Y%m%d-%H%M%S")


def fmt(value: Any, digits: int = 3) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "-"
    if isinstance(value, float):
        return f"{value:.{digits}f}"
    return str(value)


def log_line(text: str) -> None:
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


def interrupt(signum: int, frame: Any) -> None:
    """SIGTERM's handler in the long commands: `kill PID` stops them as Ctrl-C does."""
    raise KeyboardInterrupt


# ------------------------------------------------------------------------- progress


@contextmanager
def episode_progress(
    title: str, total: int, quiet: bool = False
) -> Iterator[Callable[[dict[str, Any]], None]]:
    """What to call with each finished episode's row: a progress bar on a terminal, one
    plain line per episode otherwise (a log, a pipe, nohup), nothing when `quiet`."""
    if quiet:
        yield lambda row: None
        return
    if not sys.stdout.isatty():
        yield ProgressLines(title, total, log_line)
        return
    columns = (TextColumn(f"[bold]{title}"), BarColumn(), MofNCompleteColumn(),
               TimeElapsedColumn(), TimeLeftColumn())  # fmt: skip
    with Progress(*columns, console=console) as progress:
        task = timed_task(progress, total)
        done = 0

        def advance(row: dict[str, Any]) -> None:
            nonlocal done
            done += 1
            advance_to(progress, task, done)

        yield advance


class TimeLeftColumn(ProgressColumn):
    """Time left at the mean pace of the task's units so far, counted down between them.

    Rich's own estimate averages over the last 30 s only, and shows none when a unit (a
    training episode, a long evaluation episode) takes longer; this is the estimate of
    the plain lines instead (`ProgressLines`). Tasks made by `timed_task` and moved by
    `advance_to` carry it.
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


def timed_task(bar: Progress, total: int, completed: int = 0, **fields: Any) -> TaskID:
    """A task of `bar` whose time left `TimeLeftColumn` shows; a continued run starts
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


def advance_to(bar: Progress, task_id: TaskID, completed: int, **fields: Any) -> None:
    """Move a `timed_task` to `completed` units done, with its new time left."""
    task = next(t for t in bar.tasks if t.id == task_id)
    total = fields.get("total", task.total) or 0
    now = time.monotonic()
    done = completed - task.fields["first"]
    pace = (now - task.fields["since"]) / done if done > 0 else None
    left = (now, pace * (total - completed)) if pace is not None else None
    bar.update(task_id, completed=completed, left=left, **fields)


@contextmanager
def work_progress(quiet: bool) -> Iterator[tuple[Callable[[str], None], ProgressHook | None]]:
    """The `log` and `progress` of a long command's library function (compare, bench,
    pretrain): on a terminal, the log's lines above one bar per task (done / total,
    elapsed, time left, a note on the last unit); otherwise the log alone, to which the
    library then writes a plain line per finished unit (a log, a pipe, nohup); with
    `quiet`, nothing."""
    if quiet:
        yield (lambda line: None), None
        return
    if not sys.stdout.isatty():
        yield log_line, None
        return
    columns = (
        TextColumn("{task.fields[name]}", style="bold", markup=False),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TimeLeftColumn(),
        TextColumn("{task.description}", markup=False),
    )
    with Progress(*columns, console=console) as bar:
        tasks: dict[str, TaskID] = {}

        def advance(task: str, done: int, total: int, note: str) -> None:
            if task not in tasks:
                tasks[task] = timed_task(bar, total, done, description=note, name=task)
            advance_to(bar, tasks[task], done, total=total, description=note)

        yield log_line, advance
