"""The learners (G&S Q-learning, classification baseline) and epsilon-greedy selection.

Most tests run on small stand-ins with the Q-network's interface (so they never depend
on the real network's speed); one runs the real QNetwork of the smoke preset.
"""

from __future__ import annotations

import copy
import math
from dataclasses import replace

import numpy as np
import pytest
import torch
from torch import nn

from gsctl.agents.dqn import GSLearner
from gsctl.agents.policy import (
    Decision,
    best_in_kind,
    epsilon_greedy,
    greedy_action,
    greedy_with_margin,
)
from gsctl.agents.replay import Transition
from gsctl.agents.supervised import SupervisedLearner
from gsctl.core.actions import GRASP, LEFT_SLIDE, RIGHT_SLIDE, Action
from gsctl.core.config import Config
from gsctl.core.presets import smoke

PIXELS = 12
ROTATIONS = 4
CPU = torch.device("cpu")

pytestmark = pytest.mark.usefixtures("one_thread")


class FakeQNet(nn.Module):
    """Three tiny conv FCNs; rotation i turns the input by i x 90 degrees (torch.rot90)."""

    def __init__(self, seed: int = 0) -> None:
        super().__init__()
        torch.manual_seed(seed)
        self.rotations = ROTATIONS
        self.fcns = nn.ModuleList(
            nn.Sequential(
                nn.Conv2d(4, 6, 3, padding=1),
                nn.BatchNorm2d(6),
                nn.ReLU(),
                nn.Conv2d(6, 1, 1),
            )
            for _ in range(3)
        )
        self.modes_seen: list[bool] = []

    def fcn(self, kind: int) -> nn.Module:
        return self.fcns[kind]

    def preprocess(self, color, height):
        color, height = np.asarray(color), np.asarray(height)
        if color.ndim == 3:
            color, height = color[None], height[None]
        c = torch.from_numpy(color).permute(0, 3, 1, 2).float() / 255.0
        h = torch.from_numpy(height.astype(np.float32)).unsqueeze(1) / 0.05
        return c, h

    def _one(self, kind: int, x: torch.Tensor, rotation: int) -> torch.Tensor:
        turned = torch.rot90(x, rotation, dims=(2, 3))
        return torch.rot90(self.fcns[kind](turned), -rotation, dims=(2, 3))[:, 0]

    def forward(self, color_n, height_n):
        x = torch.cat([color_n, height_n], 1)
        per_kind = [
            torch.stack([self._one(k, x, r) for r in range(self.rotations)], 1) for k in range(3)
        ]
        return torch.stack(per_kind, 1)

    def q_at(self, color_n, height_n, kinds, rotations):
        x = torch.cat([color_n, height_n], 1)
        return torch.cat(
            [
                self._one(int(k), x[b : b + 1], int(r))
                for b, (k, r) in enumerate(zip(kinds, rotations, strict=True))
            ]
        )

    def q_maps(self, color, height):
        self.modes_seen.append(self.training)
        with torch.no_grad():
            return self.forward(*self.preprocess(color, height))[0].numpy()


class FixedQNet(nn.Module):
    """Returns the maps it is given, whatever the input (for hand-made targets)."""

    def __init__(self, maps: np.ndarray) -> None:
        super().__init__()
        self.maps = maps.astype(np.float32)
        self.rotations = maps.shape[1]
        self.unused = nn.Parameter(torch.zeros(()))

    def q_maps(self, color, height):
        return self.maps.copy()


def config(**train) -> Config:
    base = smoke()
    return replace(base, train=replace(base.train, **train))


def observation(seed: int, pixels: int = PIXELS) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {
        "color": rng.integers(0, 256, (pixels, pixels, 3), dtype=np.uint8),
        "height": rng.uniform(0.0, 0.06, (pixels, pixels)).astype(np.float32),
    }


def transition(seed: int, action: Action, reward: float, done: bool, pixels: int = PIXELS):
    s, s2 = observation(seed, pixels), observation(seed + 1000, pixels)
    return Transition(s["color"], s["height"], action, reward, s2["color"], s2["height"], done=done)


