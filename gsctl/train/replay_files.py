"""The replay memory on disk: plain data, written a little at a time.

A training run saves its replay memory after every episode beside latest.pt, so that a
killed run continues exactly. Rewriting the whole memory each time (131 MB for 2,000
lite transitions) took 8.5% of a sequential lite run's time, to store the 20-odd
transitions one episode adds. So the memory is split, in the run's checkpoints/replay/:

    index.json                  the memory less its transitions: capacity, alpha, eps,
                                priorities, stored-target labels and the updates that
                                computed them, ring position, random state, `added`
                                (transitions ever added), `chunks` (the files that hold
                                the transitions), and the `episode` and `token` of the
                                latest.pt it belongs to;
    index.prev.json             the index.json before the last save, kept until the next;
    items-F-L-TOKEN.npz         transitions number F..L (in the order they were added),
                                written once: each distinct state's heightmaps once, and
                                per transition the numbers of its two states.

Every file is plain data, JSON or numpy's .npz read with `allow_pickle=False`, so a run
folder from someone else cannot run code on `gsctl train --resume`.

A save writes the transitions added since the last save as one new chunk, moves the
last index.json to index.prev.json, writes the new index.json (atomically) with a fresh
`token`, and deletes the chunks that neither index names (every transition in them
overwritten in the ring). The trainer then writes latest.pt with that token. A kill
between the two files leaves an index.json one save ahead of latest.pt; the load picks
the index whose token latest.pt names, so the pair always matches. Killed at any
moment, both indexes name complete chunks only.

gsctl 0.2.0 and before pickled the memory with torch.save: checkpoints/replay.pt (with
`chunks` naming replay/items-F-L-TOKEN.pt, or, before 0.2.0, holding the transitions
itself) and replay.prev.pt. Such files are still read, by a reader of their pickle
opcodes that builds plain containers and numeric numpy arrays and refuses every other
object, calling nothing the file names (gsctl.train.legacy_replay); the next save writes
the memory in the format above, and the save after it, once latest.pt names the new
index, deletes the old files. A file written before the token is matched by episode.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import secrets
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from gsctl.agents.replay import HEIGHT_STORAGE_DTYPE
from gsctl.core.errors import one_line
from gsctl.core.results import atomic_write_text, atomic_write_with
from gsctl.train.checkpoints import CheckpointError, check_header
from gsctl.train.legacy_replay import check_item, check_legacy, read_legacy_file

CHUNK_FOLDER = "replay"
"""Folder of the replay files, inside a run's checkpoints/ folder."""

INDEX_NAME = "index.json"
"""The index of the memory, in CHUNK_FOLDER."""

PREVIOUS_NAME = "index.prev.json"
"""The index before the last save, kept until the next one, in CHUNK_FOLDER."""

REPLAY_FORMAT = "gsctl-replay"
"""Value of the `format` key of every index."""

REPLAY_VERSION = 1
"""Layout version of the index and its chunks; bumped when it changes incompatibly."""

LEGACY_NAME = "replay.pt"
"""The pickled memory of gsctl 0.2.0 and before, in checkpoints/."""

LEGACY_PREVIOUS_NAME = "replay.prev.pt"
"""The replay.pt before the last save of gsctl 0.2.0, in checkpoints/."""

CHUNK_ARRAYS = {
    "color": (np.uint8, 4),
    "height": (HEIGHT_STORAGE_DTYPE, 3),
    "state": (np.int32, 1),
    "next_state": (np.int32, 1),
    "action": (np.int64, 2),
    "reward": (np.float64, 1),
    "done": (np.bool_, 1),
    "success": (np.int8, 1),
}
"""The arrays of a chunk file, with their dtypes and dimensions: `color` (S, H, W, 3) and
`height` (S, H, W, metres) of the S distinct states, and per transition (n of them) the
index in those of its state (`state`) and next state (`next_state`), `action` (n, 4)
(kind, rotation, row, col), `reward`, `done`, and `success` (1 true, 0 false, -1 None)."""

