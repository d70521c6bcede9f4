"""The `gsctl` command line: thin typer commands over the library.

Domain errors become one readable line on stderr and exit code 1 here, and only here.
"""

from __future__ import annotations

import json
import math
import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import asdict
from datetime import datetime
from enum import StrEnum
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from gsctl import __version__
from gsctl.config import BACKBONES, ConfigError, preset
from gsctl.errors import GsctlError

app = typer.Typer(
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

PACKAGE_ROOT = Path(__file__).resolve().parent.parent
DEFAULT_CHECKPOINT = PACKAGE_ROOT / "checkpoints" / "gs-lite.pt"
"""The shipped lite G&S policy, used when --checkpoint is not given."""


class PresetName(StrEnum):
    paper = "paper"
    lite = "lite"
    smoke = "smoke"


class Method(StrEnum):
    gs = "gs"
    baseline = "baseline"


class Density(StrEnum):
    min = "min"
    medium = "medium"
    max = "max"
    complicated = "complicated"
    packed = "packed"


class PolicyName(StrEnum):
    learned = "learned"
    heuristic = "heuristic"
    random = "random"


class ExportFormat(StrEnum):
    torchscript = "torchscript"
    onnx = "onnx"


GuardOption = Annotated[
    bool,
    typer.Option(
        "--guard/--no-guard",
        help="Greedy policies skip an action that changed nothing until the scene changes.",
    ),
]
"""The evaluation commands' switch for `eval.guard`."""

SlideMarginOption = Annotated[
    float | None,
    typer.Option(
        min=0.0,
        help="A learned policy slides only if a slide's Q beats the best grasp's by more "
        "than this (default: the checkpoint's; 0 is the plain argmax).",
    ),
]
"""The evaluation commands' `eval.slide_margin`."""

SlideAfterOption = Annotated[
    int | None,
    typer.Option(
        min=0,
        help="A learned policy takes its best slide after this many grasps in a row that "
        "lifted nothing (default: the checkpoint's; 0: never).",
    ),
]
"""The evaluation commands' `eval.slide_after_failed_grasps`."""

ClearanceOption = Annotated[
    bool | None,
    typer.Option(
        "--grasp-clearance/--no-grasp-clearance",
        help="A learned policy never grasps where an open finger would land on something "
        "(default: the checkpoint's).",
    ),
]
"""The evaluation commands' `eval.grasp_clearance`."""
AvoidFailedOption = Annotated[
    bool | None,
    typer.Option(
        "--avoid-failed-grasps/--retry-failed-grasps",
        help="A learned policy does not repeat a grasp that placed nothing until a grasp "
        "places an object or a slide runs (default: the checkpoint's).",
        show_default=False,
    ),
]
"""The evaluation commands' `eval.avoid_failed_grasps`."""


def checked_backbone(name: str) -> str:
    """`name` if it is a known trunk, else ConfigError naming --backbone."""
    if name not in BACKBONES:
        raise ConfigError(
            f"--backbone: unknown backbone {name!r}; expected one of {', '.join(BACKBONES)}"
        )
    return name


@contextmanager
def user_errors() -> Iterator[None]:
    """Turn domain errors into `error: <message>` and exit code 1."""
    try:
        yield
    except GsctlError as exc:
        message = escape(str(exc))
        err_console.print(f"[bold red]error:[/] {message}", highlight=False, soft_wrap=True)
        raise typer.Exit(1) from None


def _stamp() -> str:
    return datetime.now().strftime("%Y%m%d-%H%M%S")


def _fmt(value: Any, digits: int = 3) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "-"
    if isinstance(value, float):
        return f"{value:.{digits}f}"
    return str(value)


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
    pretrained: Annotated[
        Path | None, typer.Option(help="Local ImageNet state dict file for the trunks.")
    ] = None,
    double_q: Annotated[
        bool, typer.Option("--double-q", help="Target network for the bootstrap term.")
    ] = False,
    device: Annotated[str, typer.Option(help="auto, cpu or cuda.")] = "auto",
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
    gui: Annotated[bool, typer.Option("--gui", help="Open PyBullet's window.")] = False,
    threads: Annotated[
        int | None,
        typer.Option(min=1, help="CPU threads for torch (1 when other jobs share the cores)."),
    ] = None,
) -> None:
    """Train G&S (or the supervised baseline) in the simulated work cell."""
    from gsctl.training import (
        Trainer,
        TrainingError,
        TrainingInterrupted,
        default_run_dir,
        stored_preset,
    )

    if threads is not None:
        import torch

        torch.set_num_threads(threads)
    with user_errors():
        if preset_name is not None:
            name = preset_name.value
        else:
            name = (stored_preset(run_dir) if resume and run_dir else None) or PresetName.lite.value
        config = preset(name)
        train_over: dict[str, Any] = {"method": method.value, "seed": seed, "device": device}
        model_over: dict[str, Any] = {}
        if episodes is not None:
            train_over["episodes"] = episodes
            train_over["epsilon_decay_episodes"] = episodes
        if objects is not None:
            train_over["objects"] = objects
        if objects_max is not None:
            low = objects if objects is not None else config.train.objects
            if objects_max < low:
                raise ConfigError(
                    f"--objects-max: expected at least --objects ({low}), got {objects_max}"
                )
            train_over["objects_max"] = objects_max
        if packed_fraction is not None:
            if not 0.0 <= packed_fraction <= 1.0:
                raise ConfigError(f"--packed-fraction: expected 0 to 1, got {packed_fraction}")
            train_over["packed_fraction"] = packed_fraction
        if lr is not None:
            if not lr > 0:
                raise ConfigError(f"--lr: expected a learning rate above 0, got {lr}")
            train_over["lr"] = lr
        if no_slide_rewards:
            train_over["slide_rewards"] = False
        if double_q:
            train_over["double_q"] = True
        if pretrained is not None:
            if not pretrained.is_file():
                raise TrainingError(f"--pretrained: file not found: {pretrained}")
            train_over["pretrained"] = str(pretrained)
        if init is not None:
            train_over["init"] = str(init)
        if backbone is not None:
            model_over["backbone"] = checked_backbone(backbone)
        if no_depth:
            model_over["depth"] = False
        config = config.with_overrides(train=train_over, model=model_over)
        if gui:
            config = config.with_overrides(sim={"gui": True})
        if resume and run_dir is None:
            raise TrainingError("--resume needs --run-dir DIR (the run to continue)")
        if resume and init is not None:
            raise TrainingError("--init starts a new run; it cannot be combined with --resume")
        folder = run_dir or default_run_dir(config)
        trainer = Trainer(config, folder, resume=resume, episodes=episodes)
        total = trainer.config.train.episodes
        console.print(
            f"training {trainer.config.train.method} ({trainer.config.preset}, "
            f"{trainer.config.model.backbone}) in {folder}: episodes {trainer.episode}..{total}"
        )
        try:
            _train_with_progress(trainer, quiet)
        except TrainingInterrupted as stop:
            err_console.print(
                f"interrupted: {stop.episode} episodes saved; continue with "
                f"gsctl train --resume --run-dir {stop.run_dir}"
            )
            raise typer.Exit(130) from None
        console.print(f"done: {trainer.episode} episodes in {folder}")


