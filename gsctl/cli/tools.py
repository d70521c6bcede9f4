"""The commands over trained policies and runs: `export`, `bench`, `curve`, `ship`."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from gsctl.cli.base import (
    CheckpointOption,
    ExportFormat,
    PresetName,
    QuietOption,
    RulesOption,
    SetOption,
    app,
    console,
    user_errors,
    work_progress,
)
from gsctl.core.config import BACKBONES
from gsctl.core.plots import CURVE_AXES, write_training_curve
from gsctl.core.presets import checked_backbone, preset
from gsctl.tools.bench import bench_table, run_bench
from gsctl.tools.export import export_checkpoint
from gsctl.train.checkpoints import DEFAULT_CHECKPOINT, ship_checkpoint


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
    settings: SetOption = None,
) -> None:
    """Measure decision, training-step and simulation speed, and the optimisation ratios."""
    with user_errors():
        config = preset(preset_name.value)
        if backbone is not None:
            config = config.with_overrides(model={"backbone": checked_backbone(backbone)})
        with work_progress(quiet) as (log, progress):
            results = run_bench(
                config,
                device=device,
                repeat=repeat,
                json_path=json_path,
                log=log,
                only=only,
                throughput_seconds=seconds,
                progress=progress,
                settings=settings or [],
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
