"""The commands over trained policies, runs and scenes: `export`, `bench`, `curve`, `ship`,
`pretrain` and `scenario check` / `show` / `import-vpg`."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import torch
import typer

from gsctl.cli.base import (
    CheckpointOption,
    ExportFormat,
    PresetName,
    QuietOption,
    RulesOption,
    SetOption,
    app,
    command_line,
    console,
    scenario_app,
    user_errors,
    work_progress,
)
from gsctl.core.config import BACKBONES
from gsctl.core.plots import CURVE_AXES, write_training_curve
from gsctl.core.presets import checked_backbone, preset
from gsctl.scenes.scenario_files import ScenarioError
from gsctl.scenes.vpg import import_cases
from gsctl.sim.scenario_check import check_scenario, render_category, render_scenario
from gsctl.sim.shapes import write_decomposition
from gsctl.tools.bench import bench_table, run_bench
from gsctl.tools.export import export_checkpoint
from gsctl.train.checkpoints import DEFAULT_CHECKPOINT, ship_checkpoint
from gsctl.train.pretrain import run_pretrain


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
        with work_progress(quiet) as (log, progress):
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
                command=command_line(),
                log=log,
                progress=progress,
            )
        console.print(f"wrote {out} and {card}")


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
    out: Annotated[Path, typer.Option(help="PNG file to write.")],
    file: Annotated[Path | None, typer.Argument(help="Scenario TOML file.")] = None,
    density: Annotated[
        str | None,
        typer.Option(
            help="Instead of a file, the scene an episode of this category starts from: "
            "min, medium, max, random-min, daily-max, ... (docs/novel.md), packed, vpg-random."
        ),
    ] = None,
    seed: Annotated[int, typer.Option(help="Scene seed of --density.")] = 0,
    preset_name: Annotated[PresetName, typer.Option("--preset", help="Preset.")] = PresetName.lite,
) -> None:
    """Picture of the settled scene: camera view, colour and height heightmaps."""
    with user_errors():
        if (file is None) == (density is None):
            raise ScenarioError("gsctl scenario show: give either a scenario FILE or --density")
        config = preset(preset_name.value)
        if file is not None:
            render_scenario(file, out, config.workspace, config.sim)
            console.print(f"wrote {out}")
        else:
            objects = render_category(config, str(density), seed, out)
            console.print(f"wrote {out} ({density}, seed {seed}: {objects} objects)")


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
