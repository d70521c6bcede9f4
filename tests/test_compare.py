"""`gsctl compare`: variant -> configuration, --from matching, and a tiny end-to-end compare."""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import cv2
import pytest

from gsctl.agents.rules import parse_rules
from gsctl.core.presets import lite, paper, smoke
from gsctl.core.results import read_csv, write_csv
from gsctl.core.schemas import SUMMARY_COLUMNS
from gsctl.eval.compare import Learned, _check_existing, match_runs, run_compare, train_variants
from gsctl.eval.compare_files import (
    CURVE_COLUMNS,
    TABLE_EXTRA,
    TRAINING_COLUMNS,
    curve_rows,
    training_rows,
)
from gsctl.eval.variants import CompareError, variant_config

LEARNED = ("gs", "baseline", "resnet", "no-slide-rewards", "no-pretrained", "no-depth")

pytestmark = pytest.mark.usefixtures("one_thread")


def test_variant_configs() -> None:
    base = smoke()
    configs = {v: variant_config(v, base, episodes=5, seed=3, pretrained="") for v in LEARNED}
    for config in configs.values():
        assert config.preset == "smoke"
        assert config.train.seed == 3
        assert config.train.episodes == 5 and config.train.epsilon_decay_episodes == 5
        assert config.train.objects == base.train.objects
        assert config.train.pretrained == ""
    gs = configs["gs"]
    assert (gs.train.method, gs.model.backbone) == ("gs", base.model.backbone)
    assert gs.train.slide_rewards and gs.model.depth
    assert configs["baseline"].train.method == "baseline"
    assert configs["resnet"].model.backbone == "res_lite"
    assert variant_config("resnet", paper(), None, 0).model.backbone == "resnet101"
    assert configs["no-slide-rewards"].train.slide_rewards is False
    assert configs["no-depth"].model.depth is False
    # Everything else stays the preset's.
    for variant, config in configs.items():
        changed = {
            f"{section}.{key}"
            for section, values in config.to_dict().items()
            if isinstance(values, dict)
            for key, value in values.items()
            if base.to_dict()[section][key] != value
        }
        expected = {"train.seed", "train.episodes", "train.epsilon_decay_episodes"}
        extra = {
            "gs": set(),
            "no-pretrained": set(),
            "baseline": {"train.method"},
            "resnet": {"model.backbone"},
            "no-slide-rewards": {"train.slide_rewards"},
            "no-depth": {"model.depth"},
        }[variant]
        assert changed == expected | extra, variant
    assert variant_config("heuristic", base, None, 0).train.episodes == base.train.episodes


def test_lite_variants_keep_the_papers_trunk_families() -> None:
    """lite trains res_lite by default; compare's gs is still DenseNet-style, as in the paper."""
    assert lite().model.backbone == "res_lite"
    trunks = {v: variant_config(v, lite(), None, 0).model.backbone for v in LEARNED}
    assert trunks.pop("resnet") == "res_lite"
    assert set(trunks.values()) == {"dense_lite"}
    assert variant_config("gs", paper(), None, 0).model.backbone == "densenet121"


def test_pretrained_goes_to_the_preset_trunk_variants() -> None:
    got = {v: variant_config(v, smoke(), 2, 0, "w.pt").train.pretrained for v in LEARNED}
    assert got == {
        "gs": "w.pt",
        "baseline": "w.pt",
        "no-slide-rewards": "w.pt",
        "resnet": "",
        "no-depth": "",
        "no-pretrained": "",
    }


def test_bad_variant_lists_are_refused(tmp_path: Path) -> None:
    def compare(variants: list[str], pretrained: str = "") -> None:
        run_compare(variants, smoke(), 1, 1, 0, tmp_path / "out", [], pretrained, 1, print)

    with pytest.raises(CompareError, match="--pretrained PATH"):
        compare(["gs", "no-pretrained"])
    with pytest.raises(CompareError, match="unknown variant 'dqn'"):
        compare(["dqn"])
    with pytest.raises(CompareError, match="given twice"):
        compare(["gs", "gs"])
    with pytest.raises(CompareError, match="file not found"):
        compare(["gs", "no-pretrained"], pretrained=str(tmp_path / "missing.pt"))
    assert not (tmp_path / "out").exists()


