"""Losses: DMWMLoss (S1 + S2 + feedback) and the optimisers of Algorithm 1."""

from torchrl_dmwm.objectives.dmwm import DMWMLoss
from torchrl_dmwm.objectives.optim import DMWMOptimizers

__all__ = ["DMWMLoss", "DMWMOptimizers"]
