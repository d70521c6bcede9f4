"""`gsctl compare`: train variants of G&S side by side and evaluate them on one protocol.

Variants (the paper's section 4 comparisons, two beyond it, and two non-learning floors),
one `REGISTRY` entry each:
    gs                the paper's G&S: the preset with the DenseNet-style trunk of its size
                      (densenet121 for paper, dense_lite for lite and smoke, although lite
                      trains res_lite by default); every variant below changes one thing;
    baseline          train.method = "baseline" (supervised binary classification, Fig. 12);
    resnet            gs with the ResNet-style trunk (resnet101 for paper, res_lite for lite
                      and smoke; Fig. 13);
    no-slide-rewards  slides that change the scene earn nothing (Fig. 14);
    no-pretrained     G&S from scratch, against a gs trained from --pretrained PATH (Fig. 15);
    no-depth          RGB trunk only, no DDD trunk (Fig. 15);
    gs-gain           train.slide_gain: a changing slide earns the rise of the network's best
                      grasp value, clipped to [0, 0.5], not a fixed 0.5 (beyond the paper);
    gs-demo           train.demo_episodes = DEMO_EPISODES: the replay memory starts with the
                      heuristic's episodes, trained on first (beyond the paper);
    heuristic, random the non-learning floors (no training).

Every learned variant trains with the same preset, seed, object count and episode budget,
in OUT/runs/<variant> (rerunning the same compare continues unfinished runs), unless a
`--from RUN_DIR` provides it; a run folder is matched to a variant by its config.json.
`plan_compare` makes that plan (checks included) without training. Trunk weights go to
the variants that keep both trunks, as in the paper: `pretrained` (for the DenseNet-style
trunk) to gs, baseline, no-slide-rewards, gs-gain and gs-demo, and `pretrained_resnet`
(for the ResNet-style trunk) to resnet, so that gs and resnet differ in the trunk family
alone; without it resnet trains from scratch. no-depth and no-pretrained always do (the
paper's no-depth variant is trained from scratch). Each file is loaded into a trunk of
its variant before anything trains, so a file that does not fit stops the compare at once.

Then every variant is evaluated greedily with test-clutter's protocol: the same episodes and
scene seeds for all (gsctl.evaluation.plan_jobs over min, medium, max and the complicated
scenarios). The evaluation seed is `config.eval.seed + seed`, so the default compare
(seed 0) plays exactly the scenes of a default `gsctl test-clutter`.

Outputs in OUT (all written atomically):
    curves.csv   variant, episode, success_rate, grasp_success (moving averages over
                 CURVE_WINDOW episodes), success_rate_raw, grasp_success_raw;
    curves.png   training success rate against episode, one line per learned variant
                 (the paper's Figures 12-15);
    training.csv variant, episodes trained, window_first, window_last, success_rate,
                 grasp_success (raw training rates averaged over the last CURVE_WINDOW
                 episodes every run has logged: the runs at equal budget), run;
    table.csv    variant, then gsctl.evaluation.SUMMARY_COLUMNS (one row per variant and
                 category), then policy, train_episodes, run (not with --no-eval);
    eval/<variant>/episodes.csv, summary.csv and run.json   the evaluation episodes (kept
                 when the compare runs again and they are still what it would play);
    compare.json the settings: variants, preset, seeds, budgets, run folders.
"""

from __future__ import annotations

import contextlib
import json
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import ray
import torch
from ray.util.queue import Empty, Queue
from rich.table import Table

from gsctl.actors import ray_session
from gsctl.agents.rules import parse_rules
from gsctl.bench import ProgressHook, available_cores
from gsctl.config import CATEGORIES, Config, ConfigError, parse_setting, with_settings
from gsctl.errors import GsctlError
from gsctl.evaluation import (
    SUMMARY_COLUMNS,
    PolicySpec,
    ProgressLines,
    kept_summary,
    plan_jobs,
    run_evaluation,
)
from gsctl.model.backbones import apply_state_dict, build_trunk, read_state_dict
from gsctl.results import atomic_write_text, read_csv, write_csv
from gsctl.scenarios import complicated_scenarios
from gsctl.training import RUNNING_WINDOW, Trainer, TrainingInterrupted
from gsctl.visualize import line_plot, moving_average, write_png

DEMO_EPISODES = 20
"""Demonstration episodes of gs-demo: some 300 to 400 heuristic transitions of 10-object
clutter (under a fifth of lite's replay memory), 3 % of lite's 600 training episodes; with
`train.demo_updates` (1000) each is trained on eight to ten times before the first episode."""


