"""The replay memory on disk: replay.pt plus chunk files written once, exact round trips,
and the replay.pt that belongs to latest.pt after a kill at any moment."""

from __future__ import annotations

import os

import numpy as np
import pytest
import torch

from gsctl.agents.replay import PrioritizedReplay
from gsctl.checkpoints import CheckpointError
from gsctl.replay_files import CHUNK_FOLDER, PREVIOUS_NAME, ReplayFiles


def _memory(transitions, capacity=8):
    replay = PrioritizedReplay(capacity=capacity, alpha=0.6, eps=1e-3, seed=3)
    for i, t in enumerate(transitions):
        replay.add(t, priority=0.1 * (i + 1))
    return replay


def _add(transitions, *memories):
    """Add each transition to every memory, in order."""
    for t in transitions:
        for memory in memories:
            memory.add(t)


def _restored(files, episode, token, seed=99):
    """The episode and memory that `files` loads for the latest.pt of (episode, token)."""
    data = files.load(episode, token)
    replay = PrioritizedReplay(capacity=8, alpha=0.6, eps=1e-3, seed=seed)
    replay.load_state_dict(data["replay"])
    return data["episode"], replay


def _loaded(folder, episode, token):
    return _restored(ReplayFiles(folder), episode, token)


def _chunk_ranges(folder):
    """The chunk files in `folder`, by the transition numbers they hold (token left off)."""
    return sorted(path.name[:25] for path in (folder / CHUNK_FOLDER).iterdir())


def _same(a: PrioritizedReplay, b: PrioritizedReplay) -> None:
    assert len(a) == len(b)
    np.testing.assert_array_equal(a.priorities, b.priorities)
    for slot in range(len(a)):
        x, y = a.transition(slot), b.transition(slot)
        assert (x.reward, x.action) == (y.reward, y.action)
        np.testing.assert_array_equal(x.color, y.color)
        np.testing.assert_array_equal(x.next_height, y.next_height)
    # The same random stream: the same batches from here on.
    for _ in range(3):
        np.testing.assert_array_equal(a.sample(3, 0.4)[0], b.sample(3, 0.4)[0])


def test_each_save_writes_the_new_transitions_once_and_loads_exactly(tmp_path, transition_chain):
    transitions = transition_chain(19)
    files = ReplayFiles(tmp_path)
    replay = _memory(transitions[:5])
    files.save(1, replay.state_dict())
    # Past the capacity of 8 the ring wraps. A chunk goes once the ring has overwritten all
    # its transitions and replay.prev.pt no longer names it; one with some transitions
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


def test_a_save_killed_before_replay_pt_leaves_the_last_memory_whole(tmp_path, transition_chain):
    replay = _memory(transition_chain(4))
    files = ReplayFiles(tmp_path)
    token = files.save(1, replay.state_dict())
    # What a kill between the chunk and replay.pt leaves: a chunk nobody names.
    stray = tmp_path / CHUNK_FOLDER / "items-000000004-000000006-deadbeef.pt"
    torch.save([{"reward": -1.0}], stray)
    _same(replay, _loaded(tmp_path, 1, token)[1])
    replay.add(transition_chain(5)[4])
    files.save(2, replay.state_dict())
    assert not stray.exists()
    # A kill after replay.pt went to replay.prev.pt and before the new one was written.
    token = files.save(3, replay.state_dict())
    os.replace(tmp_path / "replay.pt", tmp_path / PREVIOUS_NAME)
    _same(replay, _loaded(tmp_path, 3, token)[1])


def test_a_kill_between_replay_pt_and_latest_pt_resumes_with_the_memory_of_latest_pt(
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


def test_a_replay_pt_of_another_latest_pt_is_refused_by_name(tmp_path, transition_chain):
    files = ReplayFiles(tmp_path)
    files.save(1, _memory(transition_chain(3)).state_dict())
    files.save(2, _memory(transition_chain(4)).state_dict())
    with pytest.raises(CheckpointError, match="replay.pt: not the replay memory of the latest.pt"):
        ReplayFiles(tmp_path).load(2, "0123456789abcdef")


def test_files_written_before_the_token_are_matched_by_episode(tmp_path, transition_chain):
    replay = _memory(transition_chain(6))
    torch.save({"episode": 4, "replay": replay.state_dict()}, tmp_path / "replay.pt")
    episode, loaded = _loaded(tmp_path, 4, None)
    assert episode == 4
    _same(replay, loaded)
    with pytest.raises(CheckpointError, match="of the latest.pt of episode 5"):
        ReplayFiles(tmp_path).load(5, None)


def test_a_missing_chunk_is_named(tmp_path, transition_chain):
    token = ReplayFiles(tmp_path).save(1, _memory(transition_chain(3)).state_dict())
    (chunk,) = (tmp_path / CHUNK_FOLDER).iterdir()
    chunk.unlink()
    with pytest.raises(CheckpointError, match=f"{chunk.name}: missing"):
        ReplayFiles(tmp_path).load(1, token)
