"""The variants beyond the paper (gs-gain, gs-demo) and the plan of the section-4 compare.

gs-gain: the reward of a changing slide is the rise of the network's best grasp value.
gs-demo: the replay memory starts with heuristic episodes, trained on first; resumable.
The plan: the eight learned variants share preset, seed, scenes and budget.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn
from typer.testing import CliRunner

import gsctl.eval.variants as variants_module
import gsctl.train.training as training_module
from gsctl.agents.dqn import GSLearner, changing_slide, slide_gain_reward
from gsctl.agents.factory import build_learner_for
from gsctl.agents.replay import Transition
from gsctl.cli import app
from gsctl.core.actions import GRASP, LEFT_SLIDE, RIGHT_SLIDE, Action
from gsctl.core.config import Config, ConfigError, RewardConfig
from gsctl.core.presets import lite, smoke, training_config
from gsctl.core.results import read_csv
from gsctl.eval.compare import match_runs, plan_compare, run_compare
from gsctl.eval.variants import DEMO_EPISODES, REGISTRY, VARIANTS, variant_config
from gsctl.model.backbones import PretrainedError
from gsctl.model.qnet import QNetwork
from gsctl.train.checkpoints import load_checkpoint
from gsctl.train.training import Trainer, TrainingInterrupted

runner = CliRunner()
CPU = torch.device("cpu")
PIXELS, ROTATIONS = 8, 4
SECTION_4 = (
    "gs", "baseline", "resnet", "no-slide-rewards", "no-pretrained", "no-depth",
    "gs-gain", "gs-demo",
)  # fmt: skip

pytestmark = pytest.mark.usefixtures("one_thread")


# --- gs-gain ------------------------------------------------------------------------------------


class LookupQNet(nn.Module):
    """Hand-made maps per state, told apart by the colour of pixel (0, 0)."""

    def __init__(self, maps: dict[int, np.ndarray]) -> None:
        super().__init__()
        self.maps = maps
        self.rotations = ROTATIONS
        self.unused = nn.Parameter(torch.zeros(()))

    def q_maps(self, color, height, kind=None):  # noqa: ANN001, ANN201
        maps = self.maps[int(np.asarray(color)[0, 0, 0])]
        return (maps if kind is None else maps[kind]).copy()


def state(key: int) -> tuple[np.ndarray, np.ndarray]:
    color = np.full((PIXELS, PIXELS, 3), key, dtype=np.uint8)
    return color, np.zeros((PIXELS, PIXELS), dtype=np.float32)


def maps(best_grasp: float, best_slide: float = 0.0) -> np.ndarray:
    q = np.zeros((3, ROTATIONS, PIXELS, PIXELS), dtype=np.float32)
    q[GRASP, 1, 2, 3] = best_grasp
    q[RIGHT_SLIDE, 3, 4, 5] = best_slide
    return q


def step(before: int, after: int, kind: int, reward: float, success: bool, done=False):  # noqa: ANN001, ANN201
    (c, h), (c2, h2) = state(before), state(after)
    return Transition(c, h, Action(kind, 0, 1, 1), reward, c2, h2, done=done, success=success)


def gain_config(**train) -> Config:  # noqa: ANN003
    return smoke().with_overrides(train={"slide_gain": True, "gamma": 0.5, **train})


def test_the_gain_is_clipped_to_zero_and_the_fixed_slide_reward() -> None:
    rewards = RewardConfig()
    assert slide_gain_reward(0.3, 0.55, rewards) == pytest.approx(0.25)
    assert slide_gain_reward(0.3, 2.0, rewards) == pytest.approx(0.5)
    assert slide_gain_reward(0.3, 0.1, rewards) == 0.0


def test_a_changing_slide_is_trained_on_the_rise_of_the_best_grasp() -> None:
    net = LookupQNet({1: maps(0.3), 2: maps(0.55, 0.9), 3: maps(1.5), 4: maps(0.1)})
    learner = GSLearner(net, gain_config(replay_batch=0), CPU)
    rise = step(1, 2, LEFT_SLIDE, 0.5, True)
    # r = 0.55 - 0.3, bootstrapped on the best of all maps of s' (0.9).
    assert learner.reward_of(rise) == pytest.approx(0.25)
    assert learner._targets([rise])[0] == pytest.approx(0.25 + 0.5 * 0.9)
    assert learner._targets([rise], future=0.2)[0] == pytest.approx(0.25 + 0.5 * 0.2)
    assert learner.reward_of(step(1, 3, RIGHT_SLIDE, 0.5, True)) == pytest.approx(0.5)
    assert learner.reward_of(step(1, 4, RIGHT_SLIDE, 0.5, True)) == 0.0
    assert learner._targets([step(1, 2, LEFT_SLIDE, 0.5, True, done=True)])[0] == pytest.approx(
        0.25
    )
    # Slides that changed nothing or lost an object, and grasps, keep their own reward.
    assert learner.reward_of(step(1, 2, LEFT_SLIDE, 0.0, False)) == 0.0
    assert learner.reward_of(step(1, 2, GRASP, 1.0, True)) == 1.0
    assert changing_slide(
        Transition(*state(1), Action(1, 0, 0, 0), 0.5, *state(2), False), RewardConfig()
    )
    # Without slide_gain the stored 0.5 stands.
    plain = GSLearner(net, smoke().with_overrides(train={"gamma": 0.5}), CPU)
    assert plain._targets([rise])[0] == pytest.approx(0.5 + 0.5 * 0.9)


def test_replayed_slides_are_judged_by_the_current_network() -> None:
    cfg = gain_config(replay_batch=1, lr=0.05)
    pixels = cfg.workspace.pixels
    learner = GSLearner(QNetwork(cfg.model, pixels), cfg, CPU)
    rng = np.random.default_rng(0)

    def observation() -> tuple[np.ndarray, np.ndarray]:
        color = rng.integers(0, 256, (pixels, pixels, 3), dtype=np.uint8)
        return color, rng.uniform(0.0, 0.06, (pixels, pixels)).astype(np.float32)

    def expected(t: Transition) -> float:
        before = learner.q_maps({"color": t.color, "height": t.height})[GRASP].max()
        after = learner.q_maps({"color": t.next_color, "height": t.next_height})[GRASP].max()
        return min(max(float(after - before), 0.0), 0.5)

    slide = Transition(
        *observation(), Action(RIGHT_SLIDE, 1, 3, 4), 0.5, *observation(), False, True
    )
    assert learner.reward_of(slide) == pytest.approx(expected(slide), abs=1e-6)
    for _ in range(3):  # the weights move; the same stored slide is judged anew
        learner.update(
            Transition(*observation(), Action(GRASP, 2, 5, 6), 1.0, *observation(), False, True)
        )
    assert learner.reward_of(slide) == pytest.approx(expected(slide), abs=1e-6)


def test_one_primitive_alone_gives_the_full_passes_maps() -> None:
    cfg = smoke()
    net = QNetwork(cfg.model, cfg.workspace.pixels).eval()
    rng = np.random.default_rng(1)
    color = rng.integers(0, 256, (2, 32, 32, 3), dtype=np.uint8)
    height = rng.uniform(0.0, 0.05, (2, 32, 32)).astype(np.float32)
    full = net.q_maps(color, height)
    for kind in range(3):
        np.testing.assert_allclose(net.q_maps(color, height, kind=kind), full[:, kind], atol=1e-5)
    np.testing.assert_allclose(
        net.q_maps(color[0], height[0], kind=GRASP), full[0, GRASP], atol=1e-5
    )


def test_slide_gain_is_only_for_gs_with_slide_rewards() -> None:
    gain = ("train.slide_gain=true", "--slide-gain")
    with pytest.raises(ConfigError, match="--slide-gain"):
        training_config("smoke", [("train.method=baseline", "--method"), gain])
    with pytest.raises(ConfigError, match="--slide-gain.*--no-slide-rewards"):
        training_config("smoke", [("train.slide_rewards=false", "--no-slide-rewards"), gain])
    with pytest.raises(ConfigError, match=r"--set train.slide_gain"):
        training_config("smoke", ["train.slide_gain=true", "train.slide_rewards=false"])
    baseline = smoke().with_overrides(train={"method": "baseline", "slide_gain": True})
    with pytest.raises(ConfigError, match="slide_gain"):
        build_learner_for(baseline, QNetwork(baseline.model, 32), CPU)
    config = training_config(
        "smoke", [gain, "train.demo_episodes=5", ("train.demo_updates=7", "--demo-updates")]
    )
    assert (config.train.slide_gain, config.train.demo_episodes, config.train.demo_updates) == (
        True,
        5,
        7,
    )
    with pytest.raises(ConfigError, match="--demo-episodes: expected at least 0"):
        training_config("smoke", [("train.demo_episodes=-1", "--demo-episodes")])


# --- the compare's variants and plan ------------------------------------------------------------


def changed_fields(config: Config, reference: Config) -> set[str]:
    ours, theirs = config.to_dict(), reference.to_dict()
    return {
        f"{section}.{key}"
        for section, values in ours.items()
        if isinstance(values, dict)
        for key, value in values.items()
        if theirs[section][key] != value
    }


def test_each_new_variant_changes_one_field_of_gs() -> None:
    gs = variant_config("gs", lite(), 600, 0)
    assert changed_fields(variant_config("gs-gain", lite(), 600, 0), gs) == {"train.slide_gain"}
    demo = variant_config("gs-demo", lite(), 600, 0)
    assert changed_fields(demo, gs) == {"train.demo_episodes"}
    assert demo.train.demo_episodes == DEMO_EPISODES == 20 and demo.train.demo_updates == 1000
    assert {"gs-gain", "gs-demo"} <= set(VARIANTS) and list(VARIANTS)[-2:] == [
        "heuristic",
        "random",
    ]
    assert all(REGISTRY[v].summary for v in VARIANTS)


@pytest.fixture
def trunk_files(tmp_path: Path, write_trunk) -> tuple[str, str]:  # noqa: ANN001
    width = lite().model.width
    dense = write_trunk(tmp_path / "pretrained-dense_lite.pt", "dense_lite", width)
    res = write_trunk(tmp_path / "pretrained-res_lite.pt", "res_lite", width, seed=1)
    return str(dense), str(res)


def test_the_section_4_compare_plans_eight_runs_alike(
    tmp_path: Path, trunk_files: tuple[str, str]
) -> None:
    dense, res = trunk_files
    out = tmp_path / "out"
    lines: list[str] = []
    plan = plan_compare(SECTION_4, lite(), None, 0, out, [], dense, lines.append, res)
    assert [item.variant for item in plan] == list(SECTION_4)
    assert not out.exists() and lines == []
    configs = {item.variant: item.config for item in plan}
    for item in plan:
        c = item.config
        assert item.run_dir == out / "runs" / item.variant and not item.reused
        assert (c.preset, c.train.seed, c.train.episodes, c.train.epsilon_decay_episodes) == (
            "lite",
            0,
            600,
            600,
        )
        assert (c.train.objects, c.train.objects_max, c.train.packed_fraction) == (10, 0, 0.0)
        assert (c.sim, c.workspace, c.rewards, c.eval) == (
            lite().sim,
            lite().workspace,
            lite().rewards,
            lite().eval,
        )
    weights = {v: c.train.pretrained for v, c in configs.items()}
    assert weights == {
        **{v: dense for v in ("gs", "baseline", "no-slide-rewards", "gs-gain", "gs-demo")},
        "resnet": res,
        "no-pretrained": "",
        "no-depth": "",
    }
    # gs and resnet differ in the trunk family alone.
    assert changed_fields(configs["resnet"], configs["gs"]) == {
        "model.backbone",
        "train.pretrained",
    }
    assert (configs["gs"].model.backbone, configs["resnet"].model.backbone) == (
        "dense_lite",
        "res_lite",
    )
    expected = {
        "gs": set(),
        "baseline": {"train.method"},
        "resnet": {"model.backbone", "train.pretrained"},
        "no-slide-rewards": {"train.slide_rewards"},
        "no-pretrained": {"train.pretrained"},
        "no-depth": {"model.depth", "train.pretrained"},
        "gs-gain": {"train.slide_gain"},
        "gs-demo": {"train.demo_episodes"},
    }
    assert {v: changed_fields(c, configs["gs"]) for v, c in configs.items()} == expected
    # Without weights for the ResNet-style trunk, resnet starts from scratch, and says so.
    plan = plan_compare(["gs", "resnet"], lite(), None, 0, out, [], dense, lines.append)
    assert plan[1].config.train.pretrained == "" and "--pretrained-resnet" in lines[0]


def test_a_weights_file_that_does_not_fit_stops_the_plan(
    tmp_path: Path, trunk_files: tuple[str, str]
) -> None:
    dense, res = trunk_files
    with pytest.raises(PretrainedError, match=r"gs: trunk dense_lite.*missing key 'conv0\.weight'"):
        plan_compare(["gs", "resnet"], lite(), None, 0, tmp_path / "o", [], res, print, res)
    with pytest.raises(
        PretrainedError, match=r"resnet: trunk res_lite.*missing key 'conv1\.weight'"
    ):
        plan_compare(["gs", "resnet"], lite(), None, 0, tmp_path / "o", [], dense, print, dense)
    with pytest.raises(variants_module.CompareError, match="--pretrained-resnet: file not found"):
        plan_compare(["resnet"], lite(), None, 0, tmp_path / "o", [], "", print, "nope.pt")
    assert not (tmp_path / "o").exists()


def test_compare_plan_on_the_command_line(tmp_path: Path, trunk_files: tuple[str, str]) -> None:
    dense, res = trunk_files
    out = tmp_path / "out"
    args = ["compare", *SECTION_4, "--preset", "lite", "--pretrained", dense]
    result = runner.invoke(app, [*args, "--pretrained-resnet", res, "--out", str(out), "--plan"])
    assert result.exit_code == 0, result.output
    for variant in SECTION_4:
        assert variant in result.output
    assert "slide_gain=True" in result.output and "demo_episodes=20" in result.output
    assert not out.exists()


def test_from_runs_tell_the_new_variants_apart(tmp_path: Path) -> None:
    wanted = {v: variant_config(v, smoke(), 4, 0) for v in ("gs", "gs-gain", "gs-demo")}
    for name in wanted:
        run = tmp_path / name
        (run / "checkpoints").mkdir(parents=True)
        (run / "config.json").write_text(variant_config(name, smoke(), 9, 1).to_json())
        (run / "checkpoints" / "latest.pt").write_bytes(b"")
    given = match_runs([tmp_path / v for v in ("gs-demo", "gs", "gs-gain")], wanted, "smoke")
    assert given == {v: tmp_path / v for v in wanted}


# --- gs-demo ------------------------------------------------------------------------------------


def demo_config(episodes: int = 1, demos: int = 2, updates: int = 6) -> Config:
    return variant_config("gs-demo", smoke(), episodes, 0).with_overrides(
        train={"demo_episodes": demos, "demo_updates": updates}
    )


@pytest.mark.slow
def test_the_demonstration_phase_resumes_where_it_stopped(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(training_module, "DEMO_SAVE_EVERY", 2)
    config, run = demo_config(), tmp_path / "run"

    # 1. Stopped before the second demonstration episode: the first one is saved.
    first = Trainer(config, run)
    calls = {"n": 0}
    original = first._demonstrate

    def stop_second(*args):  # noqa: ANN002, ANN202
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt
        return original(*args)

    first._demonstrate = stop_second
    with pytest.raises(TrainingInterrupted):
        first.run()
    saved = load_checkpoint(run / "checkpoints" / "latest.pt")["progress"]
    assert saved["episode"] == 0 and saved["demo"] == {"episodes": 1, "updates": 0}
    assert [r["demo_episode"] for r in read_csv(run / "demo.csv")] == ["0"]

    # 2. Stopped at the fifth demonstration update: four are saved.
    second = Trainer(config, run, resume=True)
    update, count = second.learner.update, {"n": 0}

    def stop_fifth(*args, **kwargs):  # noqa: ANN002, ANN003, ANN202
        count["n"] += 1
        if count["n"] == 5:
            raise KeyboardInterrupt
        return update(*args, **kwargs)

    monkeypatch.setattr(second.learner, "update", stop_fifth)
    with pytest.raises(TrainingInterrupted):
        second.run()
    saved = load_checkpoint(run / "checkpoints" / "latest.pt")["progress"]
    assert saved["demo"] == {"episodes": 2, "updates": 4} and saved["iteration"] == 4

    # 3. The rest: two more demonstration updates, then the training episode.
    third = Trainer(config, run, resume=True)
    demo_transitions = len(third.learner.replay)
    third.run()
    rows = read_csv(run / "demo.csv")
    assert [r["demo_episode"] for r in rows] == ["0", "1"]  # each played once
    assert demo_transitions == sum(int(r["actions"]) for r in rows)
    steps = read_csv(run / "steps.csv")
    saved = load_checkpoint(run / "checkpoints" / "latest.pt")["progress"]
    assert saved["episode"] == 1 and saved["demo"] == {"episodes": 2, "updates": 6}
    assert saved["iteration"] == 6 + len(steps)
    assert len(third.learner.replay) == demo_transitions + len(steps)
    assert [r["episode"] for r in read_csv(run / "episodes.csv")] == ["0"]
    assert int(read_csv(run / "episodes.csv")[0]["iterations"]) == 6 + len(steps)
    assert not (run / "checkpoints" / "episode_00000.pt").exists()
    # Rewards are the environment's: the demonstration rows add up what the memory holds.
    stored = sum(third.learner.replay.transition(i).reward for i in range(demo_transitions))
    assert stored == pytest.approx(sum(float(r["reward_sum"]) for r in rows))


@pytest.mark.slow
def test_a_smoke_compare_trains_gs_gain_and_gs_demo(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # Two demonstration episodes and ten updates keep the smoke run short.
    small = replace(REGISTRY["gs-demo"], train=(("demo_episodes", 2), ("demo_updates", 10)))
    monkeypatch.setitem(REGISTRY, "gs-demo", small)
    out, lines = tmp_path / "out", []
    run_compare(
        ["gs-gain", "gs-demo"], smoke(), 2, 1, 0, out, [], "", 1, lines.append,
        evaluate_variants=False,
    )  # fmt: skip
    gain, demo = out / "runs" / "gs-gain", out / "runs" / "gs-demo"
    assert json.loads((gain / "config.json").read_text())["train"]["slide_gain"] is True
    assert [r["episode"] for r in read_csv(gain / "episodes.csv")] == ["0", "1"]
    assert not (gain / "demo.csv").exists()
    assert len(read_csv(demo / "demo.csv")) == 2
    progress = load_checkpoint(demo / "checkpoints" / "latest.pt")["progress"]
    assert progress["demo"] == {"episodes": 2, "updates": 10}
    assert progress["iteration"] == 10 + len(read_csv(demo / "steps.csv"))
    assert any("gs-demo: demonstration 2/2" in line for line in lines)
    settings = json.loads((out / "compare.json").read_text())
    assert settings["variants"] == ["gs-gain", "gs-demo"] and settings["pretrained_resnet"] == ""
    # The same compare again continues both runs: nothing left, nothing played twice.
    run_compare(
        ["gs-gain", "gs-demo"], smoke(), 2, 1, 0, out, [], "", 1, lines.append,
        evaluate_variants=False,
    )  # fmt: skip
    assert len(read_csv(demo / "demo.csv")) == 2
    assert any("continuing (2/2 episodes done) gs-demo" in line for line in lines)
