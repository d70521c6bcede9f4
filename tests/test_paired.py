"""`gsctl paired`: two evaluations of the same scenes compared episode by episode."""

import csv
import json
import math

import pytest
from typer.testing import CliRunner

from gsctl.cli import app
from gsctl.core.results import write_csv
from gsctl.core.schemas import EVAL_EPISODE_COLUMNS as EPISODE_COLUMNS
from gsctl.eval.paired import PAIRED_COLUMNS, PairingError, paired_rows

runner = CliRunner()


def _evaluation(folder, policy, episodes, feed="belt"):
    """An evaluation folder: `episodes` is a list of (category, seed, success, grasp, completed)."""
    rows = []
    index: dict[str, int] = {}
    for category, seed, success, grasp, completed in episodes:
        rows.append(
            {
                "category": category,
                "scenario": "",
                "episode": index.setdefault(category, 0),
                "seed": seed,
                "objects": 10,
                "placed": 5,
                "actions": 10,
                "grasps": 0 if grasp is None else 8,
                "grasp_successes": 0,
                "slides": 2,
                "slide_changes": 1,
                "completed": completed,
                "success_rate": success,
                "grasp_success": grasp,
                "wall_s": 1.0,
                "policy": policy,
                "end": "cleared",
                "rules": "paper",
            }
        )
        index[category] += 1
    write_csv(folder / "episodes.csv", EPISODE_COLUMNS, rows)
    run = {"command": "gsctl test-clutter", "policy": policy, "rules": "paper", "feed": feed}
    (folder / "run.json").write_text(json.dumps(run))
    return folder


@pytest.fixture
def two_evaluations(tmp_path):
    learned = _evaluation(
        tmp_path / "learned",
        "learned",
        [("min", 11, 0.8, 0.9, 1), ("min", 12, 0.6, None, 0), ("min", 13, 0.5, 0.5, 0),
         ("max", 21, 0.4, 0.5, 0)],
    )  # fmt: skip
    heuristic = _evaluation(
        tmp_path / "heuristic",
        "heuristic",
        [("min", 11, 0.6, 0.7, 1), ("min", 12, 0.6, 0.8, 1), ("min", 13, 0.7, 0.6, 0),
         ("max", 21, 0.1, 0.2, 0)],
    )  # fmt: skip
    return learned, heuristic


def _row(rows, category, metric):
    (row,) = [r for r in rows if r["category"] == category and r["metric"] == metric]
    return row


def test_the_difference_is_taken_episode_by_episode(two_evaluations):
    rows = paired_rows(*two_evaluations)
    success = _row(rows, "min", "success_rate")
    diffs = [0.2, 0.0, -0.2]
    assert success["pairs"] == 3
    assert success["difference"] == pytest.approx(0.0)
    se = math.sqrt(sum(d * d for d in diffs) / 2) / math.sqrt(3)
    assert success["difference_se"] == pytest.approx(se)
    assert success["difference_ci95"] == pytest.approx(1.96 * se)
    assert (success["a_ahead"], success["b_ahead"], success["ties"]) == (1, 1, 1)
    assert success["a"] == "learned (paper)" and success["b"] == "heuristic (paper)"


def test_grasp_success_pairs_only_episodes_in_which_both_grasped(two_evaluations):
    grasp = _row(paired_rows(*two_evaluations), "min", "grasp_success")
    assert grasp["pairs"] == 2
    assert grasp["a_mean"] == pytest.approx(0.7) and grasp["b_mean"] == pytest.approx(0.65)
    completion = _row(paired_rows(*two_evaluations), "min", "completion")
    assert completion["difference"] == pytest.approx(-1 / 3)


def test_categories_come_in_table_order_and_one_pair_has_no_error_bar(two_evaluations):
    rows = paired_rows(*two_evaluations)
    assert [r["category"] for r in rows] == ["min"] * 3 + ["max"] * 3
    single = _row(rows, "max", "success_rate")
    assert single["pairs"] == 1 and single["difference"] == pytest.approx(0.3)
    assert math.isnan(single["difference_se"])


def test_other_seeds_or_feeds_are_refused(tmp_path, two_evaluations):
    learned, _ = two_evaluations
    other = _evaluation(tmp_path / "other", "heuristic", [("min", 99, 0.5, 0.5, 0)])
    with pytest.raises(PairingError, match="same --seed"):
        paired_rows(learned, other)
    dropped = _evaluation(tmp_path / "dropped", "heuristic", [("min", 11, 0.5, 0.5, 0)], "drop")
    with pytest.raises(PairingError, match="feed drop"):
        paired_rows(learned, dropped)
    vpg = _evaluation(tmp_path / "vpg", "heuristic", [("vpg-hard", 11, 0.5, 0.5, 0)])
    with pytest.raises(PairingError, match="no episode in common"):
        paired_rows(learned, vpg)


def test_the_command_writes_the_csv_and_refuses_a_folder_in_one_line(tmp_path, two_evaluations):
    out = tmp_path / "paired.csv"
    result = runner.invoke(app, ["paired", *map(str, two_evaluations), "--out", str(out)])
    assert result.exit_code == 0, result.output
    with open(out, newline="") as handle:
        table = list(csv.DictReader(handle))
    assert list(table[0]) == list(PAIRED_COLUMNS)
    assert len(table) == 6
    missing = runner.invoke(
        app, ["paired", str(tmp_path), str(two_evaluations[1]), "--out", str(tmp_path / "x.csv")]
    )
    assert missing.exit_code == 1
    assert missing.output.strip().startswith("error:") and "no episodes.csv" in missing.output
    assert not (tmp_path / "x.csv").exists()
