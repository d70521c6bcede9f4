"""The replay memory on disk: an index plus chunk files written once, plain data only, exact
round trips, the index that belongs to latest.pt after a kill at any moment, and the pickled
files of gsctl 0.2.0 read without running their code."""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import pathlib
import pickle
import pickletools
import types

import numpy as np
import pytest
import torch

from gsctl.agents.replay import PrioritizedReplay
from gsctl.core.actions import GRASP, LEFT_SLIDE, RIGHT_SLIDE, Action
from gsctl.core.errors import GsctlError
from gsctl.train import replay_files
from gsctl.train.checkpoints import CheckpointError
from gsctl.train.replay_files import (
    CHUNK_FOLDER,
    INDEX_NAME,
    LEGACY_NAME,
    LEGACY_PREVIOUS_NAME,
    PREVIOUS_NAME,
    ReplayFiles,
)


def _memory(transitions, capacity=8):
    replay = PrioritizedReplay(capacity=capacity, alpha=0.6, eps=1e-3, seed=3)
    for i, t in enumerate(transitions):
        # Every other transition keeps a stored-target label, the rest none.
        label = None if i % 2 else 0.25 * i - 0.5
        replay.add(t, priority=0.1 * (i + 1), label=label, iteration=3 * i)
    return replay


def _add(transitions, *memories):
    """Add each transition to every memory, in order."""
    for t in transitions:
        for memory in memories:
            memory.add(t)


def _restored(files, episode, token, seed=99, capacity=8):
    """The episode and memory that `files` loads for the latest.pt of (episode, token)."""
    data = files.load(episode, token)
    replay = PrioritizedReplay(capacity=capacity, alpha=0.6, eps=1e-3, seed=seed)
    replay.load_state_dict(data["replay"])
    return data["episode"], replay


def _loaded(folder, episode, token, capacity=8):
    return _restored(ReplayFiles(folder), episode, token, capacity=capacity)


def _chunk_ranges(folder):
    """The chunk files in `folder`, by the transition numbers they hold (token left off)."""
    return sorted(path.name[:25] for path in (folder / CHUNK_FOLDER).glob("items-*"))


def _same(a: PrioritizedReplay, b: PrioritizedReplay) -> None:
    """The two memories hold the same bits and draw the same batches from here on."""
    assert len(a) == len(b)
    assert (a.capacity, a.alpha, a.eps) == (b.capacity, b.alpha, b.eps)
    a_state, b_state = a.state_dict(), b.state_dict()
    for key in ("position", "added", "rng"):
        assert a_state[key] == b_state[key]
    np.testing.assert_array_equal(a_state["priorities"], b_state["priorities"])
    np.testing.assert_array_equal(a_state["labels"], b_state["labels"])  # NaN where none
    np.testing.assert_array_equal(a_state["label_iterations"], b_state["label_iterations"])
    for x, y in zip(a_state["items"], b_state["items"], strict=True):
        for key in ("color", "height", "next_color", "next_height"):
            assert x[key].dtype == y[key].dtype
            assert x[key].tobytes() == y[key].tobytes()
        for key in ("action", "reward", "done", "success"):
            assert x[key] == y[key]
            assert type(x[key]) is type(y[key])
    for _ in range(3):
        (i, _, w), (j, _, v) = a.sample(3, 0.4), b.sample(3, 0.4)
        np.testing.assert_array_equal(i, j)
        np.testing.assert_array_equal(w, v)


def _one_line_naming(exc: pytest.ExceptionInfo, path) -> None:
    """A user error of one line that names the file."""
    assert isinstance(exc.value, GsctlError)
    message = str(exc.value)
    assert "\n" not in message and str(path) in message, message


