"""torchrl_dmwm: the Dual-Mind World Model (DMWM, NeurIPS 2025) for TorchRL.

System 1 is a Dreamer-v1 RSSM (:class:`DMWMWorldModel`), System 2 a logic-integrated neural
network (:class:`LINN`); :class:`DMWMLoss` trains both with their feedback terms.
"""

from torchrl_dmwm.agent import DMWMAgent
from torchrl_dmwm.envs import DMWMImaginationEnv, LogicConsistency, make_env
from torchrl_dmwm.modules import (
    LINN,
    DMWMPolicy,
    DMWMWorldModel,
    make_actor,
    make_policy,
    make_value,
)
from torchrl_dmwm.objectives import DMWMLoss, DMWMOptimizers
from torchrl_dmwm.planners import GradMPCPlanner

__version__ = "0.1.0"

__all__ = [
    "DMWMAgent",
    "DMWMImaginationEnv",
    "DMWMLoss",
    "DMWMOptimizers",
    "DMWMPolicy",
    "DMWMWorldModel",
    "GradMPCPlanner",
    "LINN",
    "LogicConsistency",
    "make_actor",
    "make_env",
    "make_policy",
    "make_value",
]
