"""The paper's binary-classification baseline.

The same three FCNs x R rotations, read as affordance logits: sigmoid(Q) is the
probability that the primitive succeeds at that pixel and rotation. The
executed pixel is trained with binary cross-entropy on the logit toward a label:
    1 when a grasp placed the object in the basket, or a slide changed the scene,
    and no object left the workspace (`gsctl.core.actions.succeeded`);
    0 otherwise (a grasp whose object fell on the way counts as a failure).
There is no bootstrapping: the label looks at this step only, so the baseline
cannot value a slide by the grasp it enables except through its own label.
Replay and acting work as in GSLearner: prioritized by |label - p|, epsilon-greedy
over the affordance maps.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F

from gsctl.agents.dqn import PixelwiseLearner
from gsctl.agents.policy import Observation
from gsctl.agents.replay import Transition
from gsctl.core.actions import GRASP


class SupervisedLearner(PixelwiseLearner):
    """Binary classification of success at the executed pixel (BCE on the logit).

    Labels come from `Transition.success`; when it is None they are derived from
    the reward with `config.rewards` (grasp: reward == placed; slide: reward >
    failed). With --no-slide-rewards a changing slide earns no reward, so the
    training loop must set `success` there.

    Args:
        qnet: The Q-network (its outputs are logits here).
        config: The run's configuration (reads `train` and `rewards`).
        device: Where the network lives.
    """

    method = "baseline"

    def label(self, t: Transition) -> float:
        """1.0 when the transition's primitive succeeded, else 0.0."""
        if t.success is not None:
            return 1.0 if t.success else 0.0
        rewards = self.config.rewards
        if t.action.kind == GRASP:
            return 1.0 if t.reward >= rewards.placed else 0.0
        return 1.0 if t.reward > rewards.failed else 0.0

    def target(self, reward: float, next_obs: Observation, done: bool) -> float:
        """The label implied by a reward alone: 1 for `placed` or `slide_changed`, else 0.

        `next_obs` and `done` are unused (no bootstrapping); they keep the
        learners interchangeable. Prefer `label`, which also sees the action kind
        and the `success` flag.
        """
        rewards = self.config.rewards
        success = math.isclose(reward, rewards.placed) or (
            rewards.slide_changed > rewards.failed and math.isclose(reward, rewards.slide_changed)
        )
        return 1.0 if success else 0.0

    def _values(self, maps: np.ndarray) -> np.ndarray:
        return torch.sigmoid(torch.from_numpy(maps)).numpy()

    def _targets(self, batch: list[Transition], future: float | None = None) -> np.ndarray:
        return np.array([self.label(t) for t in batch], dtype=np.float32)

    def _losses(self, predicted: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
        return F.binary_cross_entropy_with_logits(predicted, targets, reduction="none")

    def _errors(self, predicted: torch.Tensor, targets: torch.Tensor) -> np.ndarray:
        return (targets - torch.sigmoid(predicted)).abs().cpu().numpy()