def _save_020(folder, episode, state, chunk_size, token="00000000000000a0"):
    """Write a memory as gsctl 0.2.0 did: its transitions, in order of addition, in pickled
    chunks of `chunk_size` (replay/items-F-L-TOKEN.pt), the rest in replay.pt (replay.pt of
    before moved to replay.prev.pt). Returns the token."""
    capacity, position, added = state["capacity"], state["position"], state["added"]
    size = len(state["items"])
    numbers = [added - 1 - ((position - 1 - slot) % capacity) for slot in range(size)]
    order = sorted(range(size), key=lambda slot: numbers[slot])
    chunks = []
    for start in range(0, size, chunk_size):
        slots = order[start : start + chunk_size]
        first, last = numbers[slots[0]], numbers[slots[-1]]
        name = f"items-{first:09d}-{last:09d}-{token[-8:]}.pt"
        (folder / CHUNK_FOLDER).mkdir(parents=True, exist_ok=True)
        items = [state["items"][slot] for slot in slots]
        torch.save(items, folder / CHUNK_FOLDER / name, pickle_protocol=4)
        chunks.append([first, last, name])
    meta = {key: value for key, value in state.items() if key != "items"}
    meta["chunks"] = chunks
    if (folder / LEGACY_NAME).is_file():
        os.replace(folder / LEGACY_NAME, folder / LEGACY_PREVIOUS_NAME)
    data = {"episode": episode, "token": token, "replay": meta}
    torch.save(data, folder / LEGACY_NAME, pickle_protocol=4)
    return token


def _varied(transitions):
    """The transitions with every kind of action, done and success value."""
    kinds = (GRASP, LEFT_SLIDE, RIGHT_SLIDE)
    success = (None, True, False)
    return [
        dataclasses.replace(
            t,
            action=Action(kinds[i % 3], i % 16, (3 * i) % 8, (5 * i) % 8),
            reward=[0.0, 1.0, -0.5, 0.1 + 1e-12 * i][i % 4],
            done=i % 5 == 4,
            success=success[i % 3],
        )
        for i, t in enumerate(transitions)
    ]


# The format and its round trip.


def test_each_save_writes_the_new_transitions_once_and_loads_exactly(tmp_path, transition_chain):
    transitions = transition_chain(19)
    files = ReplayFiles(tmp_path)
    replay = _memory(transitions[:5])
    files.save(1, replay.state_dict())
    # Past the capacity of 8 the ring wraps. A chunk goes once the ring has overwritten all
    # its transitions and index.prev.json no longer names it; one with some transitions
    # still in the ring stays.
    steps = [
        (2, transitions[5:11], ["items-000000000-000000004", "items-000000005-000000010"]),
        (3, transitions[11:17], [
            "items-000000000-000000004", "items-000000005-000000010", "items-000000011-000000016"
        ]),
        (4, transitions[17:19], [
            "items-000000005-000000010", "items-000000011-000000016", "items-000000017-000000018"
        ]),
    ]  # fmt: skip
    for number, added, chunks in steps:
        _add(added, replay)
        token = files.save(number, replay.state_dict())
        assert _chunk_ranges(tmp_path) == chunks
        episode, loaded = _loaded(tmp_path, number, token)
        assert episode == number
        _same(replay, loaded)


def test_a_memory_round_trips_bit_for_bit(tmp_path, transition_chain):
    transitions = _varied(transition_chain(14))
    replay = PrioritizedReplay(capacity=10, alpha=0.7, eps=1e-4, seed=11)
    for i, t in enumerate(transitions):
        replay.add(t, priority=None if i % 3 == 0 else np.pi * i / 7)
    replay.sample(3, 0.5)  # move the generator on before saving
    token = ReplayFiles(tmp_path).save(6, replay.state_dict())
    index = json.loads((tmp_path / CHUNK_FOLDER / INDEX_NAME).read_text())
    assert (index["episode"], index["token"], index["capacity"]) == (6, token, 10)
    (chunk,) = (tmp_path / CHUNK_FOLDER).glob("items-*.npz")
    with np.load(chunk, allow_pickle=False) as arrays:
        # The 10 transitions of a chain have 11 distinct states, each stored once.
        assert arrays["color"].shape == (11, 8, 8, 3)
        assert arrays["height"].dtype == np.float16
    episode, loaded = _restored(ReplayFiles(tmp_path), 6, token, seed=0, capacity=10)
    assert episode == 6
    _same(replay, loaded)
    # And both go on identically: updates, new transitions, draws.
    for step in range(4):
        (i, _, _), (j, _, _) = replay.sample(2, 0.6), loaded.sample(2, 0.6)
        np.testing.assert_array_equal(i, j)
        replay.update_priorities(i, [step, 2.0])
        loaded.update_priorities(j, [step, 2.0])
        _add(transitions[step : step + 1], replay, loaded)
    _same(replay, loaded)


