"""Checkpoint files: the payload, loading a policy from one, and shipping a run.

A checkpoint is a `torch.save`d dict (docs/formats.md):
    format      "gsctl-checkpoint";
    version     CHECKPOINT_VERSION;
    config      the run's Config (`Config.to_dict`), evaluation rules included;
    model       the Q-network's state dict;
    learner     optimizer, counters and random streams (training checkpoints only);
    progress    episode, iteration, wall_s (and, in training checkpoints, the random
                states and the running history).
A shipped checkpoint (`ship_checkpoint`) keeps format, version, config, model and the
three progress counters, and has a training card (the same name with .json) beside it.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import torch

from gsctl.agents.rules import parse_rules
from gsctl.core.config import Config, ConfigError
from gsctl.core.errors import GsctlError
from gsctl.core.hosts import machine_card
from gsctl.core.results import atomic_write_text, atomic_write_with, read_csv, read_run_json
from gsctl.model.qnet import QNetwork

CHECKPOINT_FORMAT = "gsctl-checkpoint"
"""Value of the `format` key of every gsctl checkpoint."""
CHECKPOINT_VERSION = 1
"""Checkpoint layout version; bumped when the layout changes incompatibly."""
# The repository holds the shipped policies beside the gsctl package.
DEFAULT_CHECKPOINT = Path(__file__).resolve().parents[2] / "checkpoints" / "gs-lite.pt"
"""The shipped lite G&S policy, used when a command is given no checkpoint."""
LAST_EPISODES = 100
"""Episodes averaged for a training card's final training success figures."""


class CheckpointError(GsctlError):
    """A checkpoint file that is missing, unreadable or not a usable gsctl checkpoint."""


def checkpoint_payload(
    config: Config,
    model_state: dict[str, Any],
    learner_state: dict[str, Any],
    progress: dict[str, Any],
) -> dict[str, Any]:
    """The dict saved as a checkpoint: format, config, weights, learner state, progress."""
    return {
        "format": CHECKPOINT_FORMAT,
        "version": CHECKPOINT_VERSION,
        "config": config.to_dict(),
        "model": model_state,
        "learner": learner_state,
        "progress": progress,
    }


def save_torch(obj: Any, path: Path, pickle_protocol: int = 2) -> None:
    """torch.save `obj` atomically (`pickle_protocol`: torch's default 2, or higher for
    files that are read without `weights_only`)."""
    atomic_write_with(path, lambda tmp: torch.save(obj, tmp, pickle_protocol=pickle_protocol))


def check_header(data: Any, path: Path, kind: str, format_name: str, version: int) -> None:
    """Check that a file's loaded content is a dict naming `format_name` and `version`.

    Raises:
        CheckpointError: another format, or another version of it.
    """
    if not isinstance(data, dict) or data.get("format") != format_name:
        raise CheckpointError(f"{path}: not a {kind} (no format '{format_name}')")
    if data.get("version") != version:
        raise CheckpointError(
            f"{path}: {kind} version {data.get('version')} is not supported (expected {version})"
        )


