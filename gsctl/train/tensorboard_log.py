"""TensorBoard scalars of a training run, written beside its CSV logs (run_dir/tb/).

The CSV files stay the record (docs/formats.md); this is a view of the same rows for
`tensorboard --logdir runs/`. It needs the `tensorboard` package (`pip install -e
".[tb]"`); without it `open_tensorboard` returns None and training logs its CSVs only.

Every scalar's step is the episode index. Tags (one point per episode):
    episode/success_rate        placed / actions (episodes.csv success_rate)
    episode/grasp_success       grasps that lifted an object / grasps (episodes with a
                                grasp only)
    episode/objects_placed      objects placed in the basket
    train/epsilon               exploration probability of the episode
    train/loss_mean             mean learner loss over the episode's updates
    train/updates_per_s         learner updates since the previous episode was logged,
                                divided by the wall seconds since then (the first episode:
                                since the log was opened)
    q/grasp_chosen_mean         mean steps.csv q_value of the episode's grasps: the value
                                at the executed grasp, which is the maximum over all
                                grasp maps (rotations x pixels) of its state, since the
                                training policy acts at the argmax of the kind it picks
                                (the baseline's: its predicted probability of success)
    q/slide_chosen_mean         the same over the episode's left and right slides
With actors (train.actors > 0) also:
    actors/actions_per_s        actions of the episode / the wall seconds of the actor
                                that played it (one actor's speed)
    actors/weight_lag_updates   mean over the episode's actions of the learner's update
                                count after training on the action (steps.csv iteration)
                                minus that of the weights that chose it (weights_version)
A value that is undefined for an episode (no grasp, no update) is not written.
"""

from __future__ import annotations

import importlib.util
import math
import time
from pathlib import Path
from typing import Any, Protocol

TB_FOLDER = "tb"
"""Subfolder of the run folder that holds the event files."""
TENSORBOARD_OFF = (
    'TensorBoard logging is off (the tensorboard package is not installed); pip install -e ".[tb]"'
    " turns it on"
)
"""The line training prints once when TensorBoard cannot be written."""


class LogView(Protocol):
    """Something that sees every row the training loop logs (TensorBoardLog)."""

    def step(self, row: dict[str, Any]) -> None:
        """A steps.csv row, as written."""
        ...

    def episode(self, row: dict[str, Any]) -> None:
        """An episodes.csv row, as written, after the episode's steps."""
        ...

    def close(self) -> None:
        """The run is over (finished or stopped)."""
        ...


def tensorboard_available() -> bool:
    """Whether the tensorboard package that torch's SummaryWriter needs is installed."""
    return importlib.util.find_spec("tensorboard") is not None


def _mean(values: list[float]) -> float:
    finite = [v for v in values if not math.isnan(v)]
    return sum(finite) / len(finite) if finite else math.nan


def _number(value: Any) -> float:
    try:
        return float(value)
    except (TypeError, ValueError):
        return math.nan


class TensorBoardLog:
    """Writes the scalars of the module docstring into `folder`.

    Args:
        folder: the event-file folder (run_dir/tb).
        first_episode: the episode the run continues from; events at this step or later
            from an earlier, stopped process are dropped (a resumed run replays that
            episode), so curves have no duplicates.
        first_iteration: the learner's update count when the run (re)starts here.
    """

    def __init__(self, folder: Path, first_episode: int = 0, first_iteration: int = 0) -> None:
        from torch.utils.tensorboard import SummaryWriter

        purge = first_episode if first_episode > 0 else None
        self.writer = SummaryWriter(log_dir=str(folder), purge_step=purge)
        self._q: dict[str, list[float]] = {"grasp": [], "slide": []}
        self._lags: list[float] = []
        self._clock = time.perf_counter()
        self._iterations = first_iteration

    def _scalar(self, tag: str, value: Any, episode: int) -> None:
        number = _number(value)
        if not math.isnan(number):
            self.writer.add_scalar(tag, number, episode)

    def step(self, row: dict[str, Any]) -> None:
        """Keep the step's q_value under its action kind for the episode's means."""
        kind = "grasp" if row["action"] == "grasp" else "slide"
        self._q[kind].append(_number(row["q_value"]))
        if row.get("actor", "") != "":
            self._lags.append(int(row["iteration"]) - int(row["weights_version"]))

    def episode(self, row: dict[str, Any]) -> None:
        """Write the episode's scalars and flush them (a live TensorBoard sees them)."""
        episode = int(row["episode"])
        now = time.perf_counter()
        iterations = int(row["iterations"])
        before, seconds = self._iterations, now - self._clock
        self._scalar("episode/success_rate", row["success_rate"], episode)
        self._scalar("episode/grasp_success", row["grasp_success"], episode)
        self._scalar("episode/objects_placed", row["placed"], episode)
        self._scalar("train/epsilon", row["epsilon"], episode)
        self._scalar("train/loss_mean", row["loss_mean"], episode)
        if seconds > 0 and iterations > before:
            self._scalar("train/updates_per_s", (iterations - before) / seconds, episode)
        self._scalar("q/grasp_chosen_mean", _mean(self._q["grasp"]), episode)
        self._scalar("q/slide_chosen_mean", _mean(self._q["slide"]), episode)
        if row.get("actor", "") != "":
            wall = _number(row["wall_s"])
            if wall > 0:
                self._scalar("actors/actions_per_s", int(row["actions"]) / wall, episode)
            self._scalar("actors/weight_lag_updates", _mean(self._lags), episode)
        self.writer.flush()
        self._q = {"grasp": [], "slide": []}
        self._lags = []
        self._clock = now
        # With actors an episode logged late can end before the one logged just ahead.
        self._iterations = max(self._iterations, iterations)

    def close(self) -> None:
        """Flush and close the event file."""
        self.writer.close()


def open_tensorboard(
    run_dir: Path, first_episode: int = 0, first_iteration: int = 0
) -> TensorBoardLog | None:
    """A TensorBoardLog in run_dir/tb (see TensorBoardLog for the arguments), or None when
    tensorboard is not installed."""
    if not tensorboard_available():
        return None
    try:
        return TensorBoardLog(Path(run_dir) / TB_FOLDER, first_episode, first_iteration)
    except ImportError:  # a tensorboard too old or broken for torch's writer
        return None
