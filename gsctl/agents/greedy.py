"""The greedy learned policy: the paper's Eq. 3 over a Q-network's maps after the rules.

With no rule it is exactly the paper's policy, the argmax over all 3 x R pixel-wise maps.
The evaluation rules of gsctl.agents.rules mask some actions and may choose instead of
the argmax; see that module for the order.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol

import numpy as np

from gsctl.agents.policy import Decision, Observation, greedy_action
from gsctl.agents.rules import Rule, RuledPolicy, apply_rules, choose


class QMaps(Protocol):
    """Anything that gives (3, R, H, W) Q maps for a heightmap pair (gsctl.model.QNetwork)."""

    def q_maps(self, color: np.ndarray, height: np.ndarray) -> np.ndarray:
        """Q maps of a (H, W, 3) uint8 colour and (H, W) float32 height heightmap."""
        ...


class GreedyQPolicy(RuledPolicy):
    """Acts at Eq. 3's argmax of a Q-network's maps after `rules` (none: the paper's way).

    Keeps the last maps, before any rule, for pictures (`last_q`).

    Args:
        qnet: gives the Q maps of an observation.
        rules: evaluation rules, in the order they apply (gsctl.agents.rules.RuleSet.build).
    """

    def __init__(self, qnet: QMaps, rules: Sequence[Rule] = ()) -> None:
        self.qnet = qnet
        self.rules = list(rules)
        self.last_q: np.ndarray | None = None

    def act(self, obs: Observation, rng: np.random.Generator) -> Decision:
        """The greedy decision for one observation (rng unused: it is deterministic)."""
        q = self.qnet.q_maps(obs["color"], obs["height"])
        self.last_q = q
        allowed = apply_rules(self.rules, q, obs)
        action, value = choose(self.rules, allowed) or greedy_action(allowed)
        return Decision(action, value, False)
