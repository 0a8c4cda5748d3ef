"""Losses: DMWMLoss (S1 + S2 + feedback), the optimisers of Algorithm 1, actor-critic extras."""

from torchrl_dmwm.objectives.actor_entropy import imagined_actor_entropy
from torchrl_dmwm.objectives.dmwm import DMWMLoss
from torchrl_dmwm.objectives.optim import DMWMOptimizers
from torchrl_dmwm.objectives.replay_value import replay_value_loss
from torchrl_dmwm.objectives.slow_value import make_slow_value

__all__ = [
    "DMWMLoss",
    "DMWMOptimizers",
    "imagined_actor_entropy",
    "make_slow_value",
    "replay_value_loss",
]
