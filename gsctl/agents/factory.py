"""The learner of a configuration: the Q-network and G&S or the supervised baseline."""

from __future__ import annotations

import torch

from gsctl.agents.dqn import GSLearner
from gsctl.agents.supervised import SupervisedLearner
from gsctl.core.config import Config, ConfigError
from gsctl.model.qnet import QNetwork

Learner = GSLearner | SupervisedLearner
"""What `build_learner` returns."""


def build_learner(config: Config, device: torch.device) -> Learner:
    """A fresh Q-network (seeded by `train.seed`, pretrained trunks if asked) and the
    learner of `config.train.method` around it."""
    torch.manual_seed(config.train.seed)
    qnet = QNetwork(config.model, config.workspace.pixels)
    if config.train.pretrained:
        qnet.load_pretrained(config.train.pretrained)
    return build_learner_for(config, qnet.to(device), device)


def build_learner_for(config: Config, qnet: QNetwork, device: torch.device) -> Learner:
    """The learner of `config.train.method` around an existing Q-network.

    Raises:
        ConfigError: an unknown method, or `train.slide_gain` outside G&S with slide rewards
            (the baseline's labels have no reward to replace).
    """
    if config.train.slide_gain and (config.train.method != "gs" or not config.train.slide_rewards):
        raise ConfigError(
            "train.slide_gain: a reward of G&S's changing slides; it needs method gs and "
            "slide_rewards"
        )
    if config.train.method == "gs":
        return GSLearner(qnet, config, device)
    if config.train.method == "baseline":
        return SupervisedLearner(qnet, config, device)
    raise ConfigError(f"--method: unknown method {config.train.method!r}; expected gs or baseline")