def q_at_pixel(learner, t: Transition) -> float:
    """Q of the executed action in train mode (the mode the update optimises)."""
    net = learner.qnet
    net.train()
    with torch.no_grad():
        c, h = net.preprocess(t.color, t.height)
        maps = net.q_at(c, h, torch.tensor([t.action.kind]), torch.tensor([t.action.rotation]))
    return float(maps[0, t.action.row, t.action.col])


def hand_maps() -> np.ndarray:
    q = np.zeros((3, ROTATIONS, PIXELS, PIXELS), dtype=np.float32)
    q[GRASP, 2, 3, 4] = 0.9
    q[LEFT_SLIDE, 1, 7, 8] = 0.4
    q[RIGHT_SLIDE, 3, 10, 1] = 0.6
    return q


# --- epsilon-greedy ---------------------------------------------------------------------------


def test_greedy_is_the_argmax_over_all_maps():
    q = hand_maps()
    decision = epsilon_greedy(q, 0.0, np.random.default_rng(0))
    best = pytest.approx(0.9)
    assert decision == Decision(Action(GRASP, 2, 3, 4), best, explored=False, best_value=best)
    assert greedy_action(q)[0] == Action(GRASP, 2, 3, 4)
    assert best_in_kind(q, RIGHT_SLIDE) == (Action(RIGHT_SLIDE, 3, 10, 1), pytest.approx(0.6))
    q[LEFT_SLIDE, 0, 0, 0] = np.nan
    assert greedy_action(q)[0] == Action(GRASP, 2, 3, 4)
    with pytest.raises(ValueError, match="finite"):
        greedy_action(np.full_like(q, np.nan))


def test_exploration_draws_uniform_kinds_at_their_own_argmax():
    q = hand_maps()
    best = {k: best_in_kind(q, k)[0] for k in range(3)}
    rng = np.random.default_rng(1)
    counts = np.zeros(3)
    draws = 3000
    for _ in range(draws):
        decision = epsilon_greedy(q, 1.0, rng)
        assert decision.explored
        kind = decision.action.kind
        assert decision.action == best[kind]
        assert decision.q_value == pytest.approx(float(q[kind].max()))
        assert decision.best_value == pytest.approx(0.9)  # the bootstrap, whatever was drawn
        counts[kind] += 1
    np.testing.assert_allclose(counts / draws, np.full(3, 1 / 3), atol=0.04)


# --- targets ------------------------------------------------------------------------------------


def test_target_on_hand_made_maps():
    learner = GSLearner(FixedQNet(hand_maps()), config(gamma=0.5), CPU)
    next_obs = observation(0)
    assert learner.target(0.5, next_obs, done=False) == pytest.approx(0.5 + 0.5 * 0.9)
    assert learner.target(0.0, next_obs, done=False) == pytest.approx(0.45)
    assert learner.target(1.0, next_obs, done=True) == pytest.approx(1.0)
    assert learner.target(0.0, next_obs, done=True) == pytest.approx(0.0)


def test_double_q_target_evaluates_the_online_argmax():
    learner = GSLearner(FixedQNet(hand_maps()), config(gamma=0.5, double_q=True), CPU)
    other = np.full_like(hand_maps(), 5.0)
    other[GRASP, 2, 3, 4] = 0.2  # the online argmax, where the target network says 0.2
    learner.target_net.maps = other
    assert learner.target(0.5, observation(0), done=False) == pytest.approx(0.5 + 0.5 * 0.2)
    assert learner.target(0.5, observation(0), done=True) == pytest.approx(0.5)


def test_target_network_syncs_every_target_sync_updates():
    learner = GSLearner(FakeQNet(), config(double_q=True, target_sync=2, lr=0.05), CPU)
    online, target = learner.qnet, learner.target_net
    t = transition(0, Action(GRASP, 1, 2, 3), 1.0, True)

    def same() -> bool:
        return all(
            torch.equal(a, b)
            for a, b in zip(online.state_dict().values(), target.state_dict().values(), strict=True)
        )

    assert same()
    learner.update(t)
    assert not same()
    learner.update(t)
    assert same()
    assert not any(p.requires_grad for p in target.parameters())


# --- the update --------------------------------------------------------------------------------


