"""The command line through typer's CliRunner: commands exist, bad input is one line + exit 1."""

import json

import pytest
from conftest import assert_one_line_error
from rich.console import Console
from typer.testing import CliRunner

import gsctl.cli.evaluate as cli_evaluate
from gsctl.cli import app
from gsctl.cli.evaluate import SUMMARY_HEADERS
from gsctl.eval.evaluation import ProgressLines

runner = CliRunner()

COMMANDS = (
    "train", "eval", "evaluate", "test-clutter", "compare", "export", "bench", "curve",
    "ship", "rules", "scenario", "paired",
)  # fmt: skip


def test_help_lists_every_command():
    result = runner.invoke(app, ["--help"])
    assert result.exit_code == 0
    for name in COMMANDS:
        assert name in result.output


def test_unknown_backbone_is_one_clear_line(tmp_path):
    result = runner.invoke(
        app, ["train", "--preset", "smoke", "--backbone", "vgg", "--run-dir", str(tmp_path / "r")]
    )
    assert_one_line_error(result, "--backbone", "vgg")
    assert not (tmp_path / "r").exists()


@pytest.mark.parametrize(
    "args, needles",
    [
        (["train", "--preset", "smoke", "--set", "train.gama=0.3"], ["train.gama", "no field"]),
        (["train", "--preset", "smoke", "--set", "train.gamma=2"], ["train.gamma", "0 to 1"]),
        (
            ["eval", "--policy", "random", "--preset", "smoke", "--set", "sim.feed=air"],
            ["sim.feed", "drop, belt"],
        ),  # fmt: skip
        (["test-clutter", "--policy", "heuristic", "--set", "eval.rules=guard=x"], ["guard"]),
        (["compare", "gs@train.gamma=-1", "--preset", "smoke"], ["train.gamma", "0 to 1"]),
        (["compare", "gs", "--preset", "smoke", "--set", "model.widht=3"], ["model.widht"]),
    ],
)
def test_a_bad_setting_is_one_line_and_writes_nothing(tmp_path, args, needles):
    out = tmp_path / "out"
    option = "--run-dir" if args[0] == "train" else "--out"
    result = runner.invoke(app, [*args, option, str(out)])
    assert_one_line_error(result, *needles)
    assert not out.exists()


def test_a_learned_policys_network_cannot_be_set(tmp_path, write_checkpoint):
    from gsctl.core.presets import smoke

    checkpoint = write_checkpoint(tmp_path / "c.pt", smoke())
    out = tmp_path / "out"
    result = runner.invoke(
        app,
        ["eval", "--checkpoint", str(checkpoint), "--set", "model.width=8", "--out", str(out)],
    )
    assert_one_line_error(result, "model.width", "checkpoint")
    assert not out.exists()


def test_missing_pretrained_file_is_one_clear_line(tmp_path):
    missing = tmp_path / "nothing.pth"
    result = runner.invoke(
        app,
        ["train", "--preset", "smoke", "--pretrained", str(missing), "--run-dir", str(tmp_path)],
    )
    assert_one_line_error(result, "--pretrained", "nothing.pth")


def test_resume_of_empty_or_foreign_folder_is_refused(tmp_path):
    result = runner.invoke(
        app, ["train", "--preset", "smoke", "--resume", "--run-dir", str(tmp_path)]
    )
    assert_one_line_error(result, str(tmp_path), "nothing to resume")
    (tmp_path / "config.json").write_text('{"flavour": "vanilla"}')
    (tmp_path / "checkpoints").mkdir()
    (tmp_path / "checkpoints" / "latest.pt").write_bytes(b"x")
    result = runner.invoke(
        app, ["train", "--preset", "smoke", "--resume", "--run-dir", str(tmp_path)]
    )
    assert_one_line_error(result, "config.json")


def test_eval_with_missing_checkpoint_writes_nothing(tmp_path):
    out = tmp_path / "out"
    result = runner.invoke(
        app, ["eval", "--checkpoint", str(tmp_path / "none.pt"), "--out", str(out)]
    )
    assert_one_line_error(result, "none.pt")
    assert not out.exists()


