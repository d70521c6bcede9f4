"""`gsctl compare`: variants trained and evaluated side by side, or its plan."""

from __future__ import annotations

import signal
from pathlib import Path
from typing import Annotated

import typer

from gsctl.cli.base import (
    AddressOption,
    FeedOption,
    PresetName,
    QuietOption,
    RulesOption,
    SetOption,
    app,
    command_line,
    console,
    interrupt,
    log_line,
    stamp,
    user_errors,
    work_progress,
)
from gsctl.core.presets import preset, with_feed
from gsctl.core.settings import with_settings
from gsctl.eval.compare import plan_compare, plan_table, run_compare
from gsctl.eval.variants import VARIANTS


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
    signal.signal(signal.SIGTERM, interrupt)  # `kill PID` saves and stops as Ctrl-C does
    with user_errors():
        config = with_feed(preset(preset_name.value), feed)
        if rules is not None:
            config = config.with_overrides(eval={"rules": rules})
        config = with_settings(config, settings or [])
        folder = out or Path("results") / f"compare-{stamp()}"
        if plan:
            learned = plan_compare(
                variants,
                config,
                episodes,
                seed,
                folder,
                list(from_runs or []),
                str(pretrained) if pretrained else "",
                log_line,
                str(pretrained_resnet) if pretrained_resnet else "",
            )
            console.print(plan_table(learned, config, folder))
            return
        with work_progress(quiet) as (log, progress):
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
                command=command_line(),
            )
        console.print(table)
        console.print(f"wrote {folder}")