@pytest.mark.parametrize("done", [True, False])
def test_update_moves_q_toward_target_only_in_the_executed_fcn(done):
    learner = GSLearner(FakeQNet(), config(), CPU)
    t = transition(3, Action(RIGHT_SLIDE, 1, 5, 7), 0.5, done)
    y = learner.target(t.reward, {"color": t.next_color, "height": t.next_height}, t.done)
    others = {k: copy.deepcopy(learner.qnet.fcn(k).state_dict()) for k in (GRASP, LEFT_SLIDE)}
    executed = copy.deepcopy(learner.qnet.fcn(RIGHT_SLIDE).state_dict())
    before = q_at_pixel(learner, t)

    loss = learner.update(t)

    after = q_at_pixel(learner, t)
    assert abs(after - y) < abs(before - y)
    assert loss == pytest.approx(
        float(torch.nn.functional.huber_loss(torch.tensor(before), torch.tensor(y))), rel=1e-4
    )
    for k in (GRASP, LEFT_SLIDE):
        assert all(p.grad is None for p in learner.qnet.fcn(k).parameters())
        for name, value in learner.qnet.fcn(k).state_dict().items():
            assert torch.equal(value, others[k][name]), name
    changed = learner.qnet.fcn(RIGHT_SLIDE).state_dict()
    assert any(not torch.equal(changed[n], executed[n]) for n in executed)
    assert learner.iteration == 1
    assert len(learner.replay) == 1
    assert learner.replay.priorities[0] == pytest.approx(
        abs(y - before) + learner.config.train.replay_eps, rel=1e-4
    )


def test_update_trains_on_replayed_transitions_and_updates_their_priorities():
    learner = GSLearner(FakeQNet(), config(replay_batch=2, replay_capacity=8), CPU)
    kinds = (GRASP, LEFT_SLIDE, RIGHT_SLIDE, GRASP, RIGHT_SLIDE)
    for i, kind in enumerate(kinds):
        loss = learner.update(transition(i, Action(kind, i % 4, i, i + 1), 0.5 * (i % 3), i == 4))
        assert math.isfinite(loss)
    assert len(learner.replay) == 5
    assert learner.iteration == 5
    # Every stored transition has been measured (no default 1 + eps priority is left).
    assert np.all(np.abs(learner.replay.priorities - 1.001) > 1e-6)


def test_act_is_epsilon_greedy_in_eval_mode():
    net = FakeQNet()
    learner = GSLearner(net, config(), CPU)
    learner.update(transition(0, Action(GRASP, 0, 1, 1), 1.0, True))
    assert net.training
    obs = observation(5)
    decision = learner.act(obs, 0.0, np.random.default_rng(0))
    assert net.modes_seen[-1] is False
    q = learner.q_maps(obs)
    assert q.shape == (3, ROTATIONS, PIXELS, PIXELS)
    assert decision.action == greedy_action(q)[0] and not decision.explored
    assert decision.q_value == pytest.approx(float(q.max()))


@pytest.mark.parametrize("reuse", [True, False])
def test_next_decision_reuses_the_target_maps(reuse):
    net = FakeQNet()
    learner = GSLearner(net, config(reuse_target_maps=reuse, lr=0.05), CPU)
    t = transition(2, Action(GRASP, 1, 4, 4), 0.5, False)
    next_obs = {"color": t.next_color, "height": t.next_height}
    before_step = learner.q_maps(next_obs)
    learner.update(t)
    calls = len(net.modes_seen)
    decision = learner.act(next_obs, 0.0, np.random.default_rng(0))
    if reuse:
        assert len(net.modes_seen) == calls  # no forward pass: the target's maps, one step old
        assert decision.action == greedy_action(before_step)[0]
        assert decision.q_value == pytest.approx(float(before_step.max()))
    else:
        assert len(net.modes_seen) == calls + 1
    learner.act(next_obs, 0.0, np.random.default_rng(0))
    assert len(net.modes_seen) == calls + (1 if reuse else 2)  # kept maps serve one decision
    assert not np.allclose(learner.q_maps(next_obs), before_step)  # the step changed the maps


