"""`gsctl test-novel`: the paper's Table 1 densities on objects no policy was trained on."""

from __future__ import annotations

from typing import Annotated

import typer

from gsctl.cli.base import app, user_errors
from gsctl.cli.evaluate import EvaluationOptions, evaluate_with_progress, evaluation_command
from gsctl.core.config import NOVEL_SETS
from gsctl.eval.evaluation import plan_novel


@app.command("test-novel")
@evaluation_command
def test_novel(
    options: EvaluationOptions,
    object_set: Annotated[
        list[str] | None,
        typer.Option(
            "--object-set",
            help="Object set, repeatable: random (pybullet_data's procedural test objects), "
            "daily (its household objects), mixed or blocks (default: random and daily).",
        ),
    ] = None,
    episodes: Annotated[
        int, typer.Option(min=1, help="Episodes per density of each object set.")
    ] = 20,
) -> None:
    """Table 1's min, medium and max clutter made of novel objects (docs/novel.md)."""
    with user_errors():
        jobs, categories = plan_novel(list(object_set or NOVEL_SETS), episodes, options.seed)
        folder = options.folder("test-novel")
        evaluate_with_progress(options.spec(), jobs, categories, folder, options, "test-novel")