@dataclass(frozen=True)
class Variant:
    """One registry entry: what a variant changes of gs."""

    summary: str
    """What it is, in one line."""
    trunk: str = "dense"
    """Trunk family: 'dense' (DENSENET_TRUNKS), 'res' (RESNET_TRUNKS), or '' for a floor
    (the preset's configuration, never trained)."""
    weights: str = "dense"
    """Trunk weights it starts from: 'dense' (`pretrained`), 'res' (`pretrained_resnet`),
    or '' (always from scratch)."""
    train: tuple[tuple[str, Any], ...] = field(default=())
    """TrainConfig fields it sets, (name, value) pairs."""
    model: tuple[tuple[str, Any], ...] = field(default=())
    """ModelConfig fields it sets beyond the trunk, (name, value) pairs."""


REGISTRY: dict[str, Variant] = {
    "gs": Variant("G&S with the DenseNet-style trunk of the preset's size"),
    "baseline": Variant("the supervised baseline (Fig. 12)", train=(("method", "baseline"),)),
    "resnet": Variant("G&S with the ResNet-style trunk (Fig. 13)", trunk="res", weights="res"),
    "no-slide-rewards": Variant(
        "slides that change the scene earn nothing (Fig. 14)", train=(("slide_rewards", False),)
    ),
    "no-pretrained": Variant("G&S from scratch (Fig. 15)", weights=""),
    "no-depth": Variant(
        "RGB trunk only, no DDD trunk, from scratch (Fig. 15)",
        weights="",
        model=(("depth", False),),
    ),
    "gs-gain": Variant(
        "a changing slide earns the rise of the best grasp value, in [0, 0.5]",
        train=(("slide_gain", True),),
    ),
    "gs-demo": Variant(
        f"replay starts with {DEMO_EPISODES} heuristic episodes, trained on first",
        train=(("demo_episodes", DEMO_EPISODES),),
    ),
    "heuristic": Variant("the hand-written heuristic (never trained)", trunk="", weights=""),
    "random": Variant("uniformly random actions (never trained)", trunk="", weights=""),
}
"""Every variant `gsctl compare` knows, in report order."""
VARIANTS: tuple[str, ...] = tuple(REGISTRY)
"""Every variant name, in report order."""
FLOORS: tuple[str, ...] = tuple(name for name, v in REGISTRY.items() if not v.trunk)
"""Variants that do not learn: evaluated with the preset's configuration, never trained."""
PRETRAINED_VARIANTS: tuple[str, ...] = tuple(
    name for name, v in REGISTRY.items() if v.weights == "dense"
)
"""Learned variants that start from `pretrained` when it is given."""
DENSENET_TRUNKS: dict[str, str] = {
    "densenet121": "densenet121",
    "resnet101": "densenet121",
    "dense_lite": "dense_lite",
    "res_lite": "dense_lite",
}
"""The DenseNet-style trunk of each preset trunk's size: the trunk of gs and the ablations."""
RESNET_TRUNKS: dict[str, str] = {
    "densenet121": "resnet101",
    "dense_lite": "res_lite",
    "resnet101": "resnet101",
    "res_lite": "res_lite",
}
"""The ResNet-style trunk of each preset trunk's size: the trunk of the `resnet` variant."""
NOTED_DIFFERENCES: tuple[tuple[str, str], ...] = (
    ("train", "seed"),
    ("train", "objects"),
    ("train", "episodes"),
    ("train", "demo_episodes"),
    ("rewards", "lost_fails"),
)
"""(section, field) of a --from run's config that the log notes when it differs."""
CURVE_WINDOW = 50
"""Episodes in the moving averages of curves.csv and curves.png."""
LOG_FRACTION = 10
"""Training progress is logged about this many times per run."""
POLL_S = 0.2
"""How often the parent collects progress lines from parallel training processes, seconds."""
TABLE_EXTRA: tuple[str, ...] = ("policy", "train_episodes", "run")
"""table.csv columns after the summary columns."""
TRAINING_COLUMNS: tuple[str, ...] = (
    "variant",
    "episodes",
    "window_first",
    "window_last",
    "success_rate",
    "grasp_success",
    "run",
)
"""training.csv columns."""
CURVE_COLUMNS: tuple[str, ...] = (
    "variant",
    "episode",
    "success_rate",
    "grasp_success",
    "success_rate_raw",
    "grasp_success_raw",
)
"""curves.csv columns."""
NO_PRETRAINED_NEEDS = (
    "variant no-pretrained compares against a gs run trained from --pretrained PATH "
    "(ImageNet weights for the trunks); without --pretrained, gs itself trains from scratch. "
    "Pass --pretrained PATH or leave out no-pretrained"
)