def test_a_known_future_replaces_the_pass_over_the_next_state():
    # An actor's decision on s' already holds max_a Q(s', a): given as `future`, it is
    # exactly the bootstrap the learner would compute, with one forward pass fewer.
    steps = [transition(i, Action(i % 3, i % 4, i + 2, 2 * i), 0.5, False) for i in range(4)]
    own, given = (GSLearner(FakeQNet(seed=0), config(replay_batch=1), CPU) for _ in range(2))
    for t in steps:
        future = float(given.q_maps({"color": t.next_color, "height": t.next_height}).max())
        calls, replayed = len(given.qnet.modes_seen), min(1, len(given.replay))
        assert given.update(t, future=future) == own.update(t)
        assert len(given.qnet.modes_seen) == calls + replayed  # no pass over the new s'
    for a, b in zip(own.qnet.state_dict().values(), given.qnet.state_dict().values(), strict=True):
        assert torch.equal(a, b)
    np.testing.assert_array_equal(own.replay.priorities, given.replay.priorities)


def test_the_future_is_the_bootstrap_of_the_new_transition_only():
    learner = GSLearner(FixedQNet(hand_maps()), config(replay_batch=0, gamma=0.5), CPU)
    t = transition(1, Action(GRASP, 2, 3, 4), 0.5, False)
    assert learner._targets([t], future=0.2)[0] == pytest.approx(0.5 + 0.5 * 0.2)
    assert learner._targets([t])[0] == pytest.approx(0.5 + 0.5 * 0.9)  # max of hand_maps
    done = transition(1, Action(GRASP, 2, 3, 4), 1.0, True)
    assert learner._targets([done], future=0.2)[0] == pytest.approx(1.0)


def test_state_round_trip_continues_identically():
    cfg = config(replay_batch=2, double_q=True, target_sync=3, lr=0.01)
    first = GSLearner(FakeQNet(seed=0), cfg, CPU)
    steps = [
        transition(i, Action(i % 3, i % 4, (2 * i) % PIXELS, (3 * i) % PIXELS), 0.5, i % 4 == 3)
        for i in range(8)
    ]
    for t in steps[:4]:
        first.update(t, progress=0.2)
    saved = copy.deepcopy(first.state_dict())

    second = GSLearner(FakeQNet(seed=1), cfg, CPU)
    second.load_state_dict(copy.deepcopy(saved))
    assert second.iteration == 4 and second.progress == pytest.approx(0.2)
    losses_first = [first.update(t) for t in steps[4:]]
    losses_second = [second.update(t) for t in steps[4:]]
    assert losses_first == losses_second
    for a, b in zip(
        first.qnet.state_dict().values(), second.qnet.state_dict().values(), strict=True
    ):
        assert torch.equal(a, b)
    np.testing.assert_array_equal(first.replay.priorities, second.replay.priorities)

    with pytest.raises(ValueError, match="baseline"):
        second.load_state_dict({**saved, "method": "baseline"})


def test_stored_targets_replay_their_labels_without_a_pass_over_the_next_state():
    cfg = config(replay_batch=2, replay_targets="stored", label_refresh=0, gamma=0.5)
    learner = GSLearner(FakeQNet(), cfg, CPU)
    steps = [transition(i, Action(i % 3, i % 4, i + 1, 2 * i), 0.5, False) for i in range(6)]
    expected = []
    for t in steps:
        expected.append(float(learner._targets([t])[0]))  # the target before its update
        calls = len(learner.qnet.modes_seen)
        learner.update(t)
        # The new s' only (here kept for the next decision); no replayed s' is evaluated.
        assert len(learner.qnet.modes_seen) == calls + 1
    labels, iterations = learner.replay.labels(np.arange(len(steps)))
    np.testing.assert_allclose(labels, expected, rtol=1e-6)
    np.testing.assert_array_equal(iterations, np.arange(len(steps)))


def test_recomputed_targets_pass_over_every_replayed_next_state():
    learner = GSLearner(FakeQNet(), config(replay_batch=2), CPU)
    for i in range(4):
        calls, replayed = len(learner.qnet.modes_seen), min(2, len(learner.replay))
        learner.update(transition(i, Action(GRASP, i % 4, i + 1, i), 0.5, False))
        assert len(learner.qnet.modes_seen) == calls + 1 + replayed
    assert np.isnan(learner.replay.labels(np.arange(4))[0]).all()  # none kept