_CHUNK_NAME = re.compile(r"items-(\d{9,})-(\d{9,})-[0-9a-f]{8}\.npz")
_LEGACY_CHUNK_NAME = re.compile(r"items-\d{9,}-\d{9,}-[0-9a-f]{8}\.pt")

_Chunk = tuple[int, int, str]
"""First and last transition number in a chunk, and its file name."""


def _numbers(state: dict[str, Any]) -> list[int]:
    """The number (order of addition) of the transition in each slot, slot by slot.

    The newest transition sits just before the ring position and is number added - 1.
    """
    capacity, position, added = int(state["capacity"]), int(state["position"]), int(state["added"])
    size = len(state["priorities"])
    return [added - 1 - ((position - 1 - slot) % capacity) for slot in range(size)]


def _chunk_arrays(items: list[dict[str, Any]]) -> dict[str, np.ndarray]:
    """The arrays of a chunk file (CHUNK_ARRAYS) for transitions in order of addition.

    Consecutive transitions share a state (s' of one is s of the next): each distinct state
    is stored once (the same arrays, or equal bytes), which halves the file.
    """
    colors: list[np.ndarray] = []
    heights: list[np.ndarray] = []
    seen: dict[bytes, list[int]] = {}
    by_identity: dict[tuple[int, int], int] = {}  # the memory's shared arrays: no hashing

    def state(color: Any, height: Any) -> int:
        identity = (id(color), id(height))
        if identity not in by_identity:
            by_identity[identity] = by_content(color, height)
        return by_identity[identity]

    def by_content(color: Any, height: Any) -> int:
        color = np.ascontiguousarray(color, dtype=np.uint8)
        height = np.ascontiguousarray(height, dtype=HEIGHT_STORAGE_DTYPE)
        digest = hashlib.blake2b(repr((color.shape, height.shape)).encode(), digest_size=16)
        digest.update(color.data)
        digest.update(height.data)
        key = digest.digest()
        for index in seen.get(key, []):
            if colors[index].tobytes() == color.tobytes() and (
                heights[index].tobytes() == height.tobytes()
            ):
                return index
        seen.setdefault(key, []).append(len(colors))
        colors.append(color)
        heights.append(height)
        return len(colors) - 1

    pairs = [
        (state(d["color"], d["height"]), state(d["next_color"], d["next_height"])) for d in items
    ]
    success = [-1 if d["success"] is None else int(bool(d["success"])) for d in items]
    return {
        "color": np.stack(colors),
        "height": np.stack(heights),
        "state": np.array([s for s, _ in pairs], dtype=np.int32),
        "next_state": np.array([s for _, s in pairs], dtype=np.int32),
        "action": np.array([[int(v) for v in d["action"]] for d in items], dtype=np.int64),
        "reward": np.array([float(d["reward"]) for d in items], dtype=np.float64),
        "done": np.array([bool(d["done"]) for d in items], dtype=np.bool_),
        "success": np.array(success, dtype=np.int8),
    }


def _write_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """Write arrays as an .npz that `np.load` reads, deflated at level 1: the heightmaps of a
    mostly empty work cell shrink about eighteen-fold, three times as fast as with
    `np.savez_compressed` (level 6), whose files are a third smaller."""
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=1) as archive:
        for name, array in arrays.items():
            with archive.open(f"{name}.npy", "w", force_zip64=True) as member:
                np.lib.format.write_array(member, array, allow_pickle=False)


def _write_chunk(path: Path, items: list[dict[str, Any]]) -> None:
    """Write transitions (state dict items, in order of addition) as a chunk file, atomically."""
    arrays = _chunk_arrays(items)
    atomic_write_with(path, lambda tmp: _write_npz(tmp, arrays))


