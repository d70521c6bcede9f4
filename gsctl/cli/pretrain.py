"""`gsctl pretrain`: a CPU trunk pretrained on rendered heightmaps."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import torch
import typer

from gsctl.cli.base import (
    PresetName,
    QuietOption,
    ThreadsOption,
    app,
    command_line,
    console,
    user_errors,
    work_progress,
)
from gsctl.train.pretrain import run_pretrain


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
    threads: ThreadsOption = None,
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