def test_the_oldest_stored_label_of_the_batch_is_relabelled_on_schedule():
    cfg = config(replay_batch=2, replay_capacity=2, replay_targets="stored", label_refresh=3)
    learner = GSLearner(FakeQNet(), cfg, CPU)
    for i in range(2):
        learner.update(transition(i, Action(GRASP, 0, i + 1, i), 0.5, False))
    learner.replay.set_labels(np.array([0, 1]), np.array([7.0, 9.0]), iteration=-5)
    learner.replay.set_labels(np.array([1]), np.array([9.0]), iteration=-2)
    # Iteration 2: no refresh is due, the stored labels are trained toward as they are.
    targets = learner._batch_targets([], np.array([0, 1]), [learner.replay.transition(0),
                                     learner.replay.transition(1)], None)  # fmt: skip
    np.testing.assert_array_equal(targets, [7.0, 9.0])
    learner.iteration = 3  # due: slot 0 holds the oldest label (-5)
    replayed = [learner.replay.transition(0), learner.replay.transition(1)]
    fresh_label = float(learner._targets(replayed[:1])[0])
    targets = learner._batch_targets([], np.array([0, 1]), replayed, None)
    np.testing.assert_allclose(targets, [fresh_label, 9.0], rtol=1e-6)
    labels, iterations = learner.replay.labels(np.array([0, 1]))
    np.testing.assert_allclose(labels, [fresh_label, 9.0], rtol=1e-6)
    np.testing.assert_array_equal(iterations, [3, -2])


def test_stored_targets_state_round_trip_continues_identically():
    cfg = config(replay_batch=2, replay_targets="stored", label_refresh=2, lr=0.01)
    first = GSLearner(FakeQNet(seed=0), cfg, CPU)
    steps = [transition(i, Action(i % 3, i % 4, i + 2, i), 0.5, i % 4 == 3) for i in range(8)]
    for t in steps[:4]:
        first.update(t, progress=0.3)
    second = GSLearner(FakeQNet(seed=1), cfg, CPU)
    second.load_state_dict(copy.deepcopy(first.state_dict()))
    assert [first.update(t) for t in steps[4:]] == [second.update(t) for t in steps[4:]]
    for memory in (first.replay, second.replay):
        assert not np.isnan(memory.labels(np.arange(len(memory)))[0]).any()
    np.testing.assert_array_equal(
        first.replay.labels(np.arange(8))[0], second.replay.labels(np.arange(8))[0]
    )


# --- the classification baseline --------------------------------------------------------------


def test_supervised_labels():
    learner = SupervisedLearner(FakeQNet(), config(), CPU)
    grasp, slide = Action(GRASP, 0, 1, 1), Action(LEFT_SLIDE, 0, 1, 1)

    def label(action, reward, success=None):
        t = replace(transition(0, action, reward, False), success=success)
        return learner.label(t)

    assert label(grasp, 1.0) == 1.0
    assert label(grasp, 0.8) == 0.0  # grasped, dropped on the way
    assert label(grasp, 0.0) == 0.0
    assert label(slide, 0.5) == 1.0
    assert label(slide, 0.0) == 0.0
    assert label(slide, 0.0, success=True) == 1.0  # changing slide without slide rewards
    assert label(grasp, 1.0, success=False) == 0.0
    assert learner.target(1.0, observation(0), False) == 1.0
    assert learner.target(0.5, observation(0), False) == 1.0
    assert learner.target(0.8, observation(0), True) == 0.0


@pytest.mark.parametrize("reward", [1.0, 0.0])
def test_supervised_update_moves_probability_toward_the_label(reward):
    learner = SupervisedLearner(FakeQNet(seed=2), config(lr=0.01), CPU)
    t = transition(4, Action(GRASP, 2, 6, 6), reward, False)
    before = 1 / (1 + math.exp(-q_at_pixel(learner, t)))
    loss = learner.update(t)
    after = 1 / (1 + math.exp(-q_at_pixel(learner, t)))
    assert abs(after - reward) < abs(before - reward)
    assert loss > 0
    assert all(p.grad is None for k in (1, 2) for p in learner.qnet.fcn(k).parameters())
    q = learner.q_maps(observation(1))
    assert np.all((q >= 0) & (q <= 1))
    decision = learner.act(observation(1), 0.0, np.random.default_rng(0))
    assert 0.0 <= decision.q_value <= 1.0
    state = copy.deepcopy(learner.state_dict())
    assert state["method"] == "baseline"
    with pytest.raises(ValueError, match="gs"):
        GSLearner(FakeQNet(), config(), CPU).load_state_dict(state)


# --- the real network ----------------------------------------------------------------------------