def test_a_variant_takes_settings_after_its_name(tmp_path: Path) -> None:
    base = smoke()
    plain = variant_config("resnet", base, 4, 0)
    tuned = variant_config("resnet@train.gamma=0.3@sim.change_area_m2=0.0012", base, 4, 0)
    assert tuned.train.gamma == 0.3 and tuned.sim.change_area_m2 == 0.0012
    assert tuned.model == plain.model and tuned.train.seed == plain.train.seed
    assert variant_config("resnet@train.seed=1", base, 4, 0).train.seed == 1  # after the seed
    assert variant_config("heuristic@sim.no_change_limit=3", base, 4, 0).sim.no_change_limit == 3

    def compare(variants: list[str]) -> None:
        run_compare(variants, base, 1, 1, 0, tmp_path / "out", [], "", 1, print)

    with pytest.raises(CompareError, match=r"variant 'gs@train.gama=1': train.gama: train has no"):
        compare(["gs@train.gama=1"])
    with pytest.raises(CompareError, match="expected a number"):
        compare(["gs@train.gamma=x"])
    with pytest.raises(CompareError, match="unknown variant 'dqn'"):
        compare(["dqn@train.gamma=0.3"])
    assert not (tmp_path / "out").exists()


def test_from_runs_match_the_variant_with_their_settings(tmp_path: Path) -> None:
    base = smoke()
    names = ("gs", "gs@train.gamma=0.3", "gs@train.gamma=0.3@train.null_target=reward")
    wanted = {v: variant_config(v, base, 4, 0) for v in names}
    runs = {v: fake_run(tmp_path, f"run{i}", wanted[v]) for i, v in enumerate(reversed(names))}
    assert match_runs(list(runs.values()), wanted, "smoke") == runs
    other = fake_run(tmp_path, "other", variant_config("gs@train.gamma=0.2", base, 4, 0))
    with pytest.raises(CompareError, match="matches no requested learned variant"):
        match_runs([other], wanted, "smoke")


def fake_run(root: Path, name: str, config, checkpoint: bool = True) -> Path:  # noqa: ANN001
    run = root / name
    (run / "checkpoints").mkdir(parents=True)
    (run / "config.json").write_text(config.to_json())
    if checkpoint:
        (run / "checkpoints" / "latest.pt").write_bytes(b"")
    return run


def test_from_runs_match_by_their_config(tmp_path: Path) -> None:
    base = smoke()
    wanted = {v: variant_config(v, base, 4, 0) for v in ("gs", "baseline", "no-depth")}
    # A run trained with another budget and seed still provides its variant.
    gs_run = fake_run(tmp_path, "a", variant_config("gs", base, 9, 5))
    baseline_run = fake_run(tmp_path, "b", wanted["baseline"])
    depth_run = fake_run(tmp_path, "c", wanted["no-depth"])
    assert match_runs([baseline_run, gs_run, depth_run], wanted, "smoke") == {
        "baseline": baseline_run,
        "gs": gs_run,
        "no-depth": depth_run,
    }
    slides = fake_run(tmp_path, "d", variant_config("no-slide-rewards", base, 4, 0))
    with pytest.raises(CompareError) as info:
        match_runs([gs_run, slides], wanted, "smoke")
    assert str(slides) in str(info.value) and "slide_rewards False" in str(info.value)
    with pytest.raises(CompareError, match="both provide gs"):
        match_runs([gs_run, fake_run(tmp_path, "e", wanted["gs"])], wanted, "smoke")
    with pytest.raises(CompareError, match="preset 'paper'"):
        match_runs([fake_run(tmp_path, "f", variant_config("gs", paper(), 4, 0))], wanted, "smoke")
    with pytest.raises(CompareError, match="latest.pt"):
        match_runs([fake_run(tmp_path, "g", wanted["gs"], checkpoint=False)], wanted, "smoke")
    (tmp_path / "h").mkdir()
    with pytest.raises(CompareError, match="no config.json"):
        match_runs([tmp_path / "h"], wanted, "smoke")


