"""Dreamer-v1 actor and value networks on ``(state, belief)`` (paper Appendix B.1, Table 3).

Both reuse TorchRL: the actor is TorchRL's ``DreamerActor`` (tanh-Normal, 4x200 ELU) inside a
``ProbabilisticActor``; the value is a ``ValueOperator`` over a 3x200 ELU ``MLP``. They read the
root ``"state"`` / ``"belief"`` keys, which is what ``DreamerActorLoss`` / ``DreamerValueLoss``
and :class:`~torchrl_dmwm.envs.DMWMImaginationEnv` use.
"""

from __future__ import annotations

import torch
from tensordict.nn import InteractionType, TensorDictModule
from torch import nn
from torchrl.data import Bounded, TensorSpec
from torchrl.modules import MLP, DreamerActor, ProbabilisticActor, TanhNormal, ValueOperator


def make_actor(
    action_spec: TensorSpec,
    *,
    state_dim: int = 30,
    belief_dim: int = 200,
    depth: int = 4,
    num_cells: int = 200,
    action_key="action",
) -> ProbabilisticActor:
    """Dreamer-v1 tanh-Normal actor ``pi(a | state, belief)``.

    Args:
        action_spec: the env's continuous (bounded) action spec.
        state_dim: stochastic state size.
        belief_dim: belief size.
        depth: hidden layers (Dreamer-v1: 4).
        num_cells: hidden width (Table 3: 200).
        action_key: where the action is written.

    Returns:
        A ``ProbabilisticActor`` sampling in ``ExplorationType.RANDOM`` and returning the
        tanh of the mean otherwise.
    """
    if not isinstance(action_spec, Bounded):
        raise TypeError(
            f"the Dreamer actor needs a bounded continuous action spec, got {type(action_spec)}."
        )
    action_dim = action_spec.shape[-1]
    backbone = DreamerActor(action_dim, depth=depth, num_cells=num_cells)
    with torch.no_grad():  # materialise the lazy first layer so optimisers see every parameter
        backbone(torch.zeros(1, state_dim), torch.zeros(1, belief_dim))
    return ProbabilisticActor(
        TensorDictModule(backbone, in_keys=["state", "belief"], out_keys=["loc", "scale"]),
        in_keys=["loc", "scale"],
        out_keys=[action_key],
        spec=action_spec,
        distribution_class=TanhNormal,
        distribution_kwargs={
            "low": action_spec.space.low,
            "high": action_spec.space.high,
            "tanh_loc": True,
        },
        default_interaction_type=InteractionType.RANDOM,
    )


def make_value(
    *,
    state_dim: int = 30,
    belief_dim: int = 200,
    depth: int = 3,
    num_cells: int = 200,
    value_key="state_value",
) -> ValueOperator:
    """Dreamer-v1 value network ``v(state, belief)`` (3x200 ELU)."""
    mlp = MLP(
        in_features=state_dim + belief_dim,
        out_features=1,
        depth=depth,
        num_cells=num_cells,
        activation_class=nn.ELU,
    )
    return ValueOperator(mlp, in_keys=["state", "belief"], out_keys=[value_key])
