"""The evaluation commands: `gsctl eval` (and its alias `evaluate`), `test-clutter`,
`paired`, `test-vpg` and `rules`, with the summary tables they print."""

from __future__ import annotations

import functools
import inspect
from collections.abc import Callable, Mapping
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Annotated, Any

import typer
from rich import box
from rich.measure import Measurement
from rich.table import Table

from gsctl.agents.rules import describe_rules, parse_rules
from gsctl.cli.base import (
    AddressOption,
    CheckpointOption,
    Density,
    DeviceOption,
    FeedOption,
    GuiOption,
    LearnOption,
    ObjectSetOption,
    OutOption,
    PolicyName,
    PolicyOption,
    PresetName,
    PresetOption,
    QuietOption,
    RulesOption,
    SeedOption,
    SetOption,
    WorkersOption,
    app,
    command_line,
    console,
    episode_progress,
    fmt,
    stamp,
    user_errors,
)
from gsctl.core.config import CATEGORIES, PAPER_TABLE1, VPG_CATEGORIES
from gsctl.core.errors import GsctlError
from gsctl.core.hosts import usable_cpus
from gsctl.core.plots import check_video_path
from gsctl.eval.evaluation import PolicySpec, plan_evaluation, policy_rules, policy_spec
from gsctl.eval.folders import run_evaluation
from gsctl.eval.paired import write_paired
from gsctl.eval.recording import EpisodeRecorder
from gsctl.scenes.vpg import TABLE_HEADERS, vpg_table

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
        table = _summary_rows(summary, with_ci, reference)
        table.title = title
        # Measured unconstrained: the widest the table would like to be.
        if Measurement.get(console, console.options.update_width(10_000), table).maximum <= width:
            return table
    table.caption = "means; their 95% confidence intervals are in summary.csv"
    return table


def _summary_rows(
    summary: list[dict[str, Any]],
    with_ci: bool,
    reference: Mapping[str, tuple[float, float]] | None,
) -> Table:
    table = Table(box=box.SIMPLE_HEAD, show_edge=False, pad_edge=False, collapse_padding=True)
    for name in SUMMARY_HEADERS:
        table.add_column(name, justify="left" if name == "category" else "right", no_wrap=True)
    if reference is not None:
        table.add_column("paper", justify="right", no_wrap=True)
    for row in summary:

        def cell(key: str, row: dict[str, Any] = row) -> str:
            ci = row.get(f"{key}_ci95") if with_ci else None
            text = fmt(row[key])
            return text if text == "-" or ci is None or ci != ci else f"{text} ± {ci:.3f}"

        cells = [
            row["category"],
            str(row["episodes"]),
            cell("success_rate"),
            cell("grasp_success"),
            cell("completion"),
            cell("action_efficiency"),
            fmt(row["actions_mean"], 1),
            fmt(row["wall_s_mean"], 1),
        ]
        if reference is not None:
            published = reference.get(row["category"])
            cells.append("-" if published is None else f"{published[0]:.2f} / {published[1]:.2f}")
        table.add_row(*cells)
    return table


@dataclass(frozen=True)
class EvaluationOptions:
    """The options `eval`, `test-clutter` and `test-vpg` share, declared once
    (`evaluation_command`)."""

    checkpoint: Path | None
    """The learned policy's checkpoint (None: the shipped one)."""
    seed: int
    """Evaluation seed."""
    out: Path | None
    """Output folder (None: results/<command>-<policy>-<time>)."""
    policy: PolicyName
    """Policy to evaluate."""
    preset_name: PresetName
    """Preset of the heuristic and random policies."""
    workers: int | None
    """Parallel episode processes (None: the usable CPUs)."""
    learn: bool
    """Test-time learning."""
    rules: str | None
    """Evaluation rules (None: the checkpoint's, else the preset's)."""
    device: str
    """Torch device of a learned policy."""
    address: str | None
    """Ray cluster of the workers (None: a local instance)."""
    feed: str | None
    """How objects enter (None: the checkpoint's or the preset's)."""
    quiet: bool
    """No progress output."""
    settings: list[str] | None
    """`--set section.field=value` overrides."""

    def spec(self, gui: bool = False, object_set: str | None = None) -> PolicySpec:
        """The policy these options ask for (`object_set`: a command's --object-set)."""
        return policy_spec(
            self.policy.value,
            self.checkpoint,
            self.preset_name.value,
            self.device,
            self.rules,
            self.learn,
            gui,
            self.feed,
            self.settings or [],
            object_set,
        )

    def folder(self, command: str) -> Path:
        """The output folder: --out, else results/<command>-<policy>-<time>."""
        return self.out or Path("results") / f"{command}-{self.policy.value}-{stamp()}"


def _shared_parameters() -> list[inspect.Parameter]:
    """The typer parameters of EvaluationOptions' fields, in their order."""
    declared: dict[str, tuple[Any, Any]] = {
        "checkpoint": (CheckpointOption, None),
        "seed": (SeedOption, 1000),
        "out": (OutOption, None),
        "policy": (PolicyOption, PolicyName.learned),
        "preset_name": (PresetOption, PresetName.lite),
        "workers": (WorkersOption, None),
        "learn": (LearnOption, False),
        "rules": (RulesOption, None),
        "device": (DeviceOption, "auto"),
        "address": (AddressOption, None),
        "feed": (FeedOption, None),
        "quiet": (QuietOption, False),
        "settings": (SetOption, None),
    }
    assert list(declared) == [f.name for f in fields(EvaluationOptions)]
    return [
        inspect.Parameter(name, inspect.Parameter.KEYWORD_ONLY, default=default, annotation=kind)
        for name, (kind, default) in declared.items()
    ]