def _read_chunk(
    path: Path, first: int, last: int, index: Path, empty_hint: str
) -> list[dict[str, Any]]:
    """The transitions numbered first..last that the chunk file at `path` holds.

    Raises:
        CheckpointError: the file is missing, not an .npz of plain arrays (object arrays are
            refused, never unpickled), or its arrays are not those CHUNK_ARRAYS describes.
    """
    try:
        npz = np.load(path, allow_pickle=False)
    except FileNotFoundError:
        raise CheckpointError(f"{path}: missing (named by {index}; {empty_hint})") from None
    except Exception as exc:  # any failure to read means the file is unusable
        raise CheckpointError(
            f"{path}: not a replay chunk (expected an .npz of plain arrays; {one_line(exc)})"
        ) from None
    if not isinstance(npz, np.lib.npyio.NpzFile):
        raise CheckpointError(f"{path}: not a replay chunk (expected an .npz, found one array)")
    try:
        with npz:
            if sorted(npz.files) != sorted(CHUNK_ARRAYS):
                raise CheckpointError(
                    f"{path}: not a replay chunk (arrays {sorted(npz.files)}, expected "
                    f"{sorted(CHUNK_ARRAYS)})"
                )
            arrays = {name: npz[name] for name in CHUNK_ARRAYS}
    except CheckpointError:
        raise
    except Exception as exc:  # object arrays (allow_pickle=False), a corrupt member
        raise CheckpointError(
            f"{path}: not a replay chunk (expected an .npz of plain arrays; {one_line(exc)})"
        ) from None
    count = last - first + 1
    _check_chunk(path, arrays, count)
    # One view per distinct state, shared by the transitions that share it.
    colors, heights = list(arrays["color"]), list(arrays["height"])
    items = []
    for i in range(count):
        s, n = int(arrays["state"][i]), int(arrays["next_state"][i])
        success = int(arrays["success"][i])
        items.append(
            {
                "color": colors[s],
                "height": heights[s],
                "action": tuple(int(v) for v in arrays["action"][i]),
                "reward": float(arrays["reward"][i]),
                "next_color": colors[n],
                "next_height": heights[n],
                "done": bool(arrays["done"][i]),
                "success": None if success < 0 else bool(success),
            }
        )
    return items


def _check_chunk(path: Path, arrays: dict[str, np.ndarray], count: int) -> None:
    """Refuse a chunk whose arrays do not have CHUNK_ARRAYS' dtypes and matching shapes."""
    for name, (dtype, ndim) in CHUNK_ARRAYS.items():
        array = arrays[name]
        if array.dtype != np.dtype(dtype) or array.ndim != ndim:
            raise CheckpointError(
                f"{path}: array {name!r} is {array.dtype} with {array.ndim} dimensions, "
                f"expected {np.dtype(dtype)} with {ndim}"
            )
    color, height = arrays["color"], arrays["height"]
    states = color.shape[0]
    if color.shape[3] != 3 or height.shape != color.shape[:3] or states == 0:
        raise CheckpointError(
            f"{path}: heightmaps of shapes {color.shape} and {height.shape}, expected "
            "(S, H, W, 3) and (S, H, W)"
        )
    per_transition = ("state", "next_state", "action", "reward", "done", "success")
    if any(arrays[name].shape[0] != count for name in per_transition):
        raise CheckpointError(f"{path}: not {count} transitions as its index says")
    if arrays["action"].shape[1] != 4:
        raise CheckpointError(f"{path}: actions of {arrays['action'].shape[1]} values, expected 4")
    for name in ("state", "next_state"):
        if count and (arrays[name].min() < 0 or arrays[name].max() >= states):
            raise CheckpointError(f"{path}: {name!r} out of range 0..{states - 1}")
    if count and not np.isin(arrays["success"], (-1, 0, 1)).all():
        raise CheckpointError(f"{path}: 'success' values other than -1, 0 and 1")


def _index_data(episode: int, token: str, state: dict[str, Any], chunks: list[_Chunk]) -> str:
    """The text of index.json for a memory less its transitions."""
    size = len(state["priorities"])
    labels = np.asarray(state.get("labels", np.full(size, np.nan)), dtype=np.float64)
    iterations = state.get("label_iterations", np.full(size, -1))
    data = {
        "format": REPLAY_FORMAT,
        "version": REPLAY_VERSION,
        "episode": int(episode),
        "token": token,
        "capacity": int(state["capacity"]),
        "alpha": float(state["alpha"]),
        "eps": float(state["eps"]),
        "position": int(state["position"]),
        "added": int(state["added"]),
        # JSON writes a float's shortest repr, which reads back bit for bit.
        "priorities": np.asarray(state["priorities"], dtype=np.float64).tolist(),
        # Stored-target labels, null where a transition has none.
        "labels": [None if np.isnan(v) else v for v in labels.tolist()],
        "label_iterations": np.asarray(iterations, dtype=np.int64).tolist(),
        "rng": state["rng"],
        "chunks": [[int(first), int(last), name] for first, last, name in chunks],
    }
    return json.dumps(data) + "\n"