def test_a_foreign_run_in_the_output_folder_is_refused(tmp_path: Path) -> None:
    fake_run(tmp_path / "out" / "runs", "gs", variant_config("gs", smoke(), 1, 7))
    with pytest.raises(CompareError, match=r"other settings \(train.seed\)"):
        run_compare(["gs"], smoke(), 1, 1, 0, tmp_path / "out", [], "", 1, print)


def test_a_sequential_run_continues_whatever_its_actors_settings(tmp_path: Path) -> None:
    config = variant_config("gs", smoke(), 1, 7)
    stored = config.with_overrides(train={"publish_every": 20, "actor_bootstrap": False})
    run = fake_run(tmp_path, "gs", stored)
    assert _check_existing(Learned("gs", config, run, reused=False))
    # With actors, they are part of the run.
    parallel = fake_run(tmp_path, "par", stored.with_overrides(train={"actors": 2}))
    wanted = config.with_overrides(train={"actors": 2})
    with pytest.raises(
        CompareError, match=r"other settings \(train.actor_bootstrap, train.publish"
    ):
        _check_existing(Learned("gs", wanted, parallel, reused=False))


def test_curve_rows_average_and_keep_the_raw_values() -> None:
    episodes = [
        {"episode": "0", "success_rate": "0", "grasp_success": ""},
        {"episode": "1", "success_rate": "1", "grasp_success": "0.5"},
        {"episode": "2", "success_rate": "0.5", "grasp_success": "1"},
    ]
    rows = curve_rows("gs", episodes, window=2)
    assert [r["episode"] for r in rows] == [0, 1, 2]
    assert [r["success_rate"] for r in rows] == [0.0, 0.5, 0.75]
    assert math.isnan(rows[0]["grasp_success"]) and math.isnan(rows[0]["grasp_success_raw"])
    assert [r["grasp_success"] for r in rows[1:]] == [0.5, 0.75]
    assert [r["success_rate_raw"] for r in rows] == [0.0, 1.0, 0.5]
    assert set(rows[0]) == set(CURVE_COLUMNS)


def test_training_rows_compare_at_the_last_shared_episodes(tmp_path: Path) -> None:
    # A warm-started log begins at episode 100; the other run stops at episode 159.
    warm = [
        {"episode": str(e), "success_rate": "1", "grasp_success": "0.5"} for e in range(100, 300)
    ]
    short = [
        {"episode": str(e), "success_rate": str(e % 2), "grasp_success": ""} for e in range(160)
    ]
    runs = {"gs": tmp_path / "gs", "baseline": tmp_path / "baseline"}
    for run_dir, rows in ((runs["gs"], warm), (runs["baseline"], short)):
        run_dir.mkdir()
        write_csv(run_dir / "episodes.csv", ("episode", "success_rate", "grasp_success"), rows)
    curves = curve_rows("gs", warm, 50) + curve_rows("baseline", short, 50)
    gs, baseline = training_rows(curves, runs)
    assert set(gs) == set(TRAINING_COLUMNS)
    assert (gs["episodes"], baseline["episodes"]) == (300, 160)
    assert (gs["window_first"], gs["window_last"]) == (110, 159)
    assert (baseline["window_first"], baseline["window_last"]) == (110, 159)
    assert gs["success_rate"] == 1.0 and gs["grasp_success"] == 0.5
    assert baseline["success_rate"] == 0.5 and math.isnan(baseline["grasp_success"])


