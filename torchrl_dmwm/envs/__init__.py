"""Environments: the env factory (DMC with in-env action repeat, MyoSuite, gymnasium)."""

from torchrl_dmwm.envs.dmc import ActionRepeat, DMCEnv
from torchrl_dmwm.envs.factory import (
    DMC_ACTION_REPEAT,
    DMC_TASKS,
    MYOSUITE_TASKS,
    default_action_repeat,
    make_env,
)

__all__ = [
    "DMC_ACTION_REPEAT",
    "DMC_TASKS",
    "MYOSUITE_TASKS",
    "ActionRepeat",
    "DMCEnv",
    "default_action_repeat",
    "make_env",
]

from torchrl_dmwm.envs.imagination import DMWMImaginationEnv, decode_imagination  # noqa: E402
from torchrl_dmwm.envs.logic_consistency import LogicConsistency  # noqa: E402

__all__ += ["DMWMImaginationEnv", "LogicConsistency", "decode_imagination"]