class CompareError(GsctlError):
    """Bad compare input (unknown variant, unmatched --from folder, ...); the message names it."""


@dataclass(frozen=True)
class Learned:
    """One learned variant's training run."""

    variant: str
    """Variant name."""
    config: Config
    """The configuration it trains (or was trained) with."""
    run_dir: Path
    """Its run folder."""
    reused: bool
    """Given by --from (never trained or resumed here)."""


SETTING_MARK = "@"
"""Separates a variant's name from its settings: `resnet@train.gamma=0.3@train.seed=1`."""


def split_variant(name: str) -> tuple[str, tuple[str, ...]]:
    """A variant name's registry entry and its `section.field=value` settings, in order."""
    base, *settings = name.split(SETTING_MARK)
    return base, tuple(settings)


def is_floor(name: str) -> bool:
    """Whether a variant (with or without settings) is a non-learning floor."""
    return split_variant(name)[0] in FLOORS


def setting_keys(names: Sequence[str]) -> tuple[str, ...]:
    """Every `section.field` that some of the named variants set, sorted."""
    return tuple(
        sorted({text.partition("=")[0] for name in names for text in split_variant(name)[1]})
    )


def _signature(config: Config, keys: Sequence[str] = ()) -> tuple[Any, ...]:
    """What tells the variants apart: method, backbone, slide rewards, depth, pretrained,
    slide gain, demonstrations, and the value of every `section.field` in `keys` (the
    fields that the compared variants' settings name)."""
    return (
        config.train.method,
        config.model.backbone,
        config.train.slide_rewards,
        config.model.depth,
        bool(config.train.pretrained),
        config.train.slide_gain,
        config.train.demo_episodes > 0,
        *(getattr(getattr(config, key.split(".")[0]), key.split(".")[1]) for key in keys),
    )


def describe(config: Config) -> str:
    """A run configuration's variant fields, in words (logs, errors, `--plan`)."""
    t = config.train
    return (
        f"method {t.method}, backbone {config.model.backbone}, slide_rewards {t.slide_rewards}, "
        f"depth {config.model.depth}, pretrained {'yes' if t.pretrained else 'no'}, "
        f"slide_gain {t.slide_gain}, demo_episodes {t.demo_episodes}"
    )


def check_variants(variants: Sequence[str], pretrained: str) -> list[str]:
    """The requested variants, validated.

    Raises:
        CompareError: none given, an unknown or repeated name, or no-pretrained without
            `pretrained`.
    """
    if not variants:
        raise CompareError(f"name at least one variant: {' '.join(VARIANTS)}")
    seen: list[str] = []
    for name in variants:
        base, settings = split_variant(name)
        if base not in VARIANTS:
            raise CompareError(
                f"unknown variant {base!r}; expected some of: {' '.join(VARIANTS)}, each "
                f"optionally with {SETTING_MARK}section.field=value settings"
            )
        for text in settings:
            try:
                parse_setting(text)
            except ConfigError as exc:
                raise CompareError(f"variant {name!r}: {exc}".replace("--set ", "")) from None
        if name in seen:
            raise CompareError(f"variant {name!r} is given twice")
        seen.append(name)
    if any(split_variant(name)[0] == "no-pretrained" for name in seen) and not pretrained:
        raise CompareError(NO_PRETRAINED_NEEDS)
    return seen


def base_config(config: Config, episodes: int | None, seed: int) -> Config:
    """The preset with the compare's seed and (when given) episode budget."""
    train: dict[str, Any] = {"seed": seed}
    if episodes is not None:
        train["episodes"] = episodes
        train["epsilon_decay_episodes"] = episodes
    return config.with_overrides(train=train)


