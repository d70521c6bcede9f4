"""An evaluation's folder: its files, an interrupted evaluation continued, and a finished
one kept.

`run_evaluation` writes episodes.csv, summary.csv, steps.csv and run.json (docs/formats.md).
While it plays, the folder holds what it plays (UNFINISHED) and the rows of every finished
episode, so that the same command started again plays only the episodes still missing.
`kept_summary` and `stored_rows` read a finished folder back when it holds exactly the
episodes an evaluation would play, the way it would play them (what `gsctl compare` keeps).
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

from gsctl.agents.rules import parse_rules
from gsctl.core.config import ConfigError
from gsctl.core.errors import GsctlError
from gsctl.core.results import (
    CsvLog,
    atomic_write_text,
    read_csv,
    read_run_json,
    write_csv,
    write_run_json,
)
from gsctl.core.schemas import EVAL_EPISODE_COLUMNS, EVAL_STEP_COLUMNS, SUMMARY_COLUMNS
from gsctl.eval.evaluation import (
    EpisodeJob,
    EvaluationError,
    PolicySpec,
    evaluate,
    policy_rules,
    summarize,
)
from gsctl.loop.rollout import EpisodeHook, rates

UNFINISHED = "unfinished.json"
"""In an evaluation folder: what the evaluation in progress plays (`run_stamp`, the jobs,
the checkpoint's digest); removed once its files are written."""
UNFINISHED_EPISODES = "episodes.unfinished.csv"
"""In an evaluation folder: the rows of the episodes finished so far, in finishing order."""
UNFINISHED_STEPS = "steps.unfinished.csv"
"""In an evaluation folder: the steps.csv rows of those episodes."""


def _job_key(category: str, scenario: str, episode: Any, seed: Any) -> tuple[str, str, int, int]:
    return category, scenario, int(episode), int(seed)


def _key_of_job(job: EpisodeJob) -> tuple[str, str, int, int]:
    return _job_key(job.category, Path(job.scenario).stem if job.scenario else "", job.episode,
                    job.seed)  # fmt: skip


def _key_of_row(row: Mapping[str, Any]) -> tuple[str, str, int, int]:
    return _job_key(row["category"], row["scenario"], row["episode"], row["seed"])


def _digest(path: str) -> str:
    if not path:
        return ""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _unfinished_stamp(
    spec: PolicySpec, jobs: Sequence[EpisodeJob], stamp: Mapping[str, Any]
) -> dict[str, Any]:
    """What an evaluation in progress is: its run.json keys, protocol, every episode and
    seed, and the checkpoint file's SHA-256 (a file trained further under the same name is
    another policy)."""
    return {
        **stamp,
        "protocol": {k: v for k, v in asdict(spec.config.eval).items() if k not in ("episodes",)},
        "checkpoint_sha256": _digest(spec.checkpoint),
        "jobs": [list(_key_of_job(job)) for job in jobs],
    }


def unfinished_rows(
    out: Path, spec: PolicySpec, jobs: Sequence[EpisodeJob], stamp: Mapping[str, Any]
) -> dict[tuple[str, str, int, int], dict[str, Any]]:
    """The finished episodes of an interrupted evaluation in `out` that this one continues.

    Returns:
        Episode key (category, scenario, episode, seed) -> its row, typed as `evaluate`
        makes it, with its "steps"; empty when `out` holds no unfinished evaluation.

    Raises:
        EvaluationError: `out` holds an unfinished evaluation made with other settings
            (the message names the keys that differ).
    """
    path = Path(out) / UNFINISHED
    if not path.is_file():
        return {}
    wanted = json.loads(json.dumps(_unfinished_stamp(spec, jobs, stamp)))
    try:
        found = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError):
        found = {}
    if found != wanted:
        keys = sorted(k for k in {*wanted, *found} if found.get(k) != wanted.get(k))
        raise EvaluationError(
            f"--out {out}: holds an unfinished evaluation made with other settings "
            f"({', '.join(keys) or path.name}); continue it with its own command, or choose "
            "another --out"
        )
    rows: dict[tuple[str, str, int, int], dict[str, Any]] = {}
    episodes_path = Path(out) / UNFINISHED_EPISODES
    if episodes_path.is_file():
        for raw in read_csv(episodes_path):
            try:
                row = _typed_row(raw)
            except (KeyError, ValueError):
                continue  # a row cut short by the kill
            rows[_key_of_row(row)] = {**row, "steps": []}
    steps_path = Path(out) / UNFINISHED_STEPS
    if steps_path.is_file():
        for step in read_csv(steps_path):
            key = _job_key(step["category"], step["scenario"], step["episode"], step["seed"])
            if key in rows:
                rows[key]["steps"].append(step)
    return rows