@pytest.fixture(scope="module")
def compared(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, object, list[str]]:
    """gs, baseline and heuristic on the smoke preset, one training and one eval episode."""
    out = tmp_path_factory.mktemp("compare")
    lines: list[str] = []
    table = run_compare(
        ["gs", "baseline", "heuristic"],
        smoke().with_overrides(eval={"rules": "gsctl"}),
        episodes=1,
        eval_episodes=1,
        seed=0,
        out=out,
        from_runs=[],
        pretrained="",
        jobs=1,
        log=lines.append,
        categories=["min"],
    )
    return out, table, lines


@pytest.mark.slow
def test_compare_writes_every_file(compared: tuple[Path, object, list[str]]) -> None:
    out, table, lines = compared
    curves = read_csv(out / "curves.csv")
    assert list(curves[0]) == list(CURVE_COLUMNS)
    assert {(r["variant"], r["episode"]) for r in curves} == {("gs", "0"), ("baseline", "0")}
    rows = read_csv(out / "table.csv")
    assert list(rows[0]) == ["variant", *SUMMARY_COLUMNS, *TABLE_EXTRA]
    assert [(r["variant"], r["category"]) for r in rows] == [
        ("gs", "min"),
        ("baseline", "min"),
        ("heuristic", "min"),
    ]
    for row in rows:
        assert 0.0 <= float(row["success_rate"]) <= 1.0 and row["episodes"] == "1"
    assert [r["train_episodes"] for r in rows] == ["1", "1", "0"]
    image = cv2.imread(str(out / "curves.png"))
    assert image is not None and image.shape[2] == 3
    for variant in ("gs", "baseline", "heuristic"):
        assert (out / "eval" / variant / "episodes.csv").is_file()
    for variant in ("gs", "baseline"):
        assert (out / "runs" / variant / "checkpoints" / "latest.pt").is_file()
    assert not (out / "runs" / "heuristic").exists()
    # Every learned variant is evaluated with the compare's rules, the heuristic with those
    # of them that apply to it.
    gsctl_rules = parse_rules("gsctl").spec  # stored with every rule and value written out
    assert json.loads((out / "compare.json").read_text())["rules"] == gsctl_rules
    assert [r["rules"] for r in rows] == [gsctl_rules, gsctl_rules, "guard=0.02"]
    assert [c.header for c in table.columns] == ["variant", "min"]
    assert table.row_count == 3
    assert any("training gs" in line for line in lines)


@pytest.mark.slow
def test_from_reuses_a_run_without_training(
    compared: tuple[Path, object, list[str]], tmp_path: Path
) -> None:
    first, _, _ = compared
    run = first / "runs" / "gs"
    checkpoint = run / "checkpoints" / "latest.pt"
    before = checkpoint.stat().st_mtime_ns
    out = tmp_path / "again"
    lines: list[str] = []
    run_compare(["gs"], smoke(), 1, 1, 0, out, [run], "", 1, lines.append, categories=["min"])
    assert checkpoint.stat().st_mtime_ns == before
    assert not (out / "runs").exists()
    rows = read_csv(out / "table.csv")
    assert [(r["variant"], r["run"]) for r in rows] == [("gs", str(run))]
    assert read_csv(out / "curves.csv")[0]["variant"] == "gs"
    assert any(f"using {run}" in line for line in lines)
    # The same scenes as the first compare: identical episodes for the same network.
    again = read_csv(out / "eval" / "gs" / "episodes.csv")[0]
    first_row = read_csv(first / "eval" / "gs" / "episodes.csv")[0]
    assert again["seed"] == first_row["seed"] and again["actions"] == first_row["actions"]


