"""Grasp & Slide deep Q-learning (the paper's section 3.2).

One learning step (`GSLearner.update`), the textbook DQN update made pixel-wise:
    1. draw k = `replay_batch` past transitions from the prioritized replay
       (importance weights w_j; the new transition has weight 1);
    2. the batch is the new transition followed by the k replayed ones;
    3. targets from the current network (or, with double_q, the target network
       evaluating the online network's argmax):
       y = r + gamma * max over all 3 x R maps of Q(s'), and y = r when s' is terminal
       (and, with `train.null_target = "reward"`, when the action was a null action:
       it grasped nothing and changed nothing, as VPG drops the future of an action
       that changed nothing);
    4. Q(s, a) is the executed FCN's value at the executed rotation and pixel
       (`qnet.q_at`); the loss is the Huber loss at that pixel only, so no
       gradient reaches the other pixels or the other two FCNs;
    5. one SGD step (momentum, weight decay) on the mean of w_j * loss_j;
    6. replayed priorities become |y - Q| (measured before the step, as in
       Schaul et al.), and the new transition enters the memory with its own
       |y - Q| as priority: it was just trained on, so its error is known.
Sampling before adding keeps the new transition from being drawn as its own
replay partner.

With `TrainConfig.replay_targets = "stored"` step 3 computes the new transition's
target only: a replayed transition is trained toward the label the memory keeps for it
(the target computed when it was new), and every `label_refresh` updates the replayed
transition with the oldest label is labelled again with the current weights. The new
transition enters the memory with its target as its label. This saves the pass over
every replayed s' (VPG trains toward stored labels; docs/method.md).

The network is in eval mode (batch-norm running statistics) whenever it is
evaluated for acting or for targets, and in train mode for the update.

With `TrainConfig.reuse_target_maps`, the Q maps of the new state s' computed for
the target are kept, and the next decision, when it is asked for that very state,
reuses them instead of a fresh forward pass: it acts on weights one SGD step old,
as VPG does, and a training step costs one full forward pass fewer.

With actors the same pass is shared the other way round (`TrainConfig.actor_bootstrap`):
the actor's decision on s' already computed max_a Q(s', a), and `update(..., future=)`
takes it as the new transition's bootstrap term instead of evaluating s' again, so each
transition costs one full forward pass in all, as in the sequential loop.

With `TrainConfig.slide_gain` (the gs-gain variant, after Xu et al. 2021; a departure
from the paper) the reward of a slide that changed the scene is not the fixed
`rewards.slide_changed` but what the slide did for grasping, as the network itself
judges it now:
    r = clip(max grasp Q(s') - max grasp Q(s), 0, rewards.slide_changed),
each max over all R rotations and every pixel. It is computed here, in step 3, for the
new transition and for every replayed one alike, with the current weights for both
terms: the pass over s' that the bootstrap makes anyway gives max grasp Q(s') (one more
pass only where the bootstrap needs none: a terminal s', or an actor's known future),
and a pass of the grasp FCN alone over s (a third of a full pass) gives max grasp Q(s).
Taking the second term from the decision's maps of s instead would mix weights one
update apart into a difference of two values. The memory keeps the environment's
reward; a stored slide is judged again at every replay, so its reward follows the
network as it learns. Slides that changed nothing, or lost an object, keep their
stored reward (0), and grasps are untouched. The clip keeps the reward non-negative
(a slide is not punished for a grasp value that fell) and never above the paper's
fixed slide reward, below every grasp reward.
"""

from __future__ import annotations

import copy
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from gsctl.agents.policy import Decision, Observation, epsilon_greedy
from gsctl.agents.replay import PrioritizedReplay, Transition, beta_at
from gsctl.core.actions import GRASP, changed_area_m2
from gsctl.core.config import Config, RewardConfig

REPLAY_STREAM = 1
"""Stream id that separates the replay memory's random numbers from the run's other streams."""


def _stream_seed(seed: int, stream: int) -> int:
    return int(np.random.SeedSequence([seed, stream]).generate_state(1)[0])


def slide_gain_reward(before: float, after: float, rewards: RewardConfig) -> float:
    """The gs-gain reward of a changing slide: clip(after - before, 0, slide_changed).

    Args:
        before: max grasp Q(s) over all rotations and pixels.
        after: max grasp Q(s') likewise.
        rewards: the reward scheme (its `slide_changed` is the cap).
    """
    return float(min(max(after - before, 0.0), rewards.slide_changed))