def _read_index(path: Path) -> dict[str, Any]:
    """An index file, checked field by field; `priorities` as a float64 array.

    Raises:
        CheckpointError: not JSON, or not the fields and types an index has.
    """
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise CheckpointError(
            f"{path}: not a replay index (expected JSON; {one_line(exc)})"
        ) from None
    check_header(data, path, "replay index", REPLAY_FORMAT, REPLAY_VERSION)

    def field(key: str, check: Callable[[Any], bool], expected: str) -> Any:
        if key not in data or not check(data[key]):
            raise CheckpointError(f"{path}: field {key!r} is not {expected}")
        return data[key]

    def integer(value: Any) -> bool:
        return type(value) is int

    def number(value: Any) -> bool:
        return type(value) in (int, float)

    field("episode", integer, "an integer")
    field("token", lambda v: isinstance(v, str) and re.fullmatch("[0-9a-f]{16}", v), "a token")
    for key in ("capacity", "position", "added"):
        field(key, lambda v: integer(v) and v >= 0, "a non-negative integer")
    for key in ("alpha", "eps"):
        field(key, number, "a number")
    field("priorities", lambda v: isinstance(v, list) and all(map(number, v)), "a list of numbers")
    field("rng", lambda v: isinstance(v, dict), "a random state")
    size = len(data["priorities"])
    if "labels" in data:  # absent from indexes written before stored-target replay
        field(
            "labels",
            lambda v: isinstance(v, list) and len(v) == size
            and all(x is None or number(x) for x in v),
            f"a list of {size} numbers or nulls",
        )  # fmt: skip
        field(
            "label_iterations",
            lambda v: isinstance(v, list) and len(v) == size and all(map(integer, v)),
            f"a list of {size} integers",
        )
        data["labels"] = np.array(
            [np.nan if x is None else x for x in data["labels"]], dtype=np.float64
        )
        data["label_iterations"] = np.array(data["label_iterations"], dtype=np.int64)

    def chunk(value: Any) -> bool:
        if not (isinstance(value, list) and len(value) == 3 and isinstance(value[2], str)):
            return False
        match = _CHUNK_NAME.fullmatch(value[2])
        # The name is a file in the replay folder and says which transitions it holds.
        numbers = value[:2]
        return (
            bool(match)
            and all(type(v) is int for v in numbers)
            and [int(match[1]), int(match[2])] == numbers
            and numbers[0] <= numbers[1]
        )

    field("chunks", lambda v: isinstance(v, list) and all(map(chunk, v)), "a list of chunks")
    data["priorities"] = np.array(data["priorities"], dtype=np.float64)
    return data


def _check_memory(path: Path, state: dict[str, Any]) -> None:
    """Refuse a memory whose counters or random state cannot be those of a replay memory."""
    capacity, size = int(state["capacity"]), len(state["priorities"])
    if capacity < 1 or size > capacity or not 0 <= int(state["position"]) < capacity:
        raise CheckpointError(
            f"{path}: {size} transitions at position {state['position']} do not fit "
            f"capacity {capacity}"
        )
    if int(state["added"]) < size:
        raise CheckpointError(f"{path}: {state['added']} transitions added, {size} kept")
    try:
        np.random.default_rng().bit_generator.state = state["rng"]
    except Exception as exc:  # numpy checks the state's keys and values
        raise CheckpointError(
            f"{path}: 'rng' is not a numpy random state ({one_line(exc)})"
        ) from None


