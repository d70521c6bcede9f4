"""A training run's folder: what it holds, and how it stays consistent when a run stops.

A run folder holds:
    config.json        the run's full Config;
    steps.csv          one row per action (gsctl.core.schemas.TRAIN_STEP_COLUMNS);
    episodes.csv       one row per episode (gsctl.core.schemas.TRAIN_EPISODE_COLUMNS);
    checkpoints/latest.pt    weights, optimizer, counters and RNG states after the
                       last finished episode (written every episode);
    checkpoints/replay/      the replay memory matching latest.pt (gsctl.train.replay_files:
                       index.json, the memory less its transitions, and items-*.npz, each
                       save writing the episode's new transitions only; index.prev.json
                       is the one before, for a kill between index.json and latest.pt);
    checkpoints/episode_NNNNN.pt   numbered weights every `checkpoint_every` episodes;
    demo.csv           one row per demonstration episode (DEMO_COLUMNS), with
                       `train.demo_episodes` only.

An episode's rows and the checkpoint that counts it are written together, inside
`deferred_interrupts` (gsctl.train.training), so a stop never leaves a row that no
checkpoint counts.
"""

from __future__ import annotations

import json
import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from datetime import datetime
from pathlib import Path

from gsctl.core.config import Config
from gsctl.core.errors import GsctlError


class TrainingError(GsctlError):
    """Bad training input (foreign or empty run folder, missing file); the message names it."""


def default_run_dir(config: Config, root: Path = Path("runs")) -> Path:
    """runs/<method>-<preset>-<seed>-<YYYYmmdd-HHMMSS>."""
    stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
    return root / f"{config.train.method}-{config.preset}-{config.train.seed}-{stamp}"


@contextmanager
def deferred_interrupts() -> Iterator[None]:
    """Hold Ctrl-C and SIGTERM until the block ends, then stop as they would have.

    An episode's log row and the checkpoint that counts it are written together, so a
    stop never leaves a row that no checkpoint counts. Outside the main thread, where
    no handler can be set, the block runs unguarded.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    held: list[int] = []
    # A handler that Python did not install reads as None and cannot be put back: leave it.
    signals = [sig for sig in (signal.SIGINT, signal.SIGTERM) if signal.getsignal(sig) is not None]
    handlers = {
        sig: signal.signal(sig, lambda signum, frame: held.append(signum)) for sig in signals
    }
    try:
        yield
    finally:
        for sig, handler in handlers.items():
            signal.signal(sig, handler)
    if held:
        signal.raise_signal(held[0])  # now handled by the handler it was meant for


def stored_actors(run_dir: Path) -> int:
    """`train.actors` in a run folder's config.json; 0 when there is none to read."""
    try:
        value = json.loads((Path(run_dir) / "config.json").read_text())["train"]["actors"]
    except (OSError, ValueError, KeyError, TypeError):
        return 0
    return value if isinstance(value, int) else 0


def stored_preset(run_dir: Path) -> str | None:
    """The preset name in a run folder's config.json; None when there is none to read."""
    try:
        value = json.loads((Path(run_dir) / "config.json").read_text()).get("preset")
    except (OSError, ValueError, AttributeError):
        return None
    return value if isinstance(value, str) else None
