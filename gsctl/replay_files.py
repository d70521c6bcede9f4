"""The replay memory on disk, written a little at a time.

A training run saves its replay memory after every episode beside latest.pt, so that a
killed run continues exactly. Rewriting the whole memory each time (131 MB for 2,000
lite transitions) took 8.5% of a sequential lite run's time, to store the 20-odd
transitions one episode adds. So the memory is split:

    checkpoints/replay.pt                       the memory less its transitions: capacity,
                                                alpha, eps, priorities, ring position, random
                                                state, `added` (transitions ever added) and
                                                `chunks`, the files that hold the transitions;
    checkpoints/replay/items-F-L-TOKEN.pt       transitions number F..L (in the order they
                                                were added), written once.

A save writes the transitions added since the last save as one new chunk, moves the
last replay.pt to replay.prev.pt, writes the new replay.pt (atomically) with a fresh
`token`, and deletes the chunks that neither file names (every transition in them
overwritten in the ring). The trainer then writes latest.pt with that token. A kill
between the two files leaves a replay.pt one save ahead of latest.pt; the load picks
the file whose token latest.pt names, so the pair always matches. Killed at any moment,
both files name complete chunks only. A replay.pt written before the split holds its
transitions itself and still loads; one written before the token is matched by episode.
"""

from __future__ import annotations

import os
import secrets
from pathlib import Path
from typing import Any

import torch

from gsctl.checkpoints import CheckpointError, save_torch

CHUNK_FOLDER = "replay"
"""Folder of the chunk files, inside a run's checkpoints/ folder."""

PREVIOUS_NAME = "replay.prev.pt"
"""The replay.pt before the last save, kept until the next one."""

_Chunk = tuple[int, int, str]
"""First and last transition number in a chunk, and its file name."""


def _numbers(state: dict[str, Any]) -> list[int]:
    """The number (order of addition) of the transition in each slot, slot by slot.

    The newest transition sits just before the ring position and is number added - 1.
    """
    capacity, position, added = int(state["capacity"]), int(state["position"]), int(state["added"])
    size = len(state["priorities"])
    return [added - 1 - ((position - 1 - slot) % capacity) for slot in range(size)]


class ReplayFiles:
    """replay.pt, the one before it and their chunk files in one run's checkpoints/ folder.

    Args:
        folder: the run's checkpoints/ folder.
    """

    def __init__(self, folder: Path) -> None:
        self.path = Path(folder) / "replay.pt"
        self.previous = Path(folder) / PREVIOUS_NAME
        self.chunk_folder = Path(folder) / CHUNK_FOLDER
        self._chunks: list[_Chunk] = []
        """The chunks of the last save or load by this object."""
        self._written = 0
        """Transitions numbered below this are in `_chunks`."""

    def save(self, episode: int, state: dict[str, Any]) -> str:
        """Write the memory of the latest.pt of `episode`.

        Args:
            episode: episodes finished, as in latest.pt's progress.
            state: `PrioritizedReplay.state_dict()` (items in slot order, with `added`).

        Returns:
            The new replay.pt's token, for latest.pt's `progress["replay_token"]`.
        """
        numbers = _numbers(state)
        added = int(state["added"])
        oldest = added - len(numbers)
        kept = self._chunks
        chunks = [c for c in kept if c[1] >= oldest]
        start = max(self._written, oldest)
        new = sorted((n, slot) for slot, n in enumerate(numbers) if n >= start)
        if new:
            name = f"items-{new[0][0]:09d}-{new[-1][0]:09d}-{secrets.token_hex(4)}.pt"
            items = [state["items"][slot] for _, slot in new]
            # Protocol 4 pickles numpy arrays in under half the time of torch's default 2.
            save_torch(items, self.chunk_folder / name, pickle_protocol=4)
            chunks.append((new[0][0], new[-1][0], name))
        meta = {key: value for key, value in state.items() if key != "items"}
        meta["chunks"] = [list(chunk) for chunk in chunks]
        token = secrets.token_hex(8)
        if self.path.is_file():
            os.replace(self.path, self.previous)  # latest.pt still names it
        data = {"episode": episode, "token": token, "replay": meta}
        save_torch(data, self.path, pickle_protocol=4)
        self._chunks, self._written = chunks, added
        named = {chunk[2] for chunk in chunks} | {chunk[2] for chunk in kept}
        for path in self.chunk_folder.glob("items-*.pt"):
            if path.name not in named:
                path.unlink(missing_ok=True)
        return token

    def load(self, episode: int, token: str | None = None) -> dict[str, Any] | None:
        """The memory that belongs to a latest.pt: `{"episode": N, "replay": state}` with
        the transitions back in `state["items"]`, or None without a replay.pt.

        Args:
            episode: latest.pt's `progress["episode"]`.
            token: latest.pt's `progress["replay_token"]` (None in a latest.pt written
                before the token: the file of the same episode is taken).

        Raises:
            CheckpointError: neither replay.pt nor replay.prev.pt belongs to that latest.pt,
                or a chunk that the file names is missing or holds other transitions than
                it says.
        """
        found = [path for path in (self.path, self.previous) if path.is_file()]
        if not found:
            return None
        for path in found:
            data = torch.load(path, map_location="cpu", weights_only=False)
            if token is not None and data.get("token") == token:
                break
            if token is None and data["episode"] == episode:
                break
        else:
            raise CheckpointError(
                f"{self.path}: not the replay memory of the latest.pt of episode {episode} "
                f"(delete {', '.join(str(p) for p in found)} to continue with an empty "
                "replay memory)"
            )
        if path == self.previous:
            os.replace(self.previous, self.path)  # the newer replay.pt was never committed
        state = data["replay"]
        if "chunks" not in state:
            return data  # written before the split: the transitions are inside
        by_number: dict[int, Any] = {}
        for first, last, name in state["chunks"]:
            chunk = self.chunk_folder / name
            try:
                items = torch.load(chunk, map_location="cpu", weights_only=False)
            except OSError:
                raise CheckpointError(
                    f"{chunk}: missing (named by {self.path}; delete {self.path} to continue "
                    "with an empty replay memory)"
                ) from None
            if len(items) != last - first + 1:
                raise CheckpointError(
                    f"{chunk}: {len(items)} transitions, {self.path} says {last - first + 1}"
                )
            by_number.update(zip(range(first, last + 1), items, strict=True))
        numbers = _numbers(state)
        missing = [n for n in numbers if n not in by_number]
        if missing:
            raise CheckpointError(f"{self.path}: no chunk holds transition {missing[0]}")
        state = dict(state)
        state["items"] = [by_number[n] for n in numbers]
        del state["chunks"]
        self._chunks = [(int(f), int(la), str(n)) for f, la, n in data["replay"]["chunks"]]
        self._written = int(state["added"])
        return {**data, "replay": state}