def run_evaluation(
    spec: PolicySpec,
    jobs: Sequence[EpisodeJob],
    categories: Sequence[str],
    out: Path,
    command: str,
    workers: int = 1,
    hook: EpisodeHook | None = None,
    progress: Callable[[dict[str, Any]], None] | None = None,
    address: str | None = None,
    extra: Mapping[str, Any] | None = None,
) -> list[dict[str, Any]]:
    """Evaluate, then write episodes.csv, summary.csv, steps.csv and run.json into `out`.

    While it runs, `out` holds UNFINISHED (what it plays) and the rows of every finished
    episode (UNFINISHED_EPISODES, UNFINISHED_STEPS, one flushed row at a time). Started
    again on that folder with the same policy, episodes and settings, it plays only the
    episodes not finished yet, so the files it ends with hold the same rows as an
    evaluation never interrupted (but for `wall_s`); with other settings it stops with
    an EvaluationError before playing anything.

    Args:
        spec: the policy.
        jobs: the episodes (`plan_jobs`).
        categories: summary rows, in order.
        out: output folder.
        command: the command line, recorded in run.json.
        workers: parallel episode processes (`evaluate`).
        hook: watches the first episode (in-process only).
        progress: called with each finished episode's row.
        address: the Ray cluster of the workers (None: a local instance).
        extra: further keys for run.json (what `kept_summary` compares besides the rest).

    Returns:
        The summary rows.

    Raises:
        EvaluationError: `out` holds an unfinished evaluation of other settings.
    """
    out = Path(out)
    stamp = run_stamp(spec, jobs, extra or {})
    done = unfinished_rows(out, spec, jobs, stamp)
    # A run.json left from an earlier evaluation must not vouch for the new rows.
    (out / "run.json").unlink(missing_ok=True)
    if not done:
        for name in (UNFINISHED_EPISODES, UNFINISHED_STEPS):
            (out / name).unlink(missing_ok=True)
        atomic_write_text(
            out / UNFINISHED, json.dumps(_unfinished_stamp(spec, jobs, stamp), indent=2) + "\n"
        )
    todo = [job for job in jobs if _key_of_job(job) not in done]

    def key_in_done(row: Mapping[str, str]) -> bool:
        return _job_key(row["category"], row["scenario"], row["episode"], row["seed"]) in done

    with (
        CsvLog(out / UNFINISHED_STEPS, EVAL_STEP_COLUMNS, keep=key_in_done) as steps_log,
        CsvLog(out / UNFINISHED_EPISODES, EVAL_EPISODE_COLUMNS, keep=key_in_done) as episodes_log,
    ):

        def finished(row: dict[str, Any]) -> None:
            # Its steps first: an episode row in the log vouches for all of its steps.
            for step in row.get("steps", ()):
                steps_log.write(step)
            episodes_log.write(row)
            if progress is not None:
                progress(row)

        played = evaluate(spec, todo, workers, hook if not done else None, finished, address)
    by_key = {**done, **{_key_of_row(row): row for row in played}}
    rows = [by_key[_key_of_job(job)] for job in jobs]
    summary = write_results(out, rows, categories)
    protocol = {k: v for k, v in asdict(spec.config.eval).items() if k not in ("episodes", "seed")}
    write_run_json(out, command=command, protocol=protocol, **stamp)
    for name in (UNFINISHED_EPISODES, UNFINISHED_STEPS, UNFINISHED):
        (out / name).unlink(missing_ok=True)
    return summary


def run_stamp(
    spec: PolicySpec, jobs: Sequence[EpisodeJob], extra: Mapping[str, Any]
) -> dict[str, Any]:
    """The run.json keys that say which episodes were played, and how (`stored_rows`)."""
    return {
        "policy": spec.kind,
        "checkpoint": spec.checkpoint,
        "rules": policy_rules(spec),
        "feed": spec.config.sim.feed,
        "settings": list(spec.settings),
        "episodes": len(jobs),
        "first_seed": jobs[0].seed if jobs else None,
        "extra": dict(extra),
    }