def evaluation_command(command: Callable[..., None]) -> Callable[..., None]:
    """An evaluation command with the shared options added: `command(options, **own)`
    receives them as one EvaluationOptions, after its own options in the help."""
    own = [p for p in inspect.signature(command, eval_str=True).parameters.values()]
    own = [p.replace(kind=inspect.Parameter.KEYWORD_ONLY) for p in own if p.name != "options"]
    shared = _shared_parameters()
    names = [p.name for p in shared]

    @functools.wraps(command)
    def run(**values: Any) -> None:
        options = EvaluationOptions(**{name: values.pop(name) for name in names})
        command(options, **values)

    parameters = [*own, *shared]
    run.__signature__ = inspect.Signature(parameters)  # type: ignore[attr-defined]
    run.__annotations__ = {p.name: p.annotation for p in parameters}
    return run


def evaluate_with_progress(
    spec: PolicySpec,
    jobs: list[Any],
    categories: list[str],
    out: Path,
    options: EvaluationOptions,
    title: str,
    recorder: EpisodeRecorder | None = None,
    reference: Mapping[str, tuple[float, float]] | None = None,
    table: bool = True,
) -> list[dict[str, Any]]:
    """Run the evaluation with progress (default workers: the usable CPUs), print its
    summary table unless `table` is false (the caller prints its own), and return it."""
    workers = options.workers
    if recorder is not None:
        workers = 1  # pictures and videos are taken in this process
    elif workers is None:
        workers = usable_cpus()
    with episode_progress(title, len(jobs), options.quiet) as on_row:
        summary = run_evaluation(
            spec, jobs, categories, out, command_line(), workers, recorder, on_row,
            options.address,
        )  # fmt: skip
    if recorder is not None:
        recorder.close()
    if table:
        heading = f"{title} ({spec.kind}, rules {parse_rules(policy_rules(spec)).name})"
        console.print(_summary_table(heading, summary, console.width, reference))
        console.print(f"wrote {out / 'episodes.csv'} and {out / 'summary.csv'}")
    return summary


@app.command("eval")
@evaluation_command
def eval_command(
    options: EvaluationOptions,
    density: Annotated[
        list[Density] | None, typer.Option(help="Clutter density (repeatable).")
    ] = None,
    scenario: Annotated[
        list[Path] | None, typer.Option(help="Scenario TOML file (repeatable).")
    ] = None,
    episodes: Annotated[
        int, typer.Option(min=1, help="Episodes per density (per file for scenarios and vpg-hard).")
    ] = 10,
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
    gui: GuiOption = False,
    object_set: ObjectSetOption = None,
) -> None:
    """Evaluate a policy greedily on clutter densities and scenario files."""
    with user_errors():
        if record is not None:
            check_video_path(record)  # before any work: a video that cannot be written
        if heatmaps is not None and options.policy.value != "learned":
            raise GsctlError("--heatmaps: Q maps exist only for --policy learned")
        densities = [d.value for d in density or []]
        files = list(scenario or [])
        spec = options.spec(gui, object_set)
        jobs, categories = plan_evaluation(
            densities or ([] if files else ["max"]), files, episodes, options.seed,
            spec.config.sim.object_set,
        )  # fmt: skip
        recorder = EpisodeRecorder(record, heatmaps) if record or heatmaps else None
        folder = options.folder("eval")
        evaluate_with_progress(spec, jobs, categories, folder, options, "eval", recorder)


app.command("evaluate", help="Alias of `gsctl eval`.")(eval_command)


@app.command("test-clutter")
@evaluation_command
def test_clutter(
    options: EvaluationOptions,
    episodes: Annotated[int, typer.Option(min=1, help="Episodes per density.")] = 30,
    object_set: ObjectSetOption = None,
) -> None:
    """The paper's Table 1: min, medium, max clutter and the complicated scenarios."""
    with user_errors():
        spec = options.spec(object_set=object_set)
        jobs, categories = plan_evaluation(
            list(CATEGORIES), [], episodes, options.seed, spec.config.sim.object_set
        )
        folder = options.folder("test-clutter")
        evaluate_with_progress(
            spec, jobs, categories, folder, options, "test-clutter", reference=PAPER_TABLE1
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
        path = out or Path("results") / f"paired-{stamp()}.csv"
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
            fmt(row["a_mean"]),
            fmt(row["b_mean"]),
            fmt(row["difference"]),
            fmt(row["difference_ci95"]),
            f"{row['a_ahead']} / {row['b_ahead']}",
        )
    return table


@app.command("test-vpg")
@evaluation_command
def test_vpg(
    options: EvaluationOptions,
    episodes: Annotated[
        int,
        typer.Option(
            min=1, help="Runs of each of the 11 hard cases (VPG: 10), and random clutters."
        ),
    ] = 10,
) -> None:
    """VPG's Tables I and II: 30 random blocks and its 11 hard cases, beside VPG and SPOT."""
    with user_errors():
        jobs, categories = plan_evaluation(list(VPG_CATEGORIES), [], episodes, options.seed)
        spec = options.spec()
        folder = options.folder("test-vpg")
        summary = evaluate_with_progress(
            spec, jobs, categories, folder, options, "test-vpg", table=False
        )
        heading = (
            f"VPG's Tables I and II ({spec.kind}, rules {parse_rules(policy_rules(spec)).name})"
        )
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
