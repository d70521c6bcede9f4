"""The files `gsctl compare` writes of its runs: curves.csv and curves.png (the training
curves), training.csv (the runs at equal budget) and table.csv (the evaluations), and the
tables it prints of them (docs/formats.md)."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from rich.table import Table

from gsctl.core.plots import line_plot, moving_average, write_png
from gsctl.core.results import read_csv, write_csv
from gsctl.core.schemas import CURVE_COLUMNS, SUMMARY_COLUMNS, TRAINING_COLUMNS

CURVE_WINDOW = 50
"""Episodes in the moving averages of curves.csv and curves.png."""
TABLE_EXTRA: tuple[str, ...] = ("policy", "train_episodes", "run")
"""table.csv columns after the summary columns."""


def _number(value: Any) -> float:
    return float(value) if value not in ("", None) else math.nan


def curve_rows(variant: str, episodes: Sequence[Mapping[str, Any]], window: int) -> list[dict]:
    """curves.csv rows of one run from its episodes.csv rows (moving averages and raw values)."""
    success = [_number(r["success_rate"]) for r in episodes]
    grasp = [_number(r["grasp_success"]) for r in episodes]
    success_ma, grasp_ma = moving_average(success, window), moving_average(grasp, window)
    return [
        {
            "variant": variant,
            "episode": int(r["episode"]),
            "success_rate": success_ma[i],
            "grasp_success": grasp_ma[i],
            "success_rate_raw": success[i],
            "grasp_success_raw": grasp[i],
        }
        for i, r in enumerate(episodes)
    ]


def write_curves(out: Path, runs: Mapping[str, Path]) -> list[dict]:
    """curves.csv and curves.png from the runs' episodes.csv files (variant -> run folder,
    in report order); returns the curves.csv rows."""
    rows: list[dict] = []
    series: dict[str, tuple[list[float], list[float]]] = {}
    for variant, run_dir in runs.items():
        path = run_dir / "episodes.csv"
        mine = curve_rows(variant, read_csv(path) if path.is_file() else [], CURVE_WINDOW)
        rows.extend(mine)
        series[variant] = (
            [float(r["episode"]) for r in mine],
            [r["success_rate"] for r in mine],
        )
    write_csv(out / "curves.csv", CURVE_COLUMNS, rows)
    image = line_plot(
        series,
        f"training success rate (moving average over {CURVE_WINDOW} episodes)",
        "episode",
        "success rate",
    )
    write_png(out / "curves.png", image)
    return rows


def _mean(values: Sequence[float]) -> float:
    kept = [v for v in values if not math.isnan(v)]
    return sum(kept) / len(kept) if kept else math.nan


def training_rows(curves: Sequence[Mapping[str, Any]], runs: Mapping[str, Path]) -> list[dict]:
    """training.csv rows: every run's raw training rates averaged over one shared window.

    The window is the last CURVE_WINDOW episode numbers that every run has logged, so runs
    of different lengths (or a warm-started log that begins late) are compared at equal
    training budget. With no shared episode the window columns stay empty.

    Args:
        curves: curves.csv rows (`curve_rows` output) of all runs.
        runs: variant -> run folder, in report order.
    """
    episodes = {v: {int(r["episode"]) for r in curves if r["variant"] == v} for v in runs}
    shared = sorted(set.intersection(*episodes.values())) if episodes else []
    window = set(shared[-CURVE_WINDOW:])
    rows = []
    for variant, run_dir in runs.items():
        mine = [r for r in curves if r["variant"] == variant and int(r["episode"]) in window]
        rows.append(
            {
                "variant": variant,
                "episodes": max(episodes[variant]) + 1 if episodes[variant] else 0,
                "window_first": min(window) if window else "",
                "window_last": max(window) if window else "",
                "success_rate": _mean([r["success_rate_raw"] for r in mine]),
                "grasp_success": _mean([r["grasp_success_raw"] for r in mine]),
                "run": str(run_dir),
            }
        )
    return rows


def training_table(rows: Sequence[Mapping[str, Any]]) -> Table:
    """Variant x (episodes trained, shared window, success rate / grasp success over it)."""
    first = rows[0]["window_first"] if rows else ""
    last = rows[0]["window_last"] if rows else ""
    span = f"episodes {first}-{last}" if first != "" else "no episode every run has logged"
    table = Table(title=f"training success rate / grasp success, {span}")
    for name in ("variant", "episodes", "success / grasp"):
        table.add_column(name, justify="left" if name == "variant" else "right")
    for row in rows:
        table.add_row(row["variant"], str(row["episodes"]), _cell(row))
    return table


def _cell(row: Mapping[str, Any] | None) -> str:
    if row is None:
        return "-"

    def fmt(value: Any) -> str:
        return "-" if value is None or value != value else f"{value:.3f}"

    return f"{fmt(row['success_rate'])} / {fmt(row['grasp_success'])}"


def results_table(
    summaries: Mapping[str, Sequence[Mapping[str, Any]]], categories: Sequence[str], title: str
) -> Table:
    """Variant x category: mean success rate / mean grasp success."""
    table = Table(title=title)
    table.add_column("variant")
    for category in categories:
        table.add_column(category, justify="right")
    for variant, summary in summaries.items():
        by_category = {row["category"]: row for row in summary}
        table.add_row(variant, *(_cell(by_category.get(c)) for c in categories))
    return table


def write_training(out: Path, rows: Sequence[Mapping[str, Any]]) -> None:
    """training.csv: the `training_rows`."""
    write_csv(out / "training.csv", TRAINING_COLUMNS, rows)


def write_table(out: Path, rows: Sequence[Mapping[str, Any]]) -> None:
    """table.csv: one row per variant and category, the variant, its summary columns, then
    TABLE_EXTRA."""
    write_csv(out / "table.csv", ("variant", *SUMMARY_COLUMNS, *TABLE_EXTRA), rows)