class ReplayFiles:
    """The replay files of one run's checkpoints/ folder: index.json, the one before it and
    their chunks in replay/, and the pickled replay.pt files of gsctl 0.2.0 they replace.

    Args:
        folder: the run's checkpoints/ folder.
    """

    def __init__(self, folder: Path) -> None:
        self.chunk_folder = Path(folder) / CHUNK_FOLDER
        self.path = self.chunk_folder / INDEX_NAME
        self.previous = self.chunk_folder / PREVIOUS_NAME
        self.legacy = Path(folder) / LEGACY_NAME
        self.legacy_previous = Path(folder) / LEGACY_PREVIOUS_NAME
        self._chunks: list[_Chunk] = []
        """The chunks of the last save or load by this object."""
        self._written = 0
        """Transitions numbered below this are in `_chunks`."""
        self._indexed = False
        """The memory of the last save or load by this object is index.json (not an old
        replay.pt, nor none)."""

    def save(self, episode: int, state: dict[str, Any]) -> str:
        """Write the memory of the latest.pt of `episode`.

        Args:
            episode: episodes finished, as in latest.pt's progress.
            state: `PrioritizedReplay.state_dict()` (items in slot order, with `added`).

        Returns:
            The new index.json's token, for latest.pt's `progress["replay_token"]`.
        """
        numbers = _numbers(state)
        added = int(state["added"])
        oldest = added - len(numbers)
        kept = self._chunks
        chunks = [c for c in kept if c[1] >= oldest]
        start = max(self._written, oldest)
        new = sorted((n, slot) for slot, n in enumerate(numbers) if n >= start)
        if new:
            name = f"items-{new[0][0]:09d}-{new[-1][0]:09d}-{secrets.token_hex(4)}.npz"
            _write_chunk(self.chunk_folder / name, [state["items"][slot] for _, slot in new])
            chunks.append((new[0][0], new[-1][0], name))
        token = secrets.token_hex(8)
        was_indexed = self._indexed
        if was_indexed and self.path.is_file():
            os.replace(self.path, self.previous)  # latest.pt still names it
        else:
            # latest.pt names an old replay.pt or no memory: an index here is that of a save
            # whose latest.pt was never written.
            self.previous.unlink(missing_ok=True)
        atomic_write_text(self.path, _index_data(episode, token, state, chunks))
        self._chunks, self._written, self._indexed = chunks, added, True
        named = {chunk[2] for chunk in chunks} | {chunk[2] for chunk in kept}
        for path in self.chunk_folder.glob("items-*.npz"):
            if path.name not in named:
                path.unlink(missing_ok=True)
        # Temporary files of writes that a kill interrupted (no other process writes here).
        for pattern in (".items-*", f".{INDEX_NAME}.*", f".{PREVIOUS_NAME}.*"):
            for path in self.chunk_folder.glob(pattern):
                path.unlink(missing_ok=True)
        if was_indexed:
            # latest.pt names an index now, and index.prev.json is the only one kept.
            self.legacy.unlink(missing_ok=True)
            self.legacy_previous.unlink(missing_ok=True)
            for path in self.chunk_folder.glob("items-*.pt"):
                path.unlink(missing_ok=True)
        return token

    def load(self, episode: int, token: str | None = None) -> dict[str, Any] | None:
        """The memory that belongs to a latest.pt: `{"episode": N, "token": T, "replay":
        state}` with the transitions in `state["items"]` (slot order), or None without any
        replay file.

        Args:
            episode: latest.pt's `progress["episode"]`.
            token: latest.pt's `progress["replay_token"]` (None in a latest.pt written
                before the token: the file of the same episode is taken).

        Raises:
            CheckpointError: no replay file belongs to that latest.pt, a file is not plain
                replay data (an old replay.pt that would run code, an .npz with object
                arrays), or a chunk that the index names is missing or holds other
                transitions than it says.
        """
        found = [
            path
            for path in (self.path, self.previous, self.legacy, self.legacy_previous)
            if path.is_file()
        ]
        if not found:
            return None
        empty_hint = self._empty_hint()
        for path in found:
            if path.suffix == ".json":
                data = _read_index(path)
                state = data
            else:
                data = read_legacy_file(path, empty_hint)
                state = check_legacy(path, data)
            if token is not None and data.get("token") == token:
                break
            if token is None and data["episode"] == episode:
                break
        else:
            raise CheckpointError(
                f"{found[0]}: not the replay memory of the latest.pt of episode {episode} "
                f"({empty_hint})"
            )
        _check_memory(path, state)
        numbers = _numbers(state)
        if path.suffix == ".json":
            chunks = [(int(f), int(la), str(n)) for f, la, n in state["chunks"]]
            by_number = self._read_chunks(path, chunks, empty_hint)
        else:
            chunks = []
            by_number = self._read_legacy_items(path, state, numbers, empty_hint)
        missing = [n for n in numbers if n not in by_number]
        if missing:
            raise CheckpointError(f"{path}: no chunk holds transition {missing[0]}")
        memory: dict[str, Any] = {key: int(state[key]) for key in ("capacity", "position", "added")}
        memory.update(alpha=float(state["alpha"]), eps=float(state["eps"]))
        memory["priorities"] = np.asarray(state["priorities"], dtype=np.float64)
        for key in ("labels", "label_iterations"):
            if key in state:
                memory[key] = state[key]
        memory["rng"] = state["rng"]
        memory["items"] = [by_number[n] for n in numbers]
        if path == self.previous:
            os.replace(self.previous, self.path)  # the newer index.json was never committed
        # After an old file, the next save writes every transition anew (its chunks are
        # pickles) and keeps the old files until latest.pt names the new index.
        self._chunks, self._indexed = chunks, path.suffix == ".json"
        self._written = int(state["added"]) if self._indexed else 0
        return {"episode": int(data["episode"]), "token": data.get("token"), "replay": memory}

    def _read_chunks(
        self, index: Path, chunks: list[_Chunk], empty_hint: str
    ) -> dict[int, dict[str, Any]]:
        """The transitions of an index's chunks, by number."""
        by_number: dict[int, dict[str, Any]] = {}
        for first, last, name in chunks:
            items = _read_chunk(self.chunk_folder / name, first, last, index, empty_hint)
            by_number.update(zip(range(first, last + 1), items, strict=True))
        return by_number

    def _read_legacy_items(
        self, path: Path, state: dict[str, Any], numbers: list[int], empty_hint: str
    ) -> dict[int, dict[str, Any]]:
        """The transitions of an old replay.pt, by number: from its chunk files, or from
        itself (before 0.2.0, in slot order)."""
        if "chunks" not in state:
            items = state["items"]
            if not isinstance(items, list) or len(items) != len(numbers):
                count = len(items) if isinstance(items, list) else "no list of"
                raise CheckpointError(f"{path}: {count} transitions, {len(numbers)} priorities")
            for item in items:
                check_item(path, item)
            return dict(zip(numbers, items, strict=True))
        by_number: dict[int, dict[str, Any]] = {}
        entries = state["chunks"]
        for entry in entries if isinstance(entries, list) else [None]:
            if not (
                isinstance(entry, list | tuple)
                and len(entry) == 3
                and all(isinstance(v, int) for v in entry[:2])
                and isinstance(entry[2], str)
                and _LEGACY_CHUNK_NAME.fullmatch(entry[2])
            ):
                raise CheckpointError(f"{path}: a chunk is not [first, last, name of a file]")
            first, last, name = entry
            chunk = self.chunk_folder / name
            if not chunk.is_file():
                raise CheckpointError(f"{chunk}: missing (named by {path}; {empty_hint})")
            items = read_legacy_file(chunk, empty_hint)
            if not isinstance(items, list) or len(items) != last - first + 1:
                count = len(items) if isinstance(items, list) else "no list of"
                raise CheckpointError(
                    f"{chunk}: {count} transitions, {path} says {last - first + 1}"
                )
            for item in items:
                check_item(chunk, item)
            by_number.update(zip(range(int(first), int(last) + 1), items, strict=True))
        return by_number

    def _empty_hint(self) -> str:
        """How to continue with an empty replay memory: the replay files to delete."""
        paths = [p for p in (self.chunk_folder, self.legacy, self.legacy_previous) if p.exists()]
        return f"delete {', '.join(str(p) for p in paths)} to continue with an empty replay memory"