def test_an_index_written_before_stored_labels_loads_with_none(tmp_path, transition_chain):
    replay = _memory(transition_chain(5))
    token = ReplayFiles(tmp_path).save(2, replay.state_dict())
    path = tmp_path / CHUNK_FOLDER / INDEX_NAME
    index = json.loads(path.read_text())
    assert index["labels"] == [-0.5, None, 0.0, None, 0.5]
    del index["labels"], index["label_iterations"]
    path.write_text(json.dumps(index))
    _, loaded = _loaded(tmp_path, 2, token)
    labels, iterations = loaded.labels(np.arange(5))
    assert np.isnan(labels).all() and (iterations == -1).all()
    np.testing.assert_array_equal(loaded.priorities, replay.priorities)


def test_a_resumed_run_goes_on_writing_only_its_new_transitions(tmp_path, transition_chain):
    transitions = transition_chain(12)
    replay = _memory(transitions[:6])
    token = ReplayFiles(tmp_path).save(1, replay.state_dict())
    files = ReplayFiles(tmp_path)  # a new process
    _, resumed = _restored(files, 1, token, seed=5)
    _add(transitions[6:9], resumed, replay)
    token = files.save(2, resumed.state_dict())
    assert _chunk_ranges(tmp_path) == ["items-000000000-000000005", "items-000000006-000000008"]
    _same(replay, _loaded(tmp_path, 2, token)[1])


def test_reading_the_new_format_unpickles_nothing(tmp_path, transition_chain, monkeypatch):
    replay = _memory(_varied(transition_chain(6)))
    token = ReplayFiles(tmp_path).save(1, replay.state_dict())
    real_load = np.load

    def plain_load(*args, **kwargs):
        assert kwargs.get("allow_pickle") is False
        return real_load(*args, **kwargs)

    def refused(*args, **kwargs):
        raise AssertionError("unpickled")

    with monkeypatch.context() as patch:
        patch.setattr(np, "load", plain_load)
        patch.setattr(torch, "load", refused)
        for name in ("load", "loads", "Unpickler"):
            patch.setattr(pickle, name, refused)
        patch.setattr(pickletools, "genops", refused)
        _same(replay, _loaded(tmp_path, 1, token)[1])


# Kills.


class _Killed(Exception):
    """Stands for a SIGKILL at one chosen point of a save."""


