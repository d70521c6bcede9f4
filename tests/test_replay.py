"""Prioritized replay: sampling law, importance weights, ring buffer, state round trip."""

from __future__ import annotations

import copy
import pickle

import numpy as np
import pytest

from gsctl.agents.replay import PrioritizedReplay, Transition, beta_at
from gsctl.core.actions import GRASP, Action

SIDE = 8


def make_transition(i: int, rng: np.random.Generator | None = None) -> Transition:
    """A small transition whose reward identifies it."""
    rng = rng or np.random.default_rng(i)
    return Transition(
        color=rng.integers(0, 256, (SIDE, SIDE, 3), dtype=np.uint8),
        height=rng.uniform(0.0, 0.1, (SIDE, SIDE)).astype(np.float32),
        action=Action(GRASP, i % 4, i % SIDE, (i * 3) % SIDE),
        reward=float(i),
        next_color=rng.integers(0, 256, (SIDE, SIDE, 3), dtype=np.uint8),
        next_height=rng.uniform(0.0, 0.1, (SIDE, SIDE)).astype(np.float32),
        done=False,
    )


def test_sampling_frequencies_follow_priorities():
    alpha = 0.6
    replay = PrioritizedReplay(capacity=10, alpha=alpha, eps=1e-3, seed=0)
    errors = [0.1, 0.5, 1.0, 2.0, 4.0]
    for i, e in enumerate(errors):
        replay.add(make_transition(i), priority=e)
    p = (np.array(errors) + 1e-3) ** alpha
    expected = p / p.sum()
    np.testing.assert_allclose(replay.probabilities(), expected)

    draws = 20000
    counts = np.zeros(len(errors))
    for _ in range(draws):
        indices, transitions, _ = replay.sample(1, beta=0.4)
        counts[indices[0]] += 1
        assert transitions[0].reward == indices[0]
    chi2 = float(((counts - draws * expected) ** 2 / (draws * expected)).sum())
    # 4 degrees of freedom: 18.5 is the 0.1 % critical value.
    assert chi2 < 18.5, (counts / draws, expected)


def test_uniform_when_alpha_zero():
    replay = PrioritizedReplay(capacity=4, alpha=0.0, eps=1e-3, seed=0)
    for i, e in enumerate([0.0, 1.0, 10.0, 100.0]):
        replay.add(make_transition(i), priority=e)
    np.testing.assert_allclose(replay.probabilities(), np.full(4, 0.25))


def test_batch_is_without_replacement():
    replay = PrioritizedReplay(capacity=10, alpha=1.0, eps=1e-3, seed=3)
    for i in range(5):
        replay.add(make_transition(i), priority=[0.01, 0.01, 0.01, 0.01, 100.0][i])
    for _ in range(50):
        indices, transitions, weights = replay.sample(3, beta=0.5)
        assert len(set(indices.tolist())) == 3
        assert len(transitions) == 3 and weights.shape == (3,)
    indices, transitions, _ = replay.sample(10, beta=0.5)
    assert sorted(indices.tolist()) == [0, 1, 2, 3, 4]


def test_importance_weights_match_formula():
    eps = 1e-6
    replay = PrioritizedReplay(capacity=4, alpha=1.0, eps=eps, seed=1)
    replay.add(make_transition(0), priority=1.0 - eps)
    replay.add(make_transition(1), priority=3.0 - eps)
    # P = (0.25, 0.75), N = 2: w = (N P)^-beta / max_j w_j.
    for beta in (0.0, 0.5, 1.0):
        indices, _, weights = replay.sample(2, beta=beta)
        raw = (2 * np.array([0.25, 0.75])) ** -beta
        expected = raw / raw.max()
        np.testing.assert_allclose(weights, expected[indices], rtol=1e-5)
    # A lone draw keeps its correction: the normaliser is the memory's largest weight.
    for _ in range(20):
        indices, _, weights = replay.sample(1, beta=1.0)
        assert weights[0] == pytest.approx([1.0, 1.0 / 3.0][indices[0]])
    indices, _, weights = replay.sample(2, beta=1.0)
    by_index = dict(zip(indices.tolist(), weights.tolist(), strict=True))
    assert by_index[0] == pytest.approx(1.0)
    assert by_index[1] == pytest.approx(1.0 / 3.0)


def test_new_transitions_get_max_priority():
    replay = PrioritizedReplay(capacity=8, alpha=1.0, eps=1e-3, seed=0)
    replay.add(make_transition(0))
    assert replay.priorities[0] == pytest.approx(1.0 + 1e-3)
    replay.add(make_transition(1), priority=5.0)
    replay.add(make_transition(2))
    np.testing.assert_allclose(replay.priorities, [1.001, 5.001, 5.001])


