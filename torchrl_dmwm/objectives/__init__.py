"""Losses: DMWMLoss (S1 + S2 + feedback), the optimisers of Algorithm 1, the actor entropy."""

from torchrl_dmwm.objectives.actor_entropy import imagined_actor_entropy
from torchrl_dmwm.objectives.dmwm import DMWMLoss
from torchrl_dmwm.objectives.optim import DMWMOptimizers

__all__ = ["DMWMLoss", "DMWMOptimizers", "imagined_actor_entropy"]