def test_eval_with_foreign_checkpoint_is_refused(tmp_path):
    bad = tmp_path / "model.pt"
    bad.write_bytes(b"\x00\x01 not torch")
    result = runner.invoke(app, ["eval", "--checkpoint", str(bad), "--out", str(tmp_path / "o")])
    assert_one_line_error(result, "model.pt", "checkpoint")


def test_unknown_density_is_refused():
    result = runner.invoke(app, ["eval", "--policy", "random", "--density", "huge"])
    assert result.exit_code != 0
    assert "Traceback" not in result.output


def test_bad_scenario_file_is_refused_by_name(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "x"\n[[objects]]\nshape = "sphere"\nposition = [0, 0]\n')
    out = tmp_path / "o"
    result = runner.invoke(
        app, ["eval", "--policy", "random", "--scenario", str(bad), "--out", str(out)]
    )
    assert_one_line_error(result, "bad.toml", "sphere")
    assert not out.exists()
    result = runner.invoke(app, ["scenario", "check", str(bad)])
    assert_one_line_error(result, "bad.toml")


@pytest.mark.slow
def test_train_lr_sets_the_learning_rate_and_refuses_zero(tmp_path):
    run = tmp_path / "run"
    args = ["train", "--preset", "smoke", "--episodes", "1", "--run-dir", str(run), "--quiet"]
    result = runner.invoke(app, [*args, "--lr", "0"])
    assert result.exit_code == 1 and "--lr" in result.output and not run.exists()
    result = runner.invoke(app, [*args, "--lr", "0.02"])
    assert result.exit_code == 0, result.output
    assert json.loads((run / "config.json").read_text())["train"]["lr"] == 0.02


def test_compare_no_eval_without_a_learned_variant_is_refused(tmp_path):
    out = tmp_path / "cmp"
    result = runner.invoke(
        app, ["compare", "heuristic", "--preset", "smoke", "--no-eval", "--out", str(out)]
    )
    assert_one_line_error(result, "--no-eval", "learned variant")
    assert not out.exists()


def _episodes(path, first, count):
    from gsctl.core.results import write_csv

    rows = [
        {"episode": e, "success_rate": 0.1 * (e % 5), "grasp_success": 0.5, "iterations": 20 * e}
        for e in range(first, first + count)
    ]
    write_csv(path, ("episode", "success_rate", "grasp_success", "iterations"), rows)
    return path


def _line_colours(image) -> int:  # noqa: ANN001
    """Distinct saturated colours with at least 100 pixels each: the drawn curves (axes,
    grid and text are grey)."""
    import numpy as np

    pixels = image.reshape(-1, 3).astype(int)
    saturated = pixels[(pixels.max(axis=1) - pixels.min(axis=1)) > 80]
    colours, counts = np.unique(saturated // 32, axis=0, return_counts=True)
    return int((counts >= 100).sum())


def test_curve_joins_a_warm_started_run_after_its_source(tmp_path):
    import cv2

    first = _episodes(tmp_path / "a.csv", 0, 30)
    second = _episodes(tmp_path / "b.csv", 30, 20)
    out = tmp_path / "curve.png"
    result = runner.invoke(app, ["curve", str(first), str(second), "--out", str(out)])
    assert result.exit_code == 0, result.output
    image = cv2.imread(str(out))
    assert image is not None and image.shape[0] > 100 and image.shape[1] > 100
    assert _line_colours(image) >= 1  # a curve is drawn, not just the axes
    result = runner.invoke(app, ["curve", str(second), str(first), "--out", str(out)])
    assert_one_line_error(result, "a.csv", "episode 0")


def test_curve_overlays_runs_that_cover_the_same_episodes(tmp_path):
    import cv2

    runs = []
    for name in ("sequential", "actors"):
        (tmp_path / name).mkdir()
        runs.append(_episodes(tmp_path / name / "episodes.csv", 0, 30).parent)
    out = tmp_path / "both.png"
    args = ["curve", *map(str, runs), "--out", str(out), "--overlay", "--x", "iteration"]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    image = cv2.imread(str(out))
    assert image is not None and image.shape[1] > 900  # widened for the runs' names
    assert _line_colours(image) >= 2  # one curve per run, each its own colour
    joined = runner.invoke(app, ["curve", *map(str, runs), "--out", str(out)])
    assert_one_line_error(joined, "episode 0")  # joined, the same episodes twice are refused
    bad = runner.invoke(app, ["curve", str(runs[0]), "--out", str(out), "--x", "hours"])
    assert_one_line_error(bad, "--x", "episode", "iteration")


def test_an_actors_run_is_drawn_against_the_updates_made_by_each_logged_episode():
    from gsctl.core.plots import training_curves

    # Episode 1 was played beside episode 0 and ended first, at a lower update count.
    rows = [{"episode": e, "success_rate": 0.5, "grasp_success": 0.5, "iterations": n}
            for e, n in enumerate((30, 25, 60, 55, 80))]  # fmt: skip
    xs, _ = training_curves(rows, window=2, x="iteration")["success rate"]
    assert xs == [30.0, 30.0, 60.0, 60.0, 80.0]
    xs, _ = training_curves(rows, window=2, x="episode")["success rate"]
    assert xs == [0.0, 1.0, 2.0, 3.0, 4.0]


def test_bench_refuses_an_unknown_backbone(tmp_path):
    out = tmp_path / "bench.json"
    result = runner.invoke(app, ["bench", "--backbone", "vgg", "--json", str(out)])
    assert_one_line_error(result, "--backbone", "vgg")
    assert not out.exists()


def test_bench_refuses_an_unknown_part_in_one_line():
    assert_one_line_error(
        runner.invoke(app, ["bench", "--only", "foo"]), "--only", "'foo'", "decision"
    )


@pytest.mark.parametrize("command", ["eval", "test-clutter", "compare gs", "ship run --out x.pt"])
def test_every_evaluation_command_refuses_bad_rules_in_one_line(command, tmp_path):
    result = runner.invoke(app, [*command.split(), "--rules", "guard,bogus"])
    assert_one_line_error(result, "--rules", "unknown rule 'bogus'", "slide-margin")


def test_rules_lists_every_rule_and_the_named_sets():
    from gsctl.agents.rules import REGISTRY

    result = runner.invoke(app, ["rules"])
    assert result.exit_code == 0
    for name in [rule.name for rule in REGISTRY] + ["paper", "gsctl"]:
        assert name in result.output


@pytest.mark.parametrize("command", ["train --preset smoke", "eval", "test-clutter", "compare gs"])
def test_an_unknown_feed_is_one_line(command, tmp_path):
    result = runner.invoke(app, [*command.split(), "--feed", "conveyor"])
    assert_one_line_error(result, "--feed", "'conveyor'", "drop, belt")


@pytest.mark.slow
def test_the_belt_feed_reaches_training_and_evaluation(tmp_path):
    run = tmp_path / "run"
    args = [
        "train",
        "--preset",
        "smoke",
        "--episodes",
        "1",
        "--feed",
        "belt",
        "--run-dir",
        str(run),
    ]
    assert runner.invoke(app, args).exit_code == 0
    assert json.loads((run / "config.json").read_text())["sim"]["feed"] == "belt"
    out = tmp_path / "eval"
    args = ["eval", "--policy", "heuristic", "--preset", "smoke", "--density", "min",
            "--episodes", "1", "--feed", "belt", "--out", str(out)]  # fmt: skip
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    assert json.loads((out / "run.json").read_text())["feed"] == "belt"


def test_the_paper_preset_feeds_on_the_belt_and_lite_drops():
    from gsctl.core.presets import preset

    assert preset("paper").sim.feed == "belt" and preset("lite").sim.feed == "drop"


def _summary(categories):
    metrics = ("success_rate", "grasp_success", "completion", "action_efficiency")
    return [
        {"category": c, "episodes": 20, "actions_mean": 12.3, "wall_s_mean": 121.4,
         **{m: 0.807 for m in metrics}, **{f"{m}_ci95": 0.051 for m in metrics}}
        for c in categories
    ]  # fmt: skip


@pytest.mark.parametrize("width", [80, 140])
def test_the_summary_table_fits_its_width_with_whole_headers(width, monkeypatch):
    console = Console(width=width, record=True)
    monkeypatch.setattr(cli_evaluate, "console", console)
    title = "test-clutter (learned, rules guard=0.02,grasp-clearance,slide-margin=0.1)"
    console.print(cli_evaluate._summary_table(title, _summary(["min", "complicated"]), width))
    text = console.export_text()
    assert "…" not in text
    assert max(len(line.rstrip()) for line in text.splitlines()) <= width
    for word in " ".join(SUMMARY_HEADERS).split():
        assert word in text
    assert "complicated" in text
    # The confidence intervals where there is room; summary.csv has them always.
    assert ("± 0.051" in text) == (width >= 100)


def test_progress_lines_say_what_finished_and_what_is_left():
    lines = []
    report = ProgressLines("test-clutter", 4, lines.append)
    row = {"category": "max", "scenario": "", "episode": 2, "placed": 9, "objects": 20,
           "actions": 25, "wall_s": 31.2}  # fmt: skip
    report(row)
    report({**row, "category": "complicated", "scenario": "03-pillar-boxed", "episode": 0})
    assert lines[0].startswith("test-clutter 1/4: max episode 2: placed 9/20 in 25 actions, 31 s;")
    assert lines[1].startswith("test-clutter 2/4: complicated 03-pillar-boxed: placed 9/20")
    assert all("elapsed, about" in line and line.endswith("left") for line in lines)


def test_test_clutters_table_puts_the_papers_figures_beside_each_category(monkeypatch):
    from gsctl.core.config import PAPER_TABLE1

    console = Console(width=140, record=True)
    monkeypatch.setattr(cli_evaluate, "console", console)
    rows = _summary(["min", "max", "complicated"])
    console.print(cli_evaluate._summary_table("test-clutter", rows, 140, PAPER_TABLE1))
    text = console.export_text()
    assert "paper" in text
    for line, cell in (
        ("min", "0.84 / 0.96"),
        ("max", "0.74 / 0.82"),
        ("complicated", "0.65 / 0.73"),
    ):
        (row,) = [r for r in text.splitlines() if r.strip().startswith(line)]
        assert row.rstrip().endswith(cell)


def test_every_train_option_is_a_configuration_field_or_about_the_run():
    import inspect
    import typing
    from dataclasses import fields

    from gsctl.cli.train import FLAGS, train
    from gsctl.core.config import Config
    from gsctl.core.settings import field_doc

    about_the_run = {"preset_name", "run_dir", "resume", "quiet", "threads", "address", "settings"}
    parameters = set(inspect.signature(train).parameters)
    assert parameters == set(FLAGS) | about_the_run
    signature = inspect.signature(train, eval_str=True)
    for parameter, (keys, _) in FLAGS.items():
        for key in keys:
            section, name = key.split(".")
            assert name in {f.name for f in fields(getattr(Config(), section))}, key
        (option,) = typing.get_args(signature.parameters[parameter].annotation)[1:]
        assert field_doc(keys[0]) in option.help and f"({keys[0]})" in option.help


@pytest.mark.parametrize(
    "args, needles",
    [
        (["--lr", "-1"], ["--lr:", "above 0"]),
        (["--objects", "10", "--objects-max", "5"], ["--objects-max:", "--objects (10)"]),
        (["--feed", "air"], ["--feed:", "drop, belt"]),
        (["--episodes", "0"], ["--episodes:", "at least 1"]),
    ],
)
def test_a_train_option_is_checked_as_its_field_and_named_as_typed(tmp_path, args, needles):
    result = runner.invoke(
        app, ["train", "--preset", "smoke", *args, "--run-dir", str(tmp_path / "r")]
    )
    assert_one_line_error(result, *needles)
    assert not (tmp_path / "r").exists()