def test_update_priorities_changes_the_law():
    replay = PrioritizedReplay(capacity=8, alpha=1.0, eps=1e-3, seed=0)
    for i in range(3):
        replay.add(make_transition(i), priority=1.0)
    replay.update_priorities(np.array([2]), np.array([-9.0]))
    np.testing.assert_allclose(replay.priorities, [1.001, 1.001, 9.001])
    with pytest.raises(ValueError):
        replay.update_priorities(np.array([0, 1]), np.array([1.0]))
    with pytest.raises(IndexError):
        replay.update_priorities(np.array([5]), np.array([1.0]))


def test_ring_buffer_overwrites_the_oldest():
    replay = PrioritizedReplay(capacity=3, alpha=1.0, eps=1e-3, seed=0)
    slots = [replay.add(make_transition(i), priority=float(i)) for i in range(5)]
    assert slots == [0, 1, 2, 0, 1]
    assert len(replay) == 3
    assert [replay.transition(s).reward for s in range(3)] == [3.0, 4.0, 2.0]
    np.testing.assert_allclose(replay.priorities, [3.001, 4.001, 2.001])


def test_heights_stored_as_float16_read_as_float32():
    replay = PrioritizedReplay(capacity=4, alpha=1.0, eps=1e-3, seed=0)
    t = make_transition(0)
    replay.add(t)
    assert replay.state_dict()["items"][0]["height"].dtype == np.float16
    back = replay.transition(0)
    assert back.height.dtype == np.float32 and back.next_height.dtype == np.float32
    np.testing.assert_allclose(back.height, t.height, atol=1e-4)
    np.testing.assert_array_equal(back.color, t.color)
    assert back.action == t.action and back.done is False
    with pytest.raises(ValueError):
        back.color[0, 0, 0] = 1  # the memory is read-only


def test_consecutive_transitions_share_state_arrays(transition_chain):
    replay = PrioritizedReplay(capacity=16, alpha=1.0, eps=1e-3, seed=0)
    transitions = transition_chain(10)
    for t in transitions:
        replay.add(t)
    items = replay.state_dict()["items"]
    for a, b in zip(items, items[1:], strict=False):
        assert b["color"] is a["next_color"] and b["height"] is a["next_height"]
    separate = PrioritizedReplay(capacity=16, alpha=1.0, eps=1e-3, seed=0)
    for i in range(10):
        separate.add(make_transition(i))
    shared_size = len(pickle.dumps(replay.state_dict()))
    separate_size = len(pickle.dumps(separate.state_dict()))
    assert shared_size < 0.7 * separate_size


def test_state_round_trip_samples_identically(transition_chain):
    replay = PrioritizedReplay(capacity=6, alpha=0.6, eps=1e-3, seed=5)
    for i, t in enumerate(transition_chain(9)):
        replay.add(t, priority=float(i % 4))
    replay.sample(2, beta=0.4)  # advance the generator before saving
    state = pickle.loads(pickle.dumps(replay.state_dict()))

    restored = PrioritizedReplay(capacity=6, alpha=0.6, eps=1e-3, seed=99)
    restored.load_state_dict(copy.deepcopy(state))
    items = restored.state_dict()["items"]
    assert items[1]["color"] is items[0]["next_color"]
    for step in range(5):
        a_idx, a_tr, a_w = replay.sample(2, beta=0.5)
        b_idx, b_tr, b_w = restored.sample(2, beta=0.5)
        np.testing.assert_array_equal(a_idx, b_idx)
        np.testing.assert_array_equal(a_w, b_w)
        for x, y in zip(a_tr, b_tr, strict=True):
            assert x.reward == y.reward and x.action == y.action
            np.testing.assert_array_equal(x.height, y.height)
        replay.update_priorities(a_idx, [step, 1.0])
        restored.update_priorities(b_idx, [step, 1.0])
        extra = make_transition(20 + step)
        assert replay.add(extra) == restored.add(extra)

    wrong = PrioritizedReplay(capacity=7, alpha=0.6, eps=1e-3, seed=0)
    with pytest.raises(ValueError, match="capacity"):
        wrong.load_state_dict(state)


def test_empty_sample_and_beta_schedule():
    replay = PrioritizedReplay(capacity=4, alpha=0.6, eps=1e-3, seed=0)
    indices, transitions, weights = replay.sample(2, beta=0.4)
    assert indices.size == 0 and transitions == [] and weights.size == 0
    assert beta_at(0.0, 0.4) == pytest.approx(0.4)
    assert beta_at(0.5, 0.4) == pytest.approx(0.7)
    assert beta_at(1.0, 0.4) == pytest.approx(1.0)
    assert beta_at(3.0, 0.4) == pytest.approx(1.0)