@pytest.mark.slow
def test_no_eval_compares_training_only(
    compared: tuple[Path, object, list[str]], tmp_path: Path
) -> None:
    first, _, _ = compared
    runs = [first / "runs" / "gs", first / "runs" / "baseline"]
    out = tmp_path / "curves-only"
    lines: list[str] = []
    table = run_compare(
        ["gs", "baseline", "heuristic"],
        smoke(),
        1,
        1,
        0,
        out,
        runs,
        "",
        1,
        lines.append,
        evaluate_variants=False,
    )
    assert not (out / "table.csv").exists() and not (out / "eval").exists()
    rows = read_csv(out / "training.csv")
    assert [(r["variant"], r["episodes"], r["window_first"]) for r in rows] == [
        ("gs", "1", "0"),
        ("baseline", "1", "0"),
    ]
    assert (out / "curves.csv").is_file() and (out / "compare.json").is_file()
    assert table.row_count == 2
    assert any("heuristic" in line and "left out" in line for line in lines)
    with pytest.raises(CompareError, match="--no-eval"):
        run_compare(
            ["heuristic"], smoke(), 1, 1, 0, out, [], "", 1, lines.append, evaluate_variants=False
        )


@pytest.mark.slow
def test_a_stopped_compare_keeps_the_evaluations_it_finished(
    compared: tuple[Path, object, list[str]], tmp_path: Path
) -> None:
    import shutil

    first, _, _ = compared
    runs = [first / "runs" / "gs", first / "runs" / "baseline"]
    out = tmp_path / "continued"
    shutil.copytree(first / "eval", out / "eval")
    config = smoke().with_overrides(eval={"rules": "gsctl"})
    variants = ["gs", "baseline", "heuristic"]
    before = {v: (out / "eval" / v / "episodes.csv").read_text() for v in variants}
    lines: list[str] = []
    run_compare(variants, config, 1, 1, 0, out, runs, "", 1, lines.append, categories=["min"])
    assert not any(line.startswith("evaluating") for line in lines), lines
    assert sum("kept" in line for line in lines) == 3
    assert {v: (out / "eval" / v / "episodes.csv").read_text() for v in variants} == before
    kept = [(r["variant"], r["success_rate"]) for r in read_csv(out / "table.csv")]
    assert kept == [(r["variant"], r["success_rate"]) for r in read_csv(first / "table.csv")]
    run_json = json.loads((out / "eval" / "gs" / "run.json").read_text())
    assert run_json["train_episodes"] == 1 and run_json["rules"] == parse_rules("gsctl").spec
    # Another budget of evaluation episodes is another evaluation.
    lines.clear()
    run_compare(["heuristic"], config, 1, 2, 0, out, [], "", 1, lines.append, categories=["min"])
    assert any(line.startswith("evaluating heuristic: 2 episodes") for line in lines), lines
    assert len(read_csv(out / "eval" / "heuristic" / "episodes.csv")) == 2


@pytest.mark.slow
def test_parallel_training_runs_no_more_variants_at_once_than_jobs(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    def fake_worker(variant, config, run_dir, resume, threads, lines, updates):
        # Each queue put blocks in Ray; Ray lends the task's CPU out meanwhile.
        start = time.time()
        for i in range(20):
            lines.put(f"{variant} line {i}")
            time.sleep(0.05)
        (tmp_path / f"{variant}.span").write_text(f"{start} {time.time()}")
        return variant, 0

    monkeypatch.setattr("gsctl.eval.compare._train_worker", fake_worker)
    names = ["gs", "baseline", "resnet", "no-depth"]
    to_train = [Learned(v, smoke(), tmp_path / "runs" / v, False) for v in names]
    lines: list[str] = []
    train_variants(to_train, 2, lines.append)
    spans = [tuple(map(float, (tmp_path / f"{v}.span").read_text().split())) for v in names]
    for start, _ in spans:
        running = sum(1 for s, e in spans if s <= start < e)
        assert running <= 2, (start, spans)
    assert sum(line.endswith("done, 0 episodes") for line in lines) == 4