def variant_config(
    variant: str,
    config: Config,
    episodes: int | None,
    seed: int,
    pretrained: str = "",
    pretrained_resnet: str = "",
) -> Config:
    """The configuration a variant trains (or, for the floors, is evaluated) with: the
    preset with the compare's seed and budget, the variant's trunk and its REGISTRY fields.

    Args:
        variant: one of VARIANTS.
        config: the preset.
        episodes: training budget (overrides train.episodes and epsilon_decay_episodes).
        seed: training seed.
        pretrained: trunk state-dict file for the DenseNet-style trunk (PRETRAINED_VARIANTS),
            or empty.
        pretrained_resnet: trunk state-dict file for the ResNet-style trunk (resnet), or empty.

    Raises:
        CompareError: unknown variant, or a preset trunk outside the DenseNet / ResNet pairs.
    """
    name, settings = split_variant(variant)
    entry = REGISTRY.get(name)
    if entry is None:
        raise CompareError(f"unknown variant {name!r}; expected some of: {' '.join(VARIANTS)}")
    base = base_config(config, episodes, seed)
    if not entry.trunk:
        return with_settings(base, settings)
    trunks = RESNET_TRUNKS if entry.trunk == "res" else DENSENET_TRUNKS
    trunk = trunks.get(config.model.backbone)
    if trunk is None:
        raise CompareError(f"{variant}: no counterpart for backbone {config.model.backbone}")
    weights = {"dense": pretrained, "res": pretrained_resnet}.get(entry.weights, "")
    train: dict[str, Any] = {"pretrained": weights, **dict(entry.train)}
    model: dict[str, Any] = {"backbone": trunk, **dict(entry.model)}
    return with_settings(base.with_overrides(train=train, model=model), settings)


def check_weights(wanted: Mapping[str, Config]) -> None:
    """Load every variant's trunk weights file into a trunk of its own, as training will.

    Raises:
        PretrainedError: a file that cannot be read or does not fit (the message names the
            file, the first missing or unexpected key, the variant and its trunk).
    """
    checked: set[tuple[str, str, int]] = set()
    for variant, config in wanted.items():
        path, model = config.train.pretrained, config.model
        if not path or (path, model.backbone, model.width) in checked:
            continue
        trunk = build_trunk(model.backbone, model.width)
        source = f"--pretrained {path} ({variant}: trunk {model.backbone}, width {model.width})"
        apply_state_dict(trunk, read_state_dict(path), source)
        checked.add((path, model.backbone, model.width))


def read_run_config(run_dir: Path) -> Config:
    """The Config in a run folder's config.json.

    Raises:
        CompareError: no folder, no config.json, or not a gsctl run configuration.
    """
    path = Path(run_dir) / "config.json"
    if not Path(run_dir).is_dir():
        raise CompareError(f"--from {run_dir}: no such run folder")
    if not path.is_file():
        raise CompareError(f"--from {run_dir}: no config.json here (not a gsctl run folder)")
    try:
        return Config.from_dict(json.loads(path.read_text()), source=str(path))
    except (json.JSONDecodeError, ConfigError) as exc:
        raise CompareError(f"{path}: not a gsctl run configuration ({exc})") from None


def match_runs(
    from_runs: Sequence[Path], wanted: Mapping[str, Config], preset: str
) -> dict[str, Path]:
    """Which requested learned variant each --from run folder provides.

    Args:
        from_runs: run folders.
        wanted: learned variant -> the configuration it would train with.
        preset: the compare's preset name (a run of another preset is refused).

    Returns:
        variant -> run folder.

    Raises:
        CompareError: a folder that is not a run, of another preset, without
            checkpoints/latest.pt, that matches no requested variant, or a second folder
            for the same variant.
    """
    matched: dict[str, Path] = {}
    keys = setting_keys(list(wanted))
    for run_dir in from_runs:
        run_dir = Path(run_dir)
        stored = read_run_config(run_dir)
        if stored.preset != preset:
            raise CompareError(
                f"--from {run_dir}: a run of preset {stored.preset!r}; this compare uses {preset!r}"
            )
        if not (run_dir / "checkpoints" / "latest.pt").is_file():
            raise CompareError(f"--from {run_dir}: no checkpoints/latest.pt (nothing trained yet)")
        hits = [v for v, c in wanted.items() if _signature(c, keys) == _signature(stored, keys)]
        if not hits:
            asked = ", ".join(wanted) or "none"
            raise CompareError(
                f"--from {run_dir}: matches no requested learned variant ({asked}); "
                f"it was trained with {describe(stored)}"
            )
        variant = hits[0]
        if variant in matched:
            raise CompareError(f"--from {run_dir} and {matched[variant]} both provide {variant}")
        matched[variant] = run_dir
    return matched


def _episodes_done(run_dir: Path) -> int:
    """Episodes trained: one past the last logged episode number (a warm-started run's log
    begins at the episode it started from)."""
    path = run_dir / "episodes.csv"
    rows = read_csv(path) if path.is_file() else []
    return int(rows[-1]["episode"]) + 1 if rows else 0


