"""Paired comparison of two evaluations played on the same scenes.

Two evaluations with the same `--seed` play the same scene in episode i of a
category (the seed depends on the evaluation seed, the category and i only), so
their difference is measured per episode: the spread of scenes, large between
max-clutter episodes, cancels, and the standard error of the mean difference
is far smaller than the two cells' intervals suggest.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from gsctl.core.config import EVAL_DENSITIES, Z95
from gsctl.core.errors import GsctlError
from gsctl.core.results import read_csv, read_run_json, write_csv
from gsctl.core.schemas import PAIRED_COLUMNS

PAIRED_METRICS: dict[str, str] = {
    "success_rate": "success_rate",
    "grasp_success": "grasp_success",
    "completion": "completed",
}
"""Metrics compared (as summary.csv names them) and the episodes.csv column of each; grasp
success over the pairs in which both evaluations grasped."""


_KEY_COLUMNS = ("category", "scenario", "episode", "seed")


class PairingError(GsctlError):
    """Two evaluation folders that cannot be compared episode by episode."""


def _episode_rows(folder: Path) -> list[dict[str, str]]:
    path = Path(folder) / "episodes.csv"
    if not path.is_file():
        raise PairingError(f"{folder}: no episodes.csv (expected an evaluation folder)")
    rows = read_csv(path)
    if not rows:
        raise PairingError(f"{path}: no episode rows")
    missing = [c for c in (*_KEY_COLUMNS, *PAIRED_METRICS.values()) if c not in rows[0]]
    if missing:
        raise PairingError(
            f"{path}: column '{missing[0]}' missing (expected an evaluation's episodes.csv)"
        )
    return rows


def _run_info(folder: Path) -> dict[str, Any]:
    """The folder's run.json, or nothing for a folder without one (episodes.csv alone)."""
    try:
        return read_run_json(folder)
    except GsctlError:
        return {}


def _label(folder: Path, run: dict[str, Any]) -> str:
    """What made the folder, in a few words: policy and rules from its run.json."""
    if not run:
        return Path(folder).name
    return f"{run.get('policy', '?')} ({run.get('rules', '?')})"


def _value(row: dict[str, str], metric: str) -> float:
    text = row[metric]
    return math.nan if text == "" else float(text)


def _order(categories: set[str]) -> list[str]:
    """Table 1's categories in its order (EVAL_DENSITIES begins with them), then the rest."""
    known = [c for c in EVAL_DENSITIES if c in categories]
    return known + sorted(categories - set(known))


def paired_rows(a: Path, b: Path) -> list[dict[str, Any]]:
    """Per category and metric: both means over the paired episodes and their difference.

    Args:
        a: evaluation folder (episodes.csv, optionally run.json), the first of the pair.
        b: the second, measured with the same evaluation seed.

    Returns:
        Rows of PAIRED_COLUMNS; `difference` is a - b averaged over the pairs, with its
        standard error (sample standard deviation of the differences / sqrt(pairs)) and 95%
        half-width; `a_ahead` / `b_ahead` / `ties` count the pairs.

    Raises:
        PairingError: a folder without episode rows, an episode whose seed differs
            between the two (another `--seed`, so other scenes), two feeds, or no episode
            in common.
    """
    rows_a, rows_b = _episode_rows(a), _episode_rows(b)
    run_a, run_b = _run_info(a), _run_info(b)
    feeds = run_a.get("feed"), run_b.get("feed")
    if None not in feeds and feeds[0] != feeds[1]:
        raise PairingError(
            f"{Path(b) / 'run.json'}: feed {feeds[1]}, {Path(a) / 'run.json'} has feed "
            f"{feeds[0]}; the same seeds give other scenes under another feed"
        )
    by_key = {(r["category"], r["scenario"], r["episode"]): r for r in rows_b}
    pairs: dict[str, list[tuple[dict[str, str], dict[str, str]]]] = {}
    for row in rows_a:
        key = (row["category"], row["scenario"], row["episode"])
        other = by_key.get(key)
        if other is None:
            continue
        if other["seed"] != row["seed"]:
            raise PairingError(
                f"{Path(b) / 'episodes.csv'}: episode {row['episode']} of {row['category']} has "
                f"seed {other['seed']}, {Path(a) / 'episodes.csv'} has {row['seed']}; a paired "
                "comparison needs both evaluated with the same --seed"
            )
        pairs.setdefault(row["category"], []).append((row, other))
    if not pairs:
        raise PairingError(f"{a} and {b}: no episode in common (category, scenario and index)")
    label_a, label_b = _label(a, run_a), _label(b, run_b)
    out = []
    for category in _order(set(pairs)):
        for metric, column in PAIRED_METRICS.items():
            values = [(_value(x, column), _value(y, column)) for x, y in pairs[category]]
            values = [(x, y) for x, y in values if not (math.isnan(x) or math.isnan(y))]
            out.append(_compare(category, metric, values, label_a, label_b))
    return out


def _compare(
    category: str, metric: str, values: Sequence[tuple[float, float]], label_a: str, label_b: str
) -> dict[str, Any]:
    xs = np.array([x for x, _ in values], dtype=float)
    ys = np.array([y for _, y in values], dtype=float)
    diff = xs - ys
    n = len(values)
    se = float(np.std(diff, ddof=1) / math.sqrt(n)) if n >= 2 else math.nan
    return {
        "category": category,
        "metric": metric,
        "pairs": n,
        "a_mean": float(xs.mean()) if n else math.nan,
        "b_mean": float(ys.mean()) if n else math.nan,
        "difference": float(diff.mean()) if n else math.nan,
        "difference_se": se,
        "difference_ci95": Z95 * se,
        "a_ahead": int((diff > 0).sum()),
        "b_ahead": int((diff < 0).sum()),
        "ties": int((diff == 0).sum()),
        "a": label_a,
        "b": label_b,
    }


def write_paired(a: Path, b: Path, out: Path) -> list[dict[str, Any]]:
    """`paired_rows(a, b)`, written to `out` as paired.csv (atomically); returns the rows."""
    rows = paired_rows(a, b)
    write_csv(out, PAIRED_COLUMNS, rows)
    return rows
