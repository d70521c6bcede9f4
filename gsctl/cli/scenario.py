"""`gsctl scenario check` / `show` / `import-vpg`: scenario files and the scenes they hold."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from gsctl.cli.base import PresetName, console, scenario_app, user_errors
from gsctl.core.presets import preset
from gsctl.scenes.scenario_files import ScenarioError
from gsctl.scenes.vpg import import_cases
from gsctl.sim.scenario_check import check_scenario, render_category, render_scenario
from gsctl.sim.shapes import write_decomposition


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