ACTORS_ONLY = ("publish_every", "actor_bootstrap")
"""TrainConfig fields that a sequential run (train.actors 0) never reads."""


def _check_existing(learned: Learned) -> bool:
    """Whether OUT/runs/<variant> already holds this variant's run (to continue it).

    Raises:
        CompareError: the folder holds another configuration or a run without a checkpoint.
    """
    path = learned.run_dir / "config.json"
    if not path.is_file():
        return False
    stored = read_run_config(learned.run_dir)
    expected = learned.config.to_dict()
    have = stored.to_dict()
    for data in (expected, have):
        # Settings of how a run is computed, not of what it learns.
        data["train"].pop("device", None)
        if data["train"].get("actors", 0) == 0:
            for key in ACTORS_ONLY:
                data["train"].pop(key, None)
    if have != expected:
        differ = sorted(
            f"{section}.{key}"
            for section, values in expected.items()
            if isinstance(values, dict)
            for key, value in values.items()
            if have.get(section, {}).get(key) != value
        )
        raise CompareError(
            f"{learned.run_dir}: holds a {learned.variant} run with other settings "
            f"({', '.join(differ) or 'preset'}); choose another --out"
        )
    if not (learned.run_dir / "checkpoints" / "latest.pt").is_file():
        raise CompareError(
            f"{learned.run_dir}: an interrupted run without a checkpoint; delete the folder "
            f"to train {learned.variant} again"
        )
    return True


def _train(
    variant: str,
    config: Config,
    run_dir: Path,
    resume: bool,
    report: Callable[[str], None],
    progress: ProgressHook | None = None,
) -> int:
    """Train (or continue) one variant's run; returns its episodes.

    Args:
        variant: its name.
        config: the configuration it trains with.
        run_dir: its run folder.
        resume: continue the run in `run_dir`.
        report: receives the trainer's lines and, without `progress`, a line about every
            tenth of the run.
        progress: told of every episode (task `train <variant>`), or None.
    """
    total = config.train.episodes
    every = max(1, math.ceil(total / LOG_FRACTION))
    trainer = Trainer(config, run_dir, resume=resume, episodes=total if resume else None)
    trainer.log = lambda line: report(f"  {variant}: {line}")
    task = f"train {variant}"

    def on_episode(episode: Any) -> None:
        done = episode.episode + 1
        rates = f"success {episode.running_success:.3f} grasp {episode.running_grasp:.3f}"
        if progress is not None:
            progress(task, done, total, f"{rates} (last {RUNNING_WINDOW})")
        elif done % every == 0 or done == total:
            report(f"  {variant}: episode {done}/{total}, {rates} (last {RUNNING_WINDOW})")

    if progress is not None:
        progress(task, trainer.episode, total, "")
    try:
        return trainer.run(on_episode)
    except TrainingInterrupted as stop:
        raise CompareError(
            f"interrupted: {variant} saved {stop.episode} episodes in {run_dir}; "
            "run the same compare again to continue"
        ) from None


def _train_worker(
    variant: str,
    config: Config,
    run_dir: Path,
    resume: bool,
    threads: int,
    lines: Queue,
    updates: bool = False,
) -> tuple[str, int]:
    """One variant's training in a Ray worker process. Its lines go to the queue as
    strings and, with `updates`, its progress as (task, done, total, note) tuples: the
    parent's progress callable cannot be sent to another process."""
    torch.set_num_threads(threads)

    def progress(task: str, done: int, total: int, note: str) -> None:
        lines.put((task, done, total, note))

    chosen = progress if updates else None
    return variant, _train(variant, config, run_dir, resume, lines.put, chosen)