def _die_at(patch, step: int) -> None:
    """Make the `step`-th file operation of replay_files (a write, rename or deletion) the
    moment the process is killed: a write leaves half its temporary file behind."""
    count = [0]

    def now() -> bool:
        count[0] += 1
        return count[0] == step + 1

    real_with, real_text = replay_files.atomic_write_with, replay_files.atomic_write_text
    real_replace, real_unlink = os.replace, pathlib.Path.unlink

    def half(temporary, writer) -> None:
        writer(temporary)
        data = temporary.read_bytes()
        temporary.write_bytes(data[: len(data) // 2])
        raise _Killed

    def write_with(path, writer):
        if now():
            half(path.parent / f".{path.stem}.killed{path.suffix}", writer)
        real_with(path, writer)

    def write_text(path, text):
        if now():
            half(path.parent / f".{path.name}.killed.tmp", lambda tmp: tmp.write_text(text))
        real_text(path, text)

    def replace(source, target):
        if now():
            raise _Killed
        real_replace(source, target)

    def unlink(self, missing_ok=False):
        if now():
            raise _Killed
        real_unlink(self, missing_ok=missing_ok)

    patch.setattr(replay_files, "atomic_write_with", write_with)
    patch.setattr(replay_files, "atomic_write_text", write_text)
    patch.setattr(replay_files, "os", types.SimpleNamespace(replace=replace))
    patch.setattr(pathlib.Path, "unlink", unlink)


def _only_named_files(folder) -> None:
    """The replay folder holds its two indexes and the chunks they name, nothing else."""
    names = {INDEX_NAME, PREVIOUS_NAME}
    for index in names:
        names = names | {
            c[2] for c in json.loads((folder / CHUNK_FOLDER / index).read_text())["chunks"]
        }
    assert {path.name for path in (folder / CHUNK_FOLDER).iterdir()} == names


@pytest.mark.parametrize("step", range(8))
def test_a_save_killed_at_any_step_leaves_the_memory_of_latest_pt(
    tmp_path, transition_chain, monkeypatch, step
):
    transitions = transition_chain(18)
    replay = _memory(transitions[:4])
    files = ReplayFiles(tmp_path)
    files.save(1, replay.state_dict())
    for episode, added in ((2, transitions[4:8]), (3, transitions[8:12])):
        _add(added, replay)
        committed = files.save(episode, replay.state_dict())  # latest.pt names the last one
    before = _memory(transitions[:4])
    _add(transitions[4:12], before)
    # The next save wraps the ring past the first chunk, which no index names any more: its
    # steps are the new chunk, index.json to index.prev.json, the new index.json, and the
    # deletions.
    _add(transitions[12:14], replay)
    with monkeypatch.context() as patch:
        _die_at(patch, step)
        with contextlib.suppress(_Killed):  # else killed after the save, before latest.pt
            files.save(4, replay.state_dict())
    resumed = ReplayFiles(tmp_path)
    episode, memory = _restored(resumed, 3, committed)
    assert episode == 3
    _same(before, memory)
    # The resumed run plays episode 4 again and saves it whole, leftovers deleted.
    _add(transitions[12:18], memory, before)
    token = resumed.save(4, memory.state_dict())
    _same(before, _loaded(tmp_path, 4, token)[1])
    _only_named_files(tmp_path)
    assert _chunk_ranges(tmp_path)[0] == "items-000000004-000000007"


def test_a_stray_chunk_and_a_kill_between_the_two_indexes_are_harmless(tmp_path, transition_chain):
    replay = _memory(transition_chain(4))
    files = ReplayFiles(tmp_path)
    token = files.save(1, replay.state_dict())
    # What a kill between the chunk and index.json leaves: a chunk nobody names.
    stray = tmp_path / CHUNK_FOLDER / "items-000000004-000000006-deadbeef.npz"
    stray.write_bytes(b"half a chunk")
    _same(replay, _loaded(tmp_path, 1, token)[1])
    replay.add(transition_chain(5)[4])
    files.save(2, replay.state_dict())
    assert not stray.exists()
    # A kill after index.json went to index.prev.json and before the new one was written.
    token = files.save(3, replay.state_dict())
    os.replace(tmp_path / CHUNK_FOLDER / INDEX_NAME, tmp_path / CHUNK_FOLDER / PREVIOUS_NAME)
    _same(replay, _loaded(tmp_path, 3, token)[1])
    assert (tmp_path / CHUNK_FOLDER / INDEX_NAME).is_file()


def test_a_kill_between_the_index_and_latest_pt_resumes_with_the_memory_of_latest_pt(
    tmp_path, transition_chain
):
    transitions = transition_chain(10)
    replay = _memory(transitions[:4])
    files = ReplayFiles(tmp_path)
    committed = files.save(1, replay.state_dict())
    before = _memory(transitions[:4])
    _add(transitions[4:7], replay)
    files.save(2, replay.state_dict())  # killed here: latest.pt still names `committed`
    resumed = ReplayFiles(tmp_path)
    episode, memory = _restored(resumed, 1, committed)
    assert episode == 1
    _same(before, memory)
    # The resumed run plays episode 2 again; its save drops the abandoned one's chunk.
    _add(transitions[7:10], memory, before)
    token = resumed.save(2, memory.state_dict())
    assert _chunk_ranges(tmp_path) == ["items-000000000-000000003", "items-000000004-000000006"]
    _same(before, _loaded(tmp_path, 2, token)[1])


def test_an_index_of_another_latest_pt_is_refused_by_name(tmp_path, transition_chain):
    files = ReplayFiles(tmp_path)
    files.save(1, _memory(transition_chain(3)).state_dict())
    files.save(2, _memory(transition_chain(4)).state_dict())
    with pytest.raises(CheckpointError, match="index.json: not the replay memory of the latest.pt"):
        ReplayFiles(tmp_path).load(2, "0123456789abcdef")


def test_a_missing_chunk_is_named(tmp_path, transition_chain):
    token = ReplayFiles(tmp_path).save(1, _memory(transition_chain(3)).state_dict())
    (chunk,) = (tmp_path / CHUNK_FOLDER).glob("items-*")
    chunk.unlink()
    with pytest.raises(CheckpointError, match=f"{chunk.name}: missing") as exc:
        ReplayFiles(tmp_path).load(1, token)
    _one_line_naming(exc, chunk)


# Files that would run code, and damaged files.


class _Payload:
    """Unpickled, it makes the folder `marker`: the proof that a load ran a file's code."""

    def __init__(self, marker) -> None:
        self.marker = str(marker)

    def __reduce__(self):
        return (os.mkdir, (self.marker,))


@pytest.mark.parametrize("protocol", [2, 4])
@pytest.mark.parametrize("where", ["replay.pt", "chunk"])
def test_an_old_file_that_would_run_code_is_refused_without_running_it(
    tmp_path, transition_chain, protocol, where
):
    folder, marker = tmp_path / "checkpoints", tmp_path / "ran"
    folder.mkdir()
    state = _memory(transition_chain(6)).state_dict()
    token = _save_020(folder, 3, state, chunk_size=4)
    if where == "replay.pt":
        target = folder / LEGACY_NAME
        data = {"episode": 3, "token": token, "replay": {**state, "extra": _Payload(marker)}}
    else:
        (target, _) = sorted((folder / CHUNK_FOLDER).glob("items-*.pt"))
        payload = _Payload(marker)  # one object, unpickled once
        data = [{**item, "reward": payload} for item in state["items"][:4]]
    torch.save(data, target, pickle_protocol=protocol)
    # The file is live: an ordinary unpickling runs it.
    torch.load(target, weights_only=False)
    assert marker.is_dir()
    marker.rmdir()
    with pytest.raises(CheckpointError, match="refused") as exc:
        ReplayFiles(folder).load(3, token)
    _one_line_naming(exc, target)
    assert "posix.mkdir" in str(exc.value) or "os.mkdir" in str(exc.value)
    assert not marker.exists()


@pytest.mark.parametrize("protocol", [2, 4])
@pytest.mark.parametrize(
    "content, reason",
    [
        # Refused at its dtype, before the payload inside is reached.
        (lambda marker: np.array([_Payload(marker)], dtype=object), "dtype object"),
        (lambda marker: np.array([1, 2], dtype=object), "dtype object"),
        (lambda marker: np.array(["text"]), "dtype <u4"),
        (lambda marker: torch.zeros(3), "torch"),
        (lambda marker: {1, 2}, "set"),  # protocol 2 calls builtins.set, 4 has an opcode
    ],
    ids=["payload-array", "object-array", "string-array", "tensor", "set"],
)
def test_an_old_replay_pt_of_anything_but_numeric_arrays_and_plain_data_is_refused(
    tmp_path, transition_chain, protocol, content, reason
):
    folder, marker = tmp_path / "checkpoints", tmp_path / "ran"
    folder.mkdir()
    state = _memory(transition_chain(3)).state_dict()
    data = {"episode": 1, "replay": {**state, "extra": content(marker)}}
    torch.save(data, folder / LEGACY_NAME, pickle_protocol=protocol)
    with pytest.raises(CheckpointError, match="refused") as exc:
        ReplayFiles(folder).load(1, None)
    _one_line_naming(exc, folder / LEGACY_NAME)
    assert reason in str(exc.value).lower()
    assert not marker.exists()


@pytest.mark.parametrize(
    "write",
    [
        lambda data, path: path.write_bytes(pickle.dumps(data)),
        lambda data, path: torch.save(data, path, _use_new_zipfile_serialization=False),
        lambda data, path: path.write_bytes(b"PK\x03\x04 not a zip"),
    ],
    ids=["bare-pickle", "torch-legacy-format", "damaged-zip"],
)
def test_an_old_replay_pt_that_is_no_torch_archive_is_refused_by_name(
    tmp_path, transition_chain, write
):
    write(
        {"episode": 1, "replay": _memory(transition_chain(3)).state_dict()}, tmp_path / LEGACY_NAME
    )
    with pytest.raises(CheckpointError, match="not a replay file of gsctl 0.2.0") as exc:
        ReplayFiles(tmp_path).load(1, None)
    _one_line_naming(exc, tmp_path / LEGACY_NAME)


_CHUNK_OF_FLOATS = {name: np.zeros((4, 4)) for name in replay_files.CHUNK_ARRAYS}
"""A chunk's arrays, all float64."""


def _chunk_with(tmp_path, transition_chain, change):
    """A saved memory whose chunk `change(path)` rewrites; returns (token, chunk path)."""
    token = ReplayFiles(tmp_path).save(1, _memory(transition_chain(4)).state_dict())
    (chunk,) = (tmp_path / CHUNK_FOLDER).glob("items-*.npz")
    change(chunk)
    return token, chunk


def test_a_chunk_with_object_arrays_is_refused_without_running_it(tmp_path, transition_chain):
    marker = tmp_path / "ran"

    def objects(chunk):
        with np.load(chunk) as npz:
            arrays = dict(npz)
        arrays["reward"] = np.array([_Payload(marker)] * 4, dtype=object)
        with open(chunk, "wb") as handle:
            np.savez(handle, **arrays)  # pickles the object array

    token, chunk = _chunk_with(tmp_path, transition_chain, objects)
    with np.load(chunk, allow_pickle=True) as npz:
        npz["reward"]  # the file is live: unpickling it runs the payload
    assert marker.is_dir()
    marker.rmdir()
    with pytest.raises(CheckpointError, match="not a replay chunk") as exc:
        ReplayFiles(tmp_path).load(1, token)
    _one_line_naming(exc, chunk)
    assert not marker.exists()


def _rewritten(write):
    """A change of a chunk: `write(handle)` makes its new content."""

    def change(chunk):
        with open(chunk, "wb") as handle:
            write(handle)

    return change


@pytest.mark.parametrize(
    "damage",
    [
        lambda chunk: chunk.write_bytes(chunk.read_bytes()[: chunk.stat().st_size // 2]),
        _rewritten(lambda handle: torch.save([{"color": 1}], handle)),
        _rewritten(lambda handle: np.save(handle, np.zeros(3))),
        _rewritten(lambda handle: np.savez(handle, color=np.zeros((1, 8, 8, 3)))),
        _rewritten(lambda handle: np.savez(handle, **_CHUNK_OF_FLOATS)),
    ],
    ids=["truncated", "pickle", "npy", "other-arrays", "other-dtypes"],
)
def test_a_damaged_chunk_is_refused_by_name(tmp_path, transition_chain, damage):
    token, chunk = _chunk_with(tmp_path, transition_chain, damage)
    with pytest.raises(CheckpointError) as exc:
        ReplayFiles(tmp_path).load(1, token)
    _one_line_naming(exc, chunk)


@pytest.mark.parametrize(
    "change",
    [
        lambda index: "not json {",
        lambda index: {**index, "format": "other"},
        lambda index: {**index, "chunks": [[0, 3, "../../items-000000000-000000003-0.npz"]]},
        lambda index: {**index, "chunks": [[0, 2, index["chunks"][0][2]]]},
        lambda index: {**index, "rng": {"bit_generator": "PCG64"}},
        lambda index: {**index, "position": 9},
        lambda index: {**index, "priorities": ["1.0"] * 4},
    ],
    ids=["text", "format", "outside", "numbers", "rng", "position", "priorities"],
)
def test_a_damaged_index_is_refused_by_name(tmp_path, transition_chain, change):
    token = ReplayFiles(tmp_path).save(1, _memory(transition_chain(4)).state_dict())
    path = tmp_path / CHUNK_FOLDER / INDEX_NAME
    changed = change(json.loads(path.read_text()))
    path.write_text(changed if isinstance(changed, str) else json.dumps(changed))
    with pytest.raises(CheckpointError) as exc:
        ReplayFiles(tmp_path).load(1, token)
    _one_line_naming(exc, path)


# The files of gsctl 0.2.0.


def test_a_memory_of_gsctl_0_2_0_migrates_and_continues_identically(tmp_path, transition_chain):
    transitions = _varied(transition_chain(24))

    def at_episode_4() -> PrioritizedReplay:
        memory = _memory(transitions[:11])
        memory.sample(2, 0.4)
        return memory

    original = at_episode_4()
    _save_020(tmp_path, 4, original.state_dict(), chunk_size=3, token="00000000000000a4")
    # A 0.2.0 run killed between its replay.pt and latest.pt: latest.pt names replay.prev.pt.
    ahead = _memory(transitions[:12])
    _save_020(tmp_path, 5, ahead.state_dict(), chunk_size=3, token="00000000000000a5")
    files = ReplayFiles(tmp_path)
    episode, migrated = _restored(files, 4, "00000000000000a4", seed=0)
    assert episode == 4
    _same(original, migrated)
    _add(transitions[11:15], original, migrated)
    token = files.save(5, migrated.state_dict())
    # The old files stay until latest.pt names the new index: killed before it, the run
    # resumes from them again.
    assert (tmp_path / LEGACY_NAME).is_file() and (tmp_path / LEGACY_PREVIOUS_NAME).is_file()
    _same(at_episode_4(), _loaded(tmp_path, 4, "00000000000000a4")[1])
    files = ReplayFiles(tmp_path)
    _, again = _restored(files, 5, token)
    _same(original, again)
    _add(transitions[15:20], original, again)
    token = files.save(6, again.state_dict())
    assert not (tmp_path / LEGACY_NAME).exists() and not (tmp_path / LEGACY_PREVIOUS_NAME).exists()
    assert not list((tmp_path / CHUNK_FOLDER).glob("*.pt"))
    _only_named_files(tmp_path)
    _same(original, _loaded(tmp_path, 6, token)[1])


@pytest.mark.parametrize("step", range(8))
def test_a_first_save_after_migration_killed_at_any_step_resumes_from_the_old_files(
    tmp_path, transition_chain, monkeypatch, step
):
    transitions = transition_chain(12)
    old = _memory(transitions[:9])
    token = _save_020(tmp_path, 2, old.state_dict(), chunk_size=4)
    files = ReplayFiles(tmp_path)
    _, memory = _restored(files, 2, token)
    _add(transitions[9:12], memory)
    with monkeypatch.context() as patch:
        _die_at(patch, step)
        with contextlib.suppress(_Killed):  # else killed after the save, before latest.pt
            files.save(3, memory.state_dict())
    resumed = ReplayFiles(tmp_path)
    _, memory = _restored(resumed, 2, token)
    _same(old, memory)
    _add(transitions[9:12], old, memory)
    token = resumed.save(3, memory.state_dict())
    _same(old, _loaded(tmp_path, 3, token)[1])
    assert (tmp_path / LEGACY_NAME).is_file()  # until the next save
    assert not list((tmp_path / CHUNK_FOLDER).glob(".*"))


def test_files_written_before_the_token_are_matched_by_episode(tmp_path, transition_chain):
    replay = _memory(transition_chain(6))
    # Before 0.2.0: one replay.pt with the transitions inside, torch's default protocol 2.
    torch.save({"episode": 4, "replay": replay.state_dict()}, tmp_path / LEGACY_NAME)
    episode, loaded = _loaded(tmp_path, 4, None)
    assert episode == 4
    _same(replay, loaded)
    with pytest.raises(CheckpointError, match="of the latest.pt of episode 5"):
        ReplayFiles(tmp_path).load(5, None)