def null_action(t: Transition, config: Config) -> bool:
    """Whether `t` grasped nothing and changed nothing: its reward is `rewards.failed` and
    its heightmaps s and s' differ on less than `sim.change_area_m2` by more than
    `sim.change_height_m` (the primitives' own change test, on the stored heightmaps)."""
    if t.reward > config.rewards.failed:
        return False
    area = changed_area_m2(t.height, t.next_height, config.workspace, config.sim.change_height_m)
    return area < config.sim.change_area_m2


def changing_slide(t: Transition, rewards: RewardConfig) -> bool:
    """Whether a transition is a slide that changed the scene and lost nothing (the slides
    whose reward gs-gain recomputes); `success` when recorded, else its reward."""
    if t.action.kind == GRASP:
        return False
    return bool(t.success) if t.success is not None else t.reward > rewards.failed


class PixelwiseLearner:
    """Shared machinery of the pixel-wise learners: acting, replay, one SGD update, state.

    Subclasses define what the executed pixel is trained toward (`_targets`), the
    per-sample loss (`_losses`), the replay priority error (`_errors`) and how raw
    network outputs read as values (`_values`).

    Args:
        qnet: The Q-network (three FCNs x R rotations; see gsctl.model.qnet).
        config: The run's configuration (reads `train` and `rewards`).
        device: Where the network lives.
    """

    method = ""
    """The TrainConfig.method this learner implements (checked on load)."""

    def __init__(self, qnet: nn.Module, config: Config, device: torch.device | str) -> None:
        self.config = config
        self.device = torch.device(device)
        self.qnet = qnet.to(self.device)
        train = config.train
        self.optimizer = torch.optim.SGD(
            self.qnet.parameters(),
            lr=train.lr,
            momentum=train.momentum,
            weight_decay=train.weight_decay,
        )
        self.replay = PrioritizedReplay(
            train.replay_capacity,
            train.replay_alpha,
            train.replay_eps,
            seed=_stream_seed(train.seed, REPLAY_STREAM),
        )
        self.iteration = 0
        """Number of updates done."""
        self.progress = 0.0
        """Training progress in [0, 1] (anneals the importance-sampling beta to 1)."""
        self._kept: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    def q_maps(self, obs: Observation) -> np.ndarray:
        """(3, R, H, W) float32 values of every action for one observation (eval mode)."""
        return self._values(self._raw_maps(self.qnet, obs["color"], obs["height"]))

    def act(self, obs: Observation, epsilon: float, rng: np.random.Generator) -> Decision:
        """Epsilon-greedy decision over all 3 x R maps (gsctl.agents.policy).

        Reuses the maps the last update computed for this very state when
        `reuse_target_maps` is on (see the module docstring).
        """
        kept, self._kept = self._kept, None
        if (
            kept is not None
            and np.array_equal(kept[0], obs["color"])
            and np.array_equal(kept[1], obs["height"])
        ):
            return epsilon_greedy(self._values(kept[2]), epsilon, rng)
        return epsilon_greedy(self.q_maps(obs), epsilon, rng)

    def update(
        self,
        transition: Transition | None,
        progress: float | None = None,
        future: float | None = None,
    ) -> float:
        """Train on the new transition plus k replayed ones; store the new one.

        Args:
            transition: The step just taken; None makes a replay-only update of k + 1
                replayed transitions (the extra updates of `train.updates_per_step`).
            progress: Training progress in [0, 1] (e.g. episode / episodes); anneals
                beta from `replay_beta_start` to 1. None keeps the last value given.
            future: max_a Q(s', a) of the new transition as the network that acted saw
                s' (an actor's next decision); None evaluates s' here. Learners that do
                not bootstrap, and double_q, ignore it.

        Returns:
            The optimised loss: mean over the batch of weight x per-sample loss (NaN when
            a replay-only update finds the memory empty).
        """
        train = self.config.train
        if progress is not None:
            self.progress = float(progress)
        fresh = [] if transition is None else [transition]
        indices, replayed, weights = self.replay.sample(
            train.replay_batch + 1 - len(fresh), beta_at(self.progress, train.replay_beta_start)
        )
        batch = [*fresh, *replayed]
        if not batch:
            return float("nan")
        self._kept = None
        known = None if transition is None else future
        targets = torch.as_tensor(
            self._batch_targets(fresh, indices, replayed, known),
            dtype=torch.float32,
            device=self.device,
        )
        sample_weights = torch.as_tensor(
            np.concatenate([[1.0] * len(fresh), weights]), dtype=torch.float32, device=self.device
        )

        self.qnet.train()
        color_n, height_n = self.qnet.preprocess(
            np.stack([t.color for t in batch]), np.stack([t.height for t in batch])
        )
        actions = [t.action for t in batch]
        kinds, rotations, rows, cols = (
            torch.tensor([getattr(a, name) for a in actions], dtype=torch.long, device=self.device)
            for name in ("kind", "rotation", "row", "col")
        )
        maps = self.qnet.q_at(color_n, height_n, kinds, rotations)
        predicted = maps[torch.arange(len(batch), device=self.device), rows, cols]
        loss = (sample_weights * self._losses(predicted, targets)).mean()

        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()

        errors = self._errors(predicted.detach(), targets)
        self.replay.update_priorities(indices, errors[len(fresh) :])
        if transition is not None:
            label = float(targets[0]) if train.replay_targets == "stored" else None
            self.replay.add(transition, float(errors[0]), label, self.iteration)
        else:
            self._kept = None  # the kept maps belong to a replayed state, not the next one
        self.iteration += 1
        self._after_step()
        return float(loss.detach())

    def target(self, reward: float, next_obs: Observation, done: bool) -> float:
        """The value the executed pixel is trained toward."""
        raise NotImplementedError

    def _batch_targets(
        self,
        fresh: list[Transition],
        indices: np.ndarray,
        replayed: list[Transition],
        future: float | None,
    ) -> np.ndarray:
        """(B,) targets of the new transitions followed by the replayed ones.

        With `replay_targets = "recompute"` every target is computed now. With "stored" a
        replayed transition is trained toward its stored label; those without one, and
        every `label_refresh` updates the one whose label is oldest, are labelled now and
        the memory keeps the new labels.
        """
        train = self.config.train
        if train.replay_targets == "recompute":
            return self._targets([*fresh, *replayed], future)
        labels, ages = self.replay.labels(indices)
        due = np.isnan(labels)
        period = train.label_refresh
        if period > 0 and self.iteration % period == 0 and (~due).any():
            oldest = np.where(due, np.iinfo(np.int64).max, ages).argmin()
            due[oldest] = True
        relabel = [t for t, d in zip(replayed, due, strict=True) if d]
        computed = self._targets([*fresh, *relabel], future)
        labels[due] = computed[len(fresh) :]
        self.replay.set_labels(indices[due], labels[due], self.iteration)
        return np.concatenate([computed[: len(fresh)], labels]).astype(np.float32)

    def state_dict(self) -> dict[str, Any]:
        """Network, optimizer, replay (with its RNG), iteration and progress.

        Network and optimizer tensors are references, as torch's own state_dicts
        are: save or copy them before training on.
        """
        return {
            "method": self.method,
            "network": self.qnet.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "replay": self.replay.state_dict(),
            "iteration": self.iteration,
            "progress": self.progress,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore from `state_dict` output (of a learner of the same method).

        A state without "replay" keeps the current memory (a checkpoint saved without it).
        """
        if state.get("method") != self.method:
            raise ValueError(
                f"checkpoint holds a {state.get('method')!r} learner, not {self.method!r}"
            )
        self.qnet.load_state_dict(state["network"])
        self.optimizer.load_state_dict(state["optimizer"])
        if state.get("replay") is not None:
            self.replay.load_state_dict(state["replay"])
        self.iteration = int(state["iteration"])
        self.progress = float(state["progress"])
        self._kept = None

    def _raw_maps(self, net: nn.Module, color: np.ndarray, height: np.ndarray) -> np.ndarray:
        """(3, R, H, W) raw outputs of `net` for one heightmap, in eval mode."""
        net.eval()
        # Replayed states are read-only views of the memory, which torch refuses to wrap.
        color = np.asarray(color)
        color = color if color.flags.writeable else color.copy()
        with torch.no_grad():
            return np.asarray(net.q_maps(color, height), dtype=np.float32)

    def _values(self, maps: np.ndarray) -> np.ndarray:
        return maps

    def _targets(self, batch: list[Transition], future: float | None = None) -> np.ndarray:
        """(B,) targets of a batch; `future` is batch[0]'s bootstrap term when known."""
        raise NotImplementedError

    def _losses(self, predicted: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def _errors(self, predicted: torch.Tensor, targets: torch.Tensor) -> np.ndarray:
        raise NotImplementedError

    def _after_step(self) -> None:
        """Hook run after every update (target-network sync)."""


class GSLearner(PixelwiseLearner):
    """The paper's learner: pixel-wise deep Q-learning with a Huber loss.

    Reads `config.train` (gamma, lr, momentum, weight_decay, huber_delta, replay_*,
    double_q, target_sync). With double_q a target network, synced every
    `target_sync` updates, evaluates the online network's argmax in the target.

    Args:
        qnet: The Q-network.
        config: The run's configuration.
        device: Where the network lives.
    """

    method = "gs"

    def __init__(self, qnet: nn.Module, config: Config, device: torch.device | str) -> None:
        super().__init__(qnet, config, device)
        self.target_net: nn.Module | None = None
        if config.train.double_q:
            self.target_net = copy.deepcopy(self.qnet)
            self.target_net.requires_grad_(False)
            self.target_net.eval()

    def target(self, reward: float, next_obs: Observation, done: bool) -> float:
        """y = r + gamma * max over all 3 x R maps of Q(s'); y = r when s' is terminal.

        With double_q the future term is the target network's value at the online
        network's argmax.
        """
        if done:
            return float(reward)
        return float(reward) + self.config.train.gamma * self._future(
            next_obs["color"], next_obs["height"]
        )

    def sync_target(self) -> None:
        """Copy the online network into the target network (double_q only)."""
        if self.target_net is not None:
            self.target_net.load_state_dict(self.qnet.state_dict())

    def state_dict(self) -> dict[str, Any]:
        """The base state plus the target network (None without double_q)."""
        state = super().state_dict()
        state["target_network"] = None if self.target_net is None else self.target_net.state_dict()
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore; a checkpoint without a target network syncs it from the network."""
        super().load_state_dict(state)
        if self.target_net is not None:
            if state.get("target_network") is None:
                self.sync_target()
            else:
                self.target_net.load_state_dict(state["target_network"])

    def _future(self, color: np.ndarray, height: np.ndarray, keep: bool = False) -> float:
        """max_a Q(s', a) (double_q: the target network at the online argmax).

        With `keep`, the online maps are kept for the next decision on s'.
        """
        return self._bootstrap(self._online(color, height, keep), color, height)

    def _online(self, color: np.ndarray, height: np.ndarray, keep: bool = False) -> np.ndarray:
        """(3, R, H, W) online maps of s'; with `keep`, kept for the next decision on s'."""
        online = self._raw_maps(self.qnet, color, height)
        if keep and self.config.train.reuse_target_maps:
            self._kept = (color, height, online)
        return online

    def _bootstrap(self, online: np.ndarray, color: np.ndarray, height: np.ndarray) -> float:
        """max_a Q(s', a) from the online maps of s' (double_q: the target network's value
        at their argmax)."""
        if self.target_net is None:
            return float(online.max())
        best = int(np.argmax(online))
        return float(self._raw_maps(self.target_net, color, height).reshape(-1)[best])

    def best_grasp(self, color: np.ndarray, height: np.ndarray) -> float:
        """max grasp Q(s) over all rotations and pixels, current weights, eval mode (the
        grasp FCN alone)."""
        self.qnet.eval()
        color = np.asarray(color)
        color = color if color.flags.writeable else color.copy()
        with torch.no_grad():
            return float(np.max(self.qnet.q_maps(color, height, kind=GRASP)))

    def reward_of(self, t: Transition, next_online: np.ndarray | None = None) -> float:
        """The reward `t` is trained with: its stored reward, or with `train.slide_gain`
        the gain of a changing slide (see the module docstring).

        Args:
            t: the transition.
            next_online: the online maps of t's next state when already computed.
        """
        if not (self.config.train.slide_gain and changing_slide(t, self.config.rewards)):
            return float(t.reward)
        if next_online is None:
            next_online = self._online(t.next_color, t.next_height)
        after = float(np.max(next_online[GRASP]))
        return slide_gain_reward(self.best_grasp(t.color, t.height), after, self.config.rewards)

    def _targets(self, batch: list[Transition], future: float | None = None) -> np.ndarray:
        gamma = self.config.train.gamma
        if self.target_net is not None:
            future = None  # the target network's value at the argmax: only this process has it
        null_is_terminal = self.config.train.null_target == "reward"
        targets = []
        for i, t in enumerate(batch):
            if t.done or (null_is_terminal and null_action(t, self.config)):
                targets.append(self.reward_of(t))
            elif i == 0 and future is not None:
                targets.append(self.reward_of(t) + gamma * future)
            else:
                online = self._online(t.next_color, t.next_height, keep=i == 0)
                bootstrap = self._bootstrap(online, t.next_color, t.next_height)
                targets.append(self.reward_of(t, online) + gamma * bootstrap)
        return np.array(targets, dtype=np.float32)

    def _losses(self, predicted: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
        return F.huber_loss(
            predicted, targets, reduction="none", delta=self.config.train.huber_delta
        )

    def _errors(self, predicted: torch.Tensor, targets: torch.Tensor) -> np.ndarray:
        return (targets - predicted).abs().cpu().numpy()

    def _after_step(self) -> None:
        sync = self.config.train.target_sync
        if self.target_net is not None and sync > 0 and self.iteration % sync == 0:
            self.sync_target()