def kept_summary(
    out: Path,
    spec: PolicySpec,
    jobs: Sequence[EpisodeJob],
    categories: Sequence[str],
    extra: Mapping[str, Any],
) -> list[dict[str, Any]] | None:
    """The summary rows of the evaluation already in `out`, when `run_evaluation(spec, jobs,
    ..., extra=extra)` would play the same episodes the same way (`stored_rows`); else None."""
    rows = stored_rows(out, run_stamp(spec, jobs, extra), jobs)
    return None if rows is None else summarize(rows, categories)


def stored_rows(
    out: Path, stamp: Mapping[str, Any], jobs: Sequence[EpisodeJob]
) -> list[dict[str, Any]] | None:
    """The episode rows already in `out`, when they are exactly `jobs` made as `stamp` says.

    Args:
        out: an evaluation folder.
        stamp: the run.json keys of the evaluation wanted (`run_stamp`).
        jobs: the episodes wanted.

    Returns:
        The rows, typed as `evaluate` returns them, or None when the folder lacks a
        run.json or an episodes.csv, or either differs (another policy, checkpoint, rule
        set, feed, extra key, or other episodes and seeds).
    """
    try:
        info = read_run_json(out)
        rows = read_csv(Path(out) / "episodes.csv")
    except (GsctlError, OSError):
        return None
    # A folder of 0.2.0 names its rule set as then written (`gsctl`, `guard`): compared in
    # the canonical form, the rules with their values.
    try:
        info = {**info, "rules": parse_rules(str(info.get("rules", ""))).spec}
    except ConfigError:
        return None
    # The episodes and their seeds are compared with episodes.csv below, the rest here.
    wanted = {key: stamp[key] for key in ("policy", "checkpoint", "rules", "feed")}
    if info.get("settings", []) != stamp.get("settings", []):
        return None
    if any(info.get(key) != value for key, value in {**wanted, **stamp["extra"]}.items()):
        return None
    planned = [(j.category, Path(j.scenario).stem if j.scenario else "", j.episode, j.seed)
               for j in jobs]  # fmt: skip
    try:
        typed = [_typed_row(row) for row in rows]
    except (KeyError, ValueError):
        return None
    found = [(r["category"], r["scenario"], r["episode"], r["seed"]) for r in typed]
    return typed if found == planned else None


_INT_COLUMNS = ("episode", "seed", "objects", "placed", "actions", "grasps", "grasp_successes",
                "slides", "slide_changes", "removed")  # fmt: skip
_FLOAT_COLUMNS = ("success_rate", "grasp_success", "wall_s", "action_efficiency")


def _typed_row(row: Mapping[str, str]) -> dict[str, Any]:
    """An episodes.csv row with its numbers as `evaluate_episode` made them (empty: NaN).

    The rates are recomputed from the counts (`episode_metrics`), so they are the very
    floats an evaluation computes, not their 6-digit CSV form.
    """
    typed: dict[str, Any] = dict(row)
    for key in _INT_COLUMNS:
        typed[key] = int(row[key])
    for key in _FLOAT_COLUMNS:
        typed[key] = math.nan if row[key] == "" else float(row[key])
    typed["completed"] = row["completed"] == "1"
    counts = ("objects", "placed", "actions", "grasps", "grasp_successes", "completed")
    typed.update(rates(*(typed[key] for key in counts)))
    return typed


def write_results(
    out: Path, rows: Sequence[dict[str, Any]], categories: Sequence[str]
) -> list[dict[str, Any]]:
    """Write out/episodes.csv, out/summary.csv and, for rows that carry their steps,
    out/steps.csv (each atomically); returns the summary rows."""
    summary = summarize(rows, categories)
    steps = [step for row in rows for step in row.get("steps", ())]
    if steps:
        write_csv(Path(out) / "steps.csv", EVAL_STEP_COLUMNS, steps)
    write_csv(Path(out) / "episodes.csv", EVAL_EPISODE_COLUMNS, rows)
    write_csv(Path(out) / "summary.csv", SUMMARY_COLUMNS, summary)
    return summary