def test_real_qnetwork_smoke_update():
    from gsctl.model.qnet import QNetwork

    cfg = smoke()
    pixels = cfg.workspace.pixels
    learner = GSLearner(QNetwork(cfg.model, pixels), cfg, CPU)
    t = transition(7, Action(LEFT_SLIDE, 3, 10, 20), 0.5, True, pixels=pixels)
    before = q_at_pixel(learner, t)
    learner.update(t)
    after = q_at_pixel(learner, t)
    assert abs(after - 0.5) < abs(before - 0.5)
    for k in (GRASP, RIGHT_SLIDE):
        assert all(p.grad is None for p in learner.qnet.fcn(k).parameters())
    learner.update(transition(8, Action(GRASP, 1, 3, 4), 1.0, False, pixels=pixels))
    decision = learner.act(observation(9, pixels), 0.1, np.random.default_rng(0))
    a = decision.action
    assert 0 <= a.kind < 3 and 0 <= a.rotation < cfg.model.rotations
    assert 0 <= a.row < pixels and 0 <= a.col < pixels and math.isfinite(decision.q_value)


def test_slide_margin_biases_the_greedy_choice_toward_grasping():
    rng = np.random.default_rng(3)
    for _ in range(20):
        q = rng.normal(size=(3, 4, 6, 6))
        assert greedy_with_margin(q, 0.0) == greedy_action(q)
    q = np.zeros((3, 4, 6, 6))
    q[GRASP, 1, 2, 3] = 1.0
    q[LEFT_SLIDE, 2, 4, 4] = 1.3
    assert greedy_with_margin(q, 0.2)[0] == Action(LEFT_SLIDE, 2, 4, 4)
    assert greedy_with_margin(q, 0.5) == (Action(GRASP, 1, 2, 3), 1.0)
    # With every grasp ruled out (-inf), the best slide is taken whatever the margin.
    q[GRASP] = -np.inf
    assert greedy_with_margin(q, 10.0)[0] == Action(LEFT_SLIDE, 2, 4, 4)


# --- the target of a null action ---------------------------------------------------------------


def _still(seed: int, action: Action, reward: float, moved_m: float) -> Transition:
    """A transition whose s' is s with a 4 x 4 patch (of the 12 x 12 grid) raised `moved_m`."""
    s = observation(seed)
    after = s["height"].copy()
    after[:4, :4] += moved_m
    return Transition(s["color"], s["height"], action, reward, s["color"], after, done=False)


@pytest.mark.parametrize("null_target", ["bootstrap", "reward"])
def test_a_null_action_is_trained_toward_its_reward_only_with_the_vpg_target(null_target):
    # smoke: 32 px over 0.448 m, 14 mm pixels; a 4 x 4 patch is 31 cm^2, above the 3 cm^2 test.
    learner = GSLearner(FixedQNet(hand_maps()), config(gamma=0.5, null_target=null_target), CPU)
    future = 0.5 * 0.9  # gamma x the max of hand_maps
    unchanged = _still(0, Action(LEFT_SLIDE, 1, 2, 3), 0.0, 0.0)
    below_threshold = _still(1, Action(GRASP, 1, 2, 3), 0.0, 0.005)  # 5 mm < change_height_m
    changed = _still(2, Action(GRASP, 1, 2, 3), 0.0, 0.03)  # a failed grasp that moved things
    grasped = _still(3, Action(GRASP, 1, 2, 3), 0.8, 0.0)  # held, dropped back in place
    targets = learner._targets([unchanged, below_threshold, changed, grasped])
    null = 0.0 if null_target == "reward" else future
    assert targets == pytest.approx([null, null, future, 0.8 + future])


def test_the_null_test_is_the_primitives_change_test():
    from gsctl.agents.dqn import null_action

    base = config()
    t = _still(0, Action(RIGHT_SLIDE, 0, 1, 1), 0.0, 0.03)
    pixel_area = base.workspace.pixel_size**2
    assert not null_action(t, base)  # 16 pixels changed
    strict = replace(base, sim=replace(base.sim, change_area_m2=17 * pixel_area))
    assert null_action(t, strict)  # VPG's larger area: the same push counts as no change
    high = replace(base, sim=replace(base.sim, change_height_m=0.05))
    assert null_action(t, high)
