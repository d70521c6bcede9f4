"""`gsctl compare`: train variants of G&S side by side and evaluate them on one protocol.

The variants (the paper's section 4 comparisons, two beyond it, and two non-learning
floors) and their configurations are gsctl.eval.variants'.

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
scene seeds for all (gsctl.eval.evaluation.plan_jobs over min, medium, max and the complicated
scenarios). The evaluation seed is `config.eval.seed + seed`, so the default compare
(seed 0) plays exactly the scenes of a default `gsctl test-clutter`.

Outputs in OUT (all written atomically; the curve, training and table files by
gsctl.eval.compare_files):
    curves.csv   variant, episode, success_rate, grasp_success (moving averages over
                 CURVE_WINDOW episodes), success_rate_raw, grasp_success_raw;
    curves.png   training success rate against episode, one line per learned variant
                 (the paper's Figures 12-15);
    training.csv variant, episodes trained, window_first, window_last, success_rate,
                 grasp_success (raw training rates averaged over the last CURVE_WINDOW
                 episodes every run has logged: the runs at equal budget), run;
    table.csv    variant, then gsctl.core.schemas.SUMMARY_COLUMNS (one row per variant and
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
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import ray
import torch
from ray.util.queue import Empty, Queue
from rich.table import Table

from gsctl.agents.rules import parse_rules
from gsctl.core.cluster import ray_session
from gsctl.core.config import CATEGORIES, Config, ConfigError
from gsctl.core.hosts import usable_cpus
from gsctl.core.progress import ProgressHook
from gsctl.core.results import atomic_write_text, read_csv
from gsctl.eval.compare_files import (
    results_table,
    training_rows,
    training_table,
    write_curves,
    write_table,
    write_training,
)
from gsctl.eval.evaluation import PolicySpec, ProgressLines, plan_jobs
from gsctl.eval.folders import kept_summary, run_evaluation
from gsctl.eval.variants import (
    CompareError,
    base_config,
    check_variants,
    describe,
    is_floor,
    setting_keys,
    signature,
    split_variant,
    variant_config,
)
from gsctl.model.backbones import apply_state_dict, build_trunk, read_state_dict
from gsctl.scenes.scenarios import complicated_scenarios
from gsctl.train.training import RUNNING_WINDOW, Trainer, TrainingInterrupted

NOTED_DIFFERENCES: tuple[tuple[str, str], ...] = (
    ("train", "seed"),
    ("train", "objects"),
    ("train", "episodes"),
    ("train", "demo_episodes"),
    ("rewards", "lost_fails"),
)
"""(section, field) of a --from run's config that the log notes when it differs."""
LOG_FRACTION = 10
"""Training progress is logged about this many times per run."""
POLL_S = 0.2
"""How often the parent collects progress lines from parallel training processes, seconds."""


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
        hits = [v for v, c in wanted.items() if signature(c, keys) == signature(stored, keys)]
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
    threads = max(1, usable_cpus() // workers)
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
        categories: evaluation categories (default gsctl.core.config.CATEGORIES).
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

    runs = {item.variant: item.run_dir for item in learned}
    curves = write_curves(out, runs)
    training = training_rows(curves, runs)
    write_training(out, training)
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

    write_table(out, table_rows)
    atomic_write_text(out / "compare.json", json.dumps(settings, indent=2) + "\n")
    return results_table(
        summaries,
        chosen,
        f"success rate / grasp success ({config.preset}, {eval_episodes} "
        f"episode{'s' if eval_episodes != 1 else ''} per density)",
    )