def train_variants(
    to_train: Sequence[Learned],
    jobs: int,
    log: Callable[[str], None],
    address: str | None = None,
    progress: ProgressHook | None = None,
) -> None:
    """Train (or continue) the runs, up to `jobs` at a time as Ray tasks (on a local Ray
    instance, or on the cluster at `address`).

    Args:
        to_train: the runs.
        jobs: runs trained at a time.
        log: receives what starts and ends, and (without `progress`) a line about every
            tenth of each run.
        address: the Ray cluster of the parallel runs (None: a local instance).
        progress: told of every training episode (one task per variant), or None.
    """
    resume = {item.variant: _check_existing(item) for item in to_train}
    for item in to_train:
        if resume[item.variant]:
            done = _episodes_done(item.run_dir)
            action = f"continuing ({done}/{item.config.train.episodes} episodes done)"
        else:
            action = "training"
        log(f"{action} {item.variant} ({describe(item.config)}) in {item.run_dir}")
    if jobs <= 1 or len(to_train) <= 1:
        for item in to_train:
            _train(item.variant, item.config, item.run_dir, resume[item.variant], log, progress)
        return
    workers = min(jobs, len(to_train))
    threads = max(1, available_cores() // workers)
    with ray_session(address, workers):
        lines = Queue()
        task = ray.remote(num_cpus=1)(_train_worker)
        updates = progress is not None
        waiting = list(to_train)
        pending: list[Any] = []

        def submit() -> None:
            # Only `workers` tasks are ever submitted: a task blocked in a queue put hands
            # its CPU back to Ray, which would start another run on the same cores.
            while waiting and len(pending) < workers:
                item = waiting.pop(0)
                pending.append(
                    task.remote(
                        item.variant,
                        item.config,
                        item.run_dir,
                        resume[item.variant],
                        threads,
                        lines,
                        updates,
                    )
                )

        def deliver(message: str | tuple[str, int, int, str]) -> None:
            if isinstance(message, tuple):
                if progress is not None:
                    progress(*message)
            else:
                log(message)

        submit()
        while pending:
            with contextlib.suppress(Empty):
                deliver(lines.get(timeout=POLL_S))
            done, pending = ray.wait(pending, num_returns=len(pending), timeout=0)
            for ref in done:
                variant, episodes = ray.get(ref)
                log(f"  {variant}: done, {episodes} episodes")
            submit()
        while not lines.empty():
            deliver(lines.get())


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


def write_curves(out: Path, learned: Sequence[Learned]) -> list[dict]:
    """curves.csv and curves.png from the runs' episodes.csv files."""
    rows: list[dict] = []
    series: dict[str, tuple[list[float], list[float]]] = {}
    for item in learned:
        path = item.run_dir / "episodes.csv"
        mine = curve_rows(item.variant, read_csv(path) if path.is_file() else [], CURVE_WINDOW)
        rows.extend(mine)
        series[item.variant] = (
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


def plan_compare(
    variants: Sequence[str],
    config: Config,
    episodes: int | None,
    seed: int,
    out: Path,
    from_runs: Sequence[Path],
    pretrained: str,
    log: Callable[[str], None],
    pretrained_resnet: str = "",
) -> list[Learned]:
    """The learned variants' runs of a compare, checked, without training anything.

    Args:
        variants: names from VARIANTS (the floors are left out of the plan).
        config: the preset.
        episodes: training budget per learned variant (None: the preset's).
        seed: training seed.
        out: output folder (runs to train go to OUT/runs/<variant>).
        from_runs: existing run folders to use instead of training their variants.
        pretrained: trunk weights for the DenseNet-style trunk ('' for none).
        log: receives a line per reused run (and its differences) and notes.
        pretrained_resnet: trunk weights for the ResNet-style trunk ('' for none).

    Returns:
        One Learned per requested learned variant, in the order given.

    Raises:
        CompareError: bad variants, missing weights files or --from folders (see
            `check_variants`, `match_runs`).
        PretrainedError: a weights file that does not fit its variants' trunk.
    """
    names = check_variants(variants, pretrained)
    for option, path in (("--pretrained", pretrained), ("--pretrained-resnet", pretrained_resnet)):
        if path and not Path(path).is_file():
            raise CompareError(f"{option}: file not found: {path}")
    if pretrained and "resnet" in names and not pretrained_resnet:
        log(
            "note: resnet trains from scratch, gs from --pretrained; add "
            "--pretrained-resnet FILE to compare the trunk families alone"
        )
    wanted = {
        v: variant_config(v, config, episodes, seed, pretrained, pretrained_resnet)
        for v in names
        if not is_floor(v)
    }
    check_weights(wanted)
    given = match_runs(from_runs, wanted, config.preset)
    learned: list[Learned] = []
    for variant, variant_cfg in wanted.items():
        if variant in given:
            stored = read_run_config(given[variant])
            learned.append(Learned(variant, stored, given[variant], reused=True))
            log(f"{variant}: using {given[variant]} ({_episodes_done(given[variant])} episodes)")
            differ = [
                f"{key} {getattr(getattr(stored, part), key)} "
                f"(not {getattr(getattr(variant_cfg, part), key)})"
                for part, key in NOTED_DIFFERENCES
                if getattr(getattr(stored, part), key) != getattr(getattr(variant_cfg, part), key)
            ]
            if differ:
                log(f"  note: that run differs from this compare in {', '.join(differ)}")
        else:
            learned.append(Learned(variant, variant_cfg, Path(out) / "runs" / variant, False))
    return learned


def plan_table(learned: Sequence[Learned], config: Config, out: Path) -> Table:
    """The plan of a compare: one row per learned variant (what it changes, its budget,
    its weights file's name and where it trains), and whether it is trained, continued or
    reused.

    Raises:
        CompareError: a run folder that holds another configuration (`_check_existing`).
    """
    table = Table(title=f"compare plan ({config.preset}, output folder {out})")
    for name in ("variant", "action", "episodes", "seed", "objects", "backbone", "changes",
                 "pretrained", "run"):  # fmt: skip
        # The folder may fold; a file name cut short would not say which file.
        table.add_column(name, no_wrap=name != "run", overflow="fold")
    preset_sections = {
        k: v for k, v in config.to_dict().items() if k in ("train", "model", "sim", "rewards")
    }
    for item in learned:
        c = item.config
        action = "reuse" if item.reused else ("continue" if _check_existing(item) else "train")
        changes = [
            f"{key}={value}"
            for section, preset_values in preset_sections.items()
            for key, value in c.to_dict()[section].items()
            if key not in ("seed", "episodes", "epsilon_decay_episodes", "pretrained", "backbone")
            and preset_values[key] != value
        ]
        table.add_row(
            item.variant,
            action,
            str(c.train.episodes),
            str(c.train.seed),
            str(c.train.objects),
            c.model.backbone,
            ", ".join(changes) or "-",
            Path(c.train.pretrained).name if c.train.pretrained else "-",
            str(item.run_dir if item.reused else item.run_dir.relative_to(out)),
        )
    return table


def _evaluation_progress(
    variant: str, total: int, log: Callable[[str], None], progress: ProgressHook | None
) -> Callable[[Mapping[str, Any]], None]:
    """What to call with each of a variant's finished evaluation rows: `progress` (task
    `evaluate <variant>`) when given, else a plain line per episode to `log`."""
    if progress is None:
        return ProgressLines(f"  {variant}", total, log)
    task = f"evaluate {variant}"
    progress(task, 0, total, "")
    done = 0

    def on_row(row: Mapping[str, Any]) -> None:
        nonlocal done
        done += 1
        where = row["scenario"] or row["category"]
        note = f"{where}: placed {row['placed']}/{row['objects']} in {row['actions']} actions"
        progress(task, done, total, note)

    return on_row


def run_compare(
    variants: list[str],
    config: Config,
    episodes: int | None,
    eval_episodes: int,
    seed: int,
    out: Path,
    from_runs: list[Path],
    pretrained: str,
    jobs: int,
    log: Callable[[str], None],
    categories: Sequence[str] | None = None,
    evaluate_variants: bool = True,
    address: str | None = None,
    pretrained_resnet: str = "",
    progress: ProgressHook | None = None,
    command: str = "gsctl compare",
) -> Table:
    """Train the learned variants, evaluate every variant, write the comparison files.

    Args:
        variants: names from VARIANTS.
        config: the preset.
        episodes: training budget per learned variant (None: the preset's).
        eval_episodes: evaluation episodes per density (every complicated file runs at
            least once).
        seed: training seed; the evaluation uses config.eval.seed + seed.
        out: output folder.
        from_runs: existing run folders to use instead of training their variants.
        pretrained: trunk weights for the DenseNet-style trunk of PRETRAINED_VARIANTS
            ('' for none).
        jobs: variants trained (and evaluation processes run) in parallel.
        log: receives progress lines (without `progress`, a line about every tenth of
            each training run and one per evaluation episode).
        categories: evaluation categories (default gsctl.config.CATEGORIES).
        evaluate_variants: False compares training only: no evaluation, no table.csv,
            and the floors (which do not train) are left out.
        address: the Ray cluster that trains and evaluates in parallel (None: a local
            Ray instance, when `jobs` > 1).
        pretrained_resnet: trunk weights for the ResNet-style trunk of resnet ('' for none).
        progress: told of every training and evaluation episode (tasks `train <variant>`
            and `evaluate <variant>`) in place of those lines, or None.
        command: the command line, recorded in each evaluation folder's run.json. A
            variant whose folder already holds the same episodes of the same checkpoint
            (trained as far), rules and feed keeps them: a compare stopped during its
            evaluations continues with the variant it was evaluating.

    Returns:
        A rich table, variant x category: success rate / grasp success (without
        evaluation: the training.csv table).

    Raises:
        CompareError: bad variants or --from folders (see `plan_compare`).
        PretrainedError: a weights file that does not fit its variants' trunk.
    """
    names = check_variants(variants, pretrained)
    rules = parse_rules(config.eval.rules, "--rules").spec
    if not evaluate_variants and all(is_floor(v) for v in names):
        raise CompareError("--no-eval compares training curves: name at least one learned variant")
    out = Path(out)
    chosen = list(categories or CATEGORIES)
    learned = plan_compare(
        names, config, episodes, seed, out, from_runs, pretrained, log, pretrained_resnet
    )
    train_variants([item for item in learned if not item.reused], jobs, log, address, progress)

    curves = write_curves(out, learned)
    training = training_rows(curves, {item.variant: item.run_dir for item in learned})
    write_csv(out / "training.csv", TRAINING_COLUMNS, training)
    eval_seed = config.eval.seed + seed
    settings = {
        "variants": names,
        "preset": config.preset,
        "seed": seed,
        "eval_seed": eval_seed if evaluate_variants else None,
        "episodes": episodes if episodes is not None else config.train.episodes,
        "eval_episodes": eval_episodes if evaluate_variants else 0,
        "rules": rules if evaluate_variants else None,
        "feed": config.sim.feed,
        "categories": chosen if evaluate_variants else [],
        "pretrained": pretrained,
        "pretrained_resnet": pretrained_resnet,
        "runs": {item.variant: str(item.run_dir) for item in learned},
        "command": command,
        "reused": [item.variant for item in learned if item.reused],
    }
    if not evaluate_variants:
        skipped = [v for v in names if is_floor(v)]
        if skipped:
            log(f"not evaluating, so {', '.join(skipped)} (no training) left out")
        atomic_write_text(out / "compare.json", json.dumps(settings, indent=2) + "\n")
        return training_table(training)

    complicated: list[Path] = []
    if "complicated" in chosen:
        complicated = complicated_scenarios()
    episode_jobs = plan_jobs(chosen, [], eval_episodes, eval_seed, complicated)
    by_variant = {item.variant: item for item in learned}
    summaries: dict[str, list[dict[str, Any]]] = {}
    table_rows: list[dict[str, Any]] = []
    for variant in names:
        item = by_variant.get(variant)
        if item is None:
            spec = PolicySpec(
                kind=split_variant(variant)[0],
                config=variant_config(variant, config, episodes, seed),
            )
        else:
            checkpoint = item.run_dir / "checkpoints" / "latest.pt"
            # The evaluation protocol is the compare's, whatever the run stored: its rules
            # and its work cell (feed, change test, action caps), so that a variant that
            # trained with other sim settings is still measured on the same episodes.
            protocol = {"rules": rules}
            cell = asdict(base_config(config, episodes, seed).sim)
            spec = PolicySpec(
                kind="learned",
                config=item.config.with_overrides(eval=protocol, sim=cell),
                checkpoint=str(checkpoint),
            )
        trained = _episodes_done(item.run_dir) if item is not None else 0
        folder = out / "eval" / variant
        stamp = {"train_episodes": trained}
        summary = kept_summary(folder, spec, episode_jobs, chosen, stamp)
        if summary is not None:
            log(f"evaluation of {variant} kept: {folder} holds these episodes of this policy")
        else:
            log(f"evaluating {variant}: {len(episode_jobs)} episodes (seed {eval_seed})")
            on_row = _evaluation_progress(variant, len(episode_jobs), log, progress)
            summary = run_evaluation(
                spec,
                episode_jobs,
                chosen,
                folder,
                command,
                workers=jobs,
                progress=on_row,
                address=address,
                extra=stamp,
            )
        summaries[variant] = summary
        for row in summary:
            table_rows.append(
                {
                    "variant": variant,
                    **row,
                    "policy": spec.kind,
                    "train_episodes": trained,
                    "run": str(item.run_dir) if item is not None else "",
                }
            )

    write_csv(out / "table.csv", ("variant", *SUMMARY_COLUMNS, *TABLE_EXTRA), table_rows)
    atomic_write_text(out / "compare.json", json.dumps(settings, indent=2) + "\n")
    return results_table(
        summaries,
        chosen,
        f"success rate / grasp success ({config.preset}, {eval_episodes} "
        f"episode{'s' if eval_episodes != 1 else ''} per density)",
    )