def _train_with_progress(trainer: Any, quiet: bool) -> None:
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    def line(report: Any) -> str:
        row = report.row
        return (
            f"ep {report.episode}: placed {row['placed']}/{row['objects']} in {row['actions']} "
            f"actions, success {_fmt(report.running_success)} grasp {_fmt(report.running_grasp)} "
            f"(last 50), eps {row['epsilon']:.3f}, loss {_fmt(row['loss_mean'], 4)}, "
            f"{row['wall_s']:.1f}s"
        )

    if quiet or not sys.stdout.isatty():
        trainer.run(lambda report: console.print(line(report), highlight=False, soft_wrap=True))
        return
    columns = (
        TextColumn("[bold]train"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TextColumn("{task.description}"),
    )
    with Progress(*columns, console=console) as progress:
        task = progress.add_task("", total=trainer.config.train.episodes, completed=trainer.episode)

        def on_episode(report: Any) -> None:
            progress.update(
                task,
                completed=report.episode + 1,
                description=(
                    f"success {_fmt(report.running_success)} grasp {_fmt(report.running_grasp)} "
                    f"eps {report.row['epsilon']:.3f} loss {_fmt(report.row['loss_mean'], 4)}"
                ),
            )

        trainer.run(on_episode)


# ----------------------------------------------------------------------- evaluation


def _policy_spec(
    policy: PolicyName,
    checkpoint: Path | None,
    preset_name: PresetName,
    device: str,
    gui: bool,
    learn: bool,
    guard: bool = True,
    slide_margin: float | None = None,
    slide_after: int | None = None,
    grasp_clearance: bool | None = None,
    avoid_failed: bool | None = None,
) -> Any:
    from gsctl.evaluation import PolicySpec, load_learned
    from gsctl.results import CheckpointError

    if policy is PolicyName.learned:
        path = checkpoint or DEFAULT_CHECKPOINT
        if not path.is_file():
            raise CheckpointError(
                f"--checkpoint: {path} not found"
                + (
                    " (no shipped policy yet; train one with gsctl train)"
                    if checkpoint is None
                    else ""
                )
            )
        config, _ = load_learned(str(path), "cpu")
        spec_device = "cpu" if device == "auto" else device
    else:
        config = preset(preset_name.value)
        spec_device = "cpu"
    if gui:
        config = config.with_overrides(sim={"gui": True})
    if learn:
        config = config.with_overrides(eval={"learn": True})
    config = config.with_overrides(eval={"guard": guard})
    if slide_margin is not None:
        config = config.with_overrides(eval={"slide_margin": slide_margin})
    if slide_after is not None:
        config = config.with_overrides(eval={"slide_after_failed_grasps": slide_after})
    if grasp_clearance is not None:
        config = config.with_overrides(eval={"grasp_clearance": grasp_clearance})
    if avoid_failed is not None:
        config = config.with_overrides(eval={"avoid_failed_grasps": avoid_failed})
    return PolicySpec(
        kind=policy.value,
        config=config,
        checkpoint=str(checkpoint or DEFAULT_CHECKPOINT) if policy is PolicyName.learned else "",
        device=spec_device,
        learn=learn,
    )


def _summary_table(title: str, summary: list[dict[str, Any]]) -> Table:
    table = Table(title=title)
    for name in ("category", "episodes", "success rate", "grasp success", "completion",
                 "action efficiency", "actions", "s / episode"):  # fmt: skip
        table.add_column(name, justify="left" if name == "category" else "right")
    for row in summary:

        def cell(key: str, row: dict[str, Any] = row) -> str:
            ci = row.get(f"{key}_ci95")
            text = _fmt(row[key])
            return text if ci is None or ci != ci else f"{text} ± {ci:.3f}"

        table.add_row(
            row["category"],
            str(row["episodes"]),
            cell("success_rate"),
            cell("grasp_success"),
            cell("completion"),
            cell("action_efficiency"),
            _fmt(row["actions_mean"], 1),
            _fmt(row["wall_s_mean"], 1),
        )
    return table


def _run_evaluation(
    spec: Any,
    jobs: list[Any],
    categories: list[str],
    out: Path,
    workers: int,
    hook: Callable[..., None] | None,
    title: str,
) -> None:
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from gsctl.evaluation import evaluate, write_results
    from gsctl.results import atomic_write_text

    with Progress(
        TextColumn(f"[bold]{title}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        console=console,
        disable=not sys.stdout.isatty(),
    ) as progress:
        task = progress.add_task("", total=len(jobs))
        rows = evaluate(spec, jobs, workers, hook, lambda row: progress.advance(task))
    summary = write_results(out, rows, categories)
    run_info = {
        "command": "gsctl " + " ".join(sys.argv[1:]),
        "policy": spec.kind,
        "checkpoint": spec.checkpoint,
        "episodes": len(jobs),
        "seed_of_first_episode": jobs[0].seed if jobs else None,
        # The protocol; episodes and seed are the command's, recorded above.
        "eval": {
            k: v for k, v in asdict(spec.config.eval).items() if k not in ("episodes", "seed")
        },
    }
    atomic_write_text(out / "run.json", json.dumps(run_info, indent=2) + "\n")
    console.print(_summary_table(f"{title} ({spec.kind})", summary))
    console.print(f"wrote {out / 'episodes.csv'} and {out / 'summary.csv'}")


def _visual_hook(record: Path | None, heatmaps: Path | None) -> tuple[Any, Any]:
    """An episode hook writing a video and/or Q-map pictures, and a finisher."""
    if record is None and heatmaps is None:
        return None, lambda: None
    from gsctl.config import ACTION_NAMES
    from gsctl.visualize import VideoRecorder, caption, q_grid, write_png

    recorder = VideoRecorder(record) if record is not None else None
    caption_lines: list[str] = []

    def add_frame() -> None:
        if recorder is not None:
            recorder.add(caption(hook.env.render_frame(), caption_lines))

    def hook(env, step, obs, decision, policy, reward, info) -> None:  # noqa: ANN001
        hook.env = env
        if recorder is not None:
            if decision is None:
                caption_lines[:] = [f"start: {info['objects']} objects"]
                env.set_frame_hook(add_frame)
            else:
                a = decision.action
                caption_lines[:] = [
                    f"step {step}: {ACTION_NAMES[a.kind]} rot {a.rotation} at ({a.row}, {a.col})",
                    f"reward {reward:.1f}  {info.get('reason', '')}",
                ]
            add_frame()
        q = getattr(policy, "last_q", None)
        if heatmaps is not None and decision is not None and q is not None:
            a = decision.action
            image = q_grid(q, obs["color"], (a.kind, a.rotation, a.row, a.col))
            write_png(heatmaps / f"decision_{step:03d}.png", image)

    def finish() -> None:
        if recorder is not None:
            if hasattr(hook, "env"):
                hook.env.set_frame_hook(None)
            recorder.close()

    return hook, finish


@app.command("eval")
def eval_command(
    checkpoint: Annotated[
        Path | None, typer.Option(help="Checkpoint file (default: checkpoints/gs-lite.pt).")
    ] = None,
    density: Annotated[
        list[Density] | None, typer.Option(help="Clutter density (repeatable).")
    ] = None,
    scenario: Annotated[
        list[Path] | None, typer.Option(help="Scenario TOML file (repeatable).")
    ] = None,
    episodes: Annotated[
        int, typer.Option(min=1, help="Episodes per density (per file for scenarios).")
    ] = 10,
    seed: Annotated[int, typer.Option(help="Evaluation seed.")] = 1000,
    out: Annotated[Path | None, typer.Option(help="Output folder for the CSV files.")] = None,
    policy: Annotated[PolicyName, typer.Option(help="Policy to evaluate.")] = PolicyName.learned,
    preset_name: Annotated[
        PresetName, typer.Option("--preset", help="Preset for heuristic/random policies.")
    ] = PresetName.lite,
    record: Annotated[Path | None, typer.Option(help="MP4 video of the first episode.")] = None,
    heatmaps: Annotated[
        Path | None, typer.Option(help="Folder for one Q-map PNG per decision (first episode).")
    ] = None,
    workers: Annotated[int, typer.Option(min=1, help="Parallel episode processes.")] = 1,
    learn: Annotated[bool, typer.Option("--learn", help="Test-time learning.")] = False,
    guard: GuardOption = True,
    slide_margin: SlideMarginOption = None,
    slide_after_failed_grasps: SlideAfterOption = None,
    grasp_clearance: ClearanceOption = None,
    avoid_failed_grasps: AvoidFailedOption = None,
    device: Annotated[str, typer.Option(help="auto, cpu or cuda.")] = "auto",
    gui: Annotated[bool, typer.Option("--gui", help="Open PyBullet's window.")] = False,
) -> None:
    """Evaluate a policy greedily on clutter densities and scenario files."""
    from gsctl.evaluation import EvaluationError, plan_jobs
    from gsctl.scenarios import complicated_scenarios, load_scenario

    with user_errors():
        densities = [d.value for d in density or []]
        files = list(scenario or [])
        if not densities and not files:
            densities = ["max"]
        for path in files:
            load_scenario(path)
        if heatmaps is not None and policy is not PolicyName.learned:
            raise EvaluationError("--heatmaps: Q maps exist only for --policy learned")
        spec = _policy_spec(
            policy,
            checkpoint,
            preset_name,
            device,
            gui,
            learn,
            guard=guard,
            slide_margin=slide_margin,
            slide_after=slide_after_failed_grasps,
            grasp_clearance=grasp_clearance,
            avoid_failed=avoid_failed_grasps,
        )
        complicated = complicated_scenarios() if "complicated" in densities else []
        for path in complicated:
            load_scenario(path)
        jobs = plan_jobs(densities, files, episodes, seed, complicated)
        categories = densities + (["scenario"] if files else [])
        folder = out or Path("results") / f"eval-{policy.value}-{_stamp()}"
        hook, finish = _visual_hook(record, heatmaps)
        _run_evaluation(
            spec, jobs, categories, folder, workers if hook is None else 1, hook, "eval"
        )
        finish()


app.command("evaluate", help="Alias of `gsctl eval`.")(eval_command)


@app.command("test-clutter")
def test_clutter(
    checkpoint: Annotated[
        Path | None, typer.Option(help="Checkpoint file (default: checkpoints/gs-lite.pt).")
    ] = None,
    episodes: Annotated[int, typer.Option(min=1, help="Episodes per density.")] = 30,
    seed: Annotated[int, typer.Option(help="Evaluation seed.")] = 1000,
    out: Annotated[Path | None, typer.Option(help="Output folder for the CSV files.")] = None,
    policy: Annotated[PolicyName, typer.Option(help="Policy to evaluate.")] = PolicyName.learned,
    preset_name: Annotated[
        PresetName, typer.Option("--preset", help="Preset for heuristic/random policies.")
    ] = PresetName.lite,
    workers: Annotated[int, typer.Option(min=1, help="Parallel episode processes.")] = 1,
    learn: Annotated[
        bool, typer.Option("--learn", help="Test-time learning within each episode (VPG).")
    ] = False,
    guard: GuardOption = True,
    slide_margin: SlideMarginOption = None,
    slide_after_failed_grasps: SlideAfterOption = None,
    grasp_clearance: ClearanceOption = None,
    avoid_failed_grasps: AvoidFailedOption = None,
    device: Annotated[str, typer.Option(help="auto, cpu or cuda.")] = "auto",
) -> None:
    """The paper's Table 1: min, medium, max clutter and the complicated scenarios."""
    from gsctl.evaluation import CATEGORIES, plan_jobs
    from gsctl.scenarios import complicated_scenarios, load_scenario

    with user_errors():
        spec = _policy_spec(
            policy,
            checkpoint,
            preset_name,
            device,
            False,
            learn,
            guard=guard,
            slide_margin=slide_margin,
            slide_after=slide_after_failed_grasps,
            grasp_clearance=grasp_clearance,
            avoid_failed=avoid_failed_grasps,
        )
        complicated = complicated_scenarios()
        for path in complicated:
            load_scenario(path)
        jobs = plan_jobs(list(CATEGORIES), [], episodes, seed, complicated)
        folder = out or Path("results") / f"test-clutter-{policy.value}-{_stamp()}"
        _run_evaluation(spec, jobs, list(CATEGORIES), folder, workers, None, "test-clutter")


# ---------------------------------------------------------------- compare / export / bench


@app.command()
def compare(
    variants: Annotated[
        list[str],
        typer.Argument(
            help="gs baseline resnet no-slide-rewards no-pretrained no-depth heuristic random"
        ),
    ],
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
        Path | None, typer.Option(help="ImageNet state dict for the pretrained side.")
    ] = None,
    jobs: Annotated[int, typer.Option(min=1, help="Variants trained in parallel.")] = 1,
    no_eval: Annotated[
        bool, typer.Option("--no-eval", help="Compare the training curves only (no evaluation).")
    ] = False,
    guard: GuardOption = True,
    slide_margin: Annotated[
        float,
        typer.Option(
            min=0.0,
            help="Learned variants slide only if a slide's Q beats the best grasp's "
            "by more than this (0: the plain argmax).",
        ),
    ] = 0.0,
    slide_after_failed_grasps: Annotated[
        int,
        typer.Option(
            min=0,
            help="Learned variants take their best slide after this many grasps in a row "
            "that lifted nothing (0: never).",
        ),
    ] = 0,
    grasp_clearance: Annotated[
        bool,
        typer.Option(
            "--grasp-clearance/--no-grasp-clearance",
            help="Learned variants never grasp where an open finger would land on something.",
        ),
    ] = False,
    avoid_failed_grasps: Annotated[
        bool,
        typer.Option(
            "--avoid-failed-grasps/--retry-failed-grasps",
            help="Learned variants do not repeat a grasp that placed nothing until a grasp "
            "places an object or a slide runs.",
        ),
    ] = False,
) -> None:
    """Train and evaluate variants side by side (G&S, baseline, ResNet, ablations)."""
    from gsctl.compare import run_compare

    with user_errors():
        folder = out or Path("results") / f"compare-{_stamp()}"
        table = run_compare(
            variants,
            preset(preset_name.value).with_overrides(
                eval={
                    "guard": guard,
                    "slide_margin": slide_margin,
                    "slide_after_failed_grasps": slide_after_failed_grasps,
                    "grasp_clearance": grasp_clearance,
                    "avoid_failed_grasps": avoid_failed_grasps,
                }
            ),
            episodes=episodes,
            eval_episodes=eval_episodes,
            seed=seed,
            out=folder,
            from_runs=list(from_runs or []),
            pretrained=str(pretrained) if pretrained else "",
            jobs=jobs,
            log=lambda text: console.print(text, highlight=False),
            evaluate_variants=not no_eval,
        )
        console.print(table)
        console.print(f"wrote {folder}")


@app.command()
def export(
    out: Annotated[Path, typer.Option(help="Output model file.")],
    export_format: Annotated[
        ExportFormat, typer.Option("--format", help="torchscript or onnx.")
    ] = ExportFormat.torchscript,
    checkpoint: Annotated[
        Path | None, typer.Option(help="Checkpoint file (default: checkpoints/gs-lite.pt).")
    ] = None,
) -> None:
    """Export the Q-network (all FCNs and rotations) with a JSON manifest."""
    from gsctl.export import export_checkpoint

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
        typer.Option(help="Measure only these parts: decision, train, sim, memory (repeatable)."),
    ] = None,
) -> None:
    """Measure decision, training-step and simulation speed, and the optimisation ratios."""
    from gsctl.bench import bench_table, run_bench

    with user_errors():
        config = preset(preset_name.value)
        if backbone is not None:
            config = config.with_overrides(model={"backbone": checked_backbone(backbone)})
        results = run_bench(
            config,
            device=device,
            repeat=repeat,
            json_path=json_path,
            log=lambda text: console.print(text, highlight=False),
            only=only,
        )
        console.print(bench_table(results))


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
) -> None:
    """Draw a training curve (success rate, grasp success vs episode) from episodes.csv."""
    from gsctl.results import read_csv
    from gsctl.training import TrainingError
    from gsctl.visualize import line_plot, training_curves, write_png

    with user_errors():
        rows: list[dict[str, Any]] = []
        for run in runs:
            path = run / "episodes.csv" if run.is_dir() else run
            if not path.is_file():
                raise TrainingError(f"{path}: no episodes.csv here")
            part = read_csv(path)
            if not part or "success_rate" not in part[0] or "episode" not in part[0]:
                raise TrainingError(f"{path}: no episode rows with a success_rate column")
            if rows and int(part[0]["episode"]) <= int(rows[-1]["episode"]):
                raise TrainingError(
                    f"{path}: starts at episode {part[0]['episode']}, not after episode "
                    f"{rows[-1]['episode']} of the run before it"
                )
            rows += part
        first, last = rows[0]["episode"], rows[-1]["episode"]
        image = line_plot(
            training_curves(rows, window),
            f"training (episodes {first}-{last}, moving average over {window})",
            "episode",
            "rate",
        )
        write_png(out, image)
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
    slide_margin: Annotated[
        float | None,
        typer.Option(
            min=0.0, help="Slide margin the shipped policy is evaluated with (default: the run's)."
        ),
    ] = None,
    slide_after_failed_grasps: Annotated[
        int | None,
        typer.Option(
            min=0,
            help="Failed grasps in a row after which the shipped policy slides "
            "(default: the run's; 0: never).",
        ),
    ] = None,
    grasp_clearance: Annotated[
        bool | None,
        typer.Option(
            "--grasp-clearance/--no-grasp-clearance",
            help="The shipped policy never grasps where an open finger would land on "
            "something (default: the run's).",
        ),
    ] = None,
    avoid_failed_grasps: Annotated[
        bool | None,
        typer.Option(
            "--avoid-failed-grasps/--retry-failed-grasps",
            help="Whether the shipped policy avoids repeating a grasp that placed nothing "
            "(default: the run's).",
            show_default=False,
        ),
    ] = None,
) -> None:
    """Write a run's weights as a deployable checkpoint with its training card."""
    from gsctl.training import ship_checkpoint

    with user_errors():
        card = ship_checkpoint(
            run,
            out,
            results,
            full,
            slide_margin,
            slide_after_failed_grasps,
            grasp_clearance,
            avoid_failed_grasps,
        )
        console.print(f"wrote {out} and {card}")


# ------------------------------------------------------------------------- scenarios


@scenario_app.command("check")
def scenario_check(
    files: Annotated[list[Path], typer.Argument(help="Scenario TOML files.")],
    preset_name: Annotated[PresetName, typer.Option("--preset", help="Preset.")] = PresetName.lite,
) -> None:
    """Validate scenario files: format, shapes, workspace bounds, and that they settle."""
    from gsctl.scenarios import check_scenario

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
    from gsctl.scenarios import render_scenario

    with user_errors():
        config = preset(preset_name.value)
        render_scenario(file, out, config.workspace, config.sim)
        console.print(f"wrote {out}")