def load_checkpoint(path: Path, map_location: str = "cpu") -> dict[str, Any]:
    """Load and validate a gsctl checkpoint.

    Returns:
        The checkpoint dict with at least `format`, `version`, `config` and `model`.

    Raises:
        CheckpointError: missing file, unreadable file, or not a gsctl checkpoint.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: checkpoint file not found")
    try:
        # weights_only: a checkpoint is plain data; never run code from a downloaded file.
        data = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # any unpickling failure means the file is unusable
        raise CheckpointError(f"{path}: not a readable checkpoint ({type(exc).__name__})") from None
    check_header(data, path, "gsctl checkpoint", CHECKPOINT_FORMAT, CHECKPOINT_VERSION)
    for key in ("config", "model"):
        if key not in data:
            raise CheckpointError(f"{path}: checkpoint has no '{key}' entry")
    return data


def checkpoint_config(data: dict[str, Any], checkpoint: str | Path) -> Config:
    """The Config stored in a loaded checkpoint (fields added since it was saved take their
    defaults); a config that does not parse raises CheckpointError naming the file."""
    try:
        return Config.from_dict(data["config"], source=f"{checkpoint}: config")
    except ConfigError as exc:
        raise CheckpointError(str(exc)) from None


def load_learned(checkpoint: str | Path, device: str = "cpu") -> tuple[Config, QNetwork]:
    """Config and Q-network of a checkpoint, weights loaded, in eval mode."""
    data = load_checkpoint(Path(checkpoint), map_location=device)
    config = checkpoint_config(data, checkpoint)
    qnet = QNetwork(config.model, config.workspace.pixels)
    try:
        qnet.load_state_dict(data["model"])
    except RuntimeError as exc:
        first = str(exc).strip().splitlines()[0]
        raise CheckpointError(
            f"{checkpoint}: weights do not match the network its config describes ({first})"
        ) from None
    qnet.to(torch.device(device)).eval()
    return config, qnet


def ship_checkpoint(
    run_dir: Path,
    out: Path,
    results: Path | None = None,
    full: bool = False,
    rules: str | None = None,
) -> Path:
    """Write a deployable checkpoint of a run and its training card (`out` with .json).

    The shipped file keeps the config, the weights and the progress counters, but
    not the optimizer or replay memory (it is for evaluation, not for resuming),
    unless `full`: then it is the whole latest.pt, which a run folder holding the
    same config.json and logs resumes from (without its replay memory).

    Args:
        run_dir: a training run folder.
        out: the .pt file to write.
        results: optional evaluation folder (summary.csv and run.json) whose
            figures go into the card; it must have been measured with the rules the
            shipped policy carries.
        full: keep the learner state (optimizer, counters, random streams).
        rules: the evaluation rules the shipped policy carries (a gsctl.agents.rules
            spec; None keeps the run's).

    Returns:
        The card's path.

    Raises:
        CheckpointError: no usable latest.pt in the run folder.
        GsctlError: a results folder without its files or measured with other rules.
    """
    run_dir = Path(run_dir)
    chosen = parse_rules(rules, "--rules").spec if rules is not None else None
    evaluation: dict[str, Any] | None = None
    if results is not None:
        results = Path(results)
        if not (results / "summary.csv").is_file():
            raise GsctlError(
                f"--results: no summary.csv in {results} (expected an eval or test-clutter folder)"
            )
        evaluation = {"summary": read_csv(results / "summary.csv"), **read_run_json(results)}
    data = load_checkpoint(run_dir / "checkpoints" / "latest.pt")
    progress = data["progress"]
    # config.json is what a resume trains with (it may record fields the checkpoint predates).
    config_path = run_dir / "config.json"
    stored = json.loads(config_path.read_text()) if config_path.is_file() else data["config"]
    config = Config.from_dict(stored, source=str(config_path))
    shipped_config = checkpoint_config(data, run_dir / "checkpoints" / "latest.pt")
    if chosen is not None:
        config = config.with_overrides(eval={"rules": chosen})
        shipped_config = shipped_config.with_overrides(eval={"rules": chosen})
    shipped_rules = parse_rules(shipped_config.eval.rules, f"{run_dir}: eval.rules").spec
    if evaluation is not None:
        measured = parse_rules(evaluation["rules"], f"{results}/run.json: rules").spec
        if measured != shipped_rules:
            raise GsctlError(
                f"--results: {results} was measured with rules {parse_rules(measured).name}, "
                f"the shipped policy carries {parse_rules(shipped_rules).name} (see --rules)"
            )
        evaluation["rules"] = measured
    data["config"] = shipped_config.to_dict()
    if full:
        shipped = data
    else:
        shipped = {k: data[k] for k in ("format", "version", "config", "model")}
        shipped["progress"] = {k: progress[k] for k in ("episode", "iteration", "wall_s")}
    save_torch(shipped, Path(out))
    rows = read_csv(run_dir / "episodes.csv")[: int(progress["episode"])]
    last = rows[-LAST_EPISODES:]

    def mean(key: str) -> float | None:
        values = [float(r[key]) for r in last if r.get(key) not in ("", None)]
        return float(np.mean(values)) if values else None

    # The training process's machine and thread count, not this one's; a checkpoint that
    # did not record its machine gets this one, marked as such.
    machine = dict(progress["machine"]) if "machine" in progress else machine_card()
    machine.pop("torch_threads", None)
    if "machine" not in progress:
        machine["recorded"] = False
    if "torch_threads" in progress:
        machine["torch_threads"] = int(progress["torch_threads"])
    card: dict[str, Any] = {
        "checkpoint": Path(out).name,
        "preset": shipped_config.preset,
        "method": shipped_config.train.method,
        "seed": shipped_config.train.seed,
        "rules": shipped_rules,
        "episodes_trained": int(progress["episode"]),
        "iterations_trained": int(progress["iteration"]),
        "wall_clock_hours": round(float(progress["wall_s"]) / 3600.0, 3),
        "machine": machine,
        "final_training": {
            "episodes_averaged": len(last),
            "success_rate": mean("success_rate"),
            "grasp_success": mean("grasp_success"),
            "completion": mean("completed"),
        },
        "run_dir": str(run_dir),
        "config": config.to_dict(),
    }
    if progress.get("replay_restarts"):
        # Resumes that found no replay memory went on with an empty one (see Trainer).
        card["replay_restarted_at"] = [int(e) for e in progress["replay_restarts"]]
    if evaluation is not None:
        card["evaluation"] = evaluation
    card_path = Path(out).with_suffix(".json")
    atomic_write_text(card_path, json.dumps(card, indent=2) + "\n")
    return card_path
