"""Dreamer-v1 actor and value networks on ``(state, belief)`` (paper Appendix B.1, Table 3).

Both reuse TorchRL: the actor is TorchRL's ``DreamerActor`` (tanh-Normal, 4x200 ELU) inside a
``ProbabilisticActor``; the value is a ``ValueOperator`` over a 3x200 ELU ``MLP``. They read the
root ``"state"`` / ``"belief"`` keys, which is what ``DreamerActorLoss`` / ``DreamerValueLoss``
and :class:`~torchrl_dmwm.envs.DMWMImaginationEnv` use.

Beyond the paper, ``make_actor(..., distribution="trunc_normal")`` builds DreamerV2's continuous
actor instead: a truncated Normal on the action bounds with ``loc = tanh(·)`` and a bounded
``scale = 2 σ(·/2) + min_std`` (about 1.1 at initialisation), where Dreamer-v1's tanh-Normal
starts at scale 5, i.e. near bang-bang actions with vanishing gradients at the bounds.
"""

from __future__ import annotations

import torch
from tensordict.nn import InteractionType, TensorDictModule
from torch import nn
from torchrl.data import Bounded, TensorSpec
from torchrl.modules import (
    MLP,
    DreamerActor,
    ProbabilisticActor,
    TanhNormal,
    TruncatedNormal,
    ValueOperator,
)

#: accepted values of ``make_actor``'s ``distribution``
ACTOR_DISTRIBUTIONS = ("tanh_normal", "trunc_normal")


class TruncatedNormalParams(nn.Module):
    """DreamerV2's continuous actor head: ``(state, belief) -> (loc, scale)`` of a truncated Normal.

    ``loc = tanh(l)`` and ``scale = 2 σ(s / 2) + min_std`` from an ELU ``MLP`` on
    ``cat(state, belief)``: the scale stays in ``(min_std, 2 + min_std)``.

    Args:
        in_features: ``state_dim + belief_dim``.
        action_dim: action size.
        depth: hidden layers.
        num_cells: hidden width.
        min_std: lower bound of the scale.
    """

    def __init__(
        self, in_features: int, action_dim: int, depth: int, num_cells: int, min_std: float
    ):
        super().__init__()
        if min_std <= 0:
            raise ValueError(f"min_std must be > 0, got {min_std}.")
        self.mlp = MLP(
            in_features=in_features,
            out_features=2 * action_dim,
            depth=depth,
            num_cells=num_cells,
            activation_class=nn.ELU,
        )
        self.min_std = min_std

    def forward(self, state: torch.Tensor, belief: torch.Tensor):
        loc, scale = self.mlp(torch.cat([state, belief], -1)).chunk(2, -1)
        return loc.tanh(), 2 * torch.sigmoid(scale / 2) + self.min_std


def _check_sizes(owner: str, *, depth: int, num_cells: int) -> None:
    if depth < 0 or num_cells < 1:
        raise ValueError(
            f"{owner}: depth={depth}, num_cells={num_cells}: need depth >= 0 (hidden "
            f"layers) and num_cells >= 1."
        )


def make_actor(
    action_spec: TensorSpec,
    *,
    state_dim: int = 30,
    belief_dim: int = 200,
    depth: int = 4,
    num_cells: int = 200,
    distribution: str = "tanh_normal",
    min_std: float = 0.1,
    action_key="action",
) -> ProbabilisticActor:
    """Dreamer actor ``pi(a | state, belief)``: Dreamer-v1's tanh-Normal or DreamerV2's.

    Args:
        action_spec: the env's continuous (bounded) action spec.
        state_dim: stochastic state size.
        belief_dim: belief size.
        depth: hidden layers (Dreamer-v1: 4).
        num_cells: hidden width (Table 3: 200).
        distribution: ``"tanh_normal"`` (Dreamer-v1, the paper's; TorchRL's ``DreamerActor``)
            or ``"trunc_normal"`` (DreamerV2, :class:`TruncatedNormalParams`; not the paper's).
        min_std: lower bound of the ``"trunc_normal"`` scale (DreamerV2: 0.1).
        action_key: where the action is written.

    Returns:
        A ``ProbabilisticActor`` sampling in ``ExplorationType.RANDOM``; otherwise it returns
        the tanh of the location (tanh-Normal) or the mean of the truncated Normal.
    """
    if not isinstance(action_spec, Bounded):
        raise TypeError(
            f"the Dreamer actor needs a bounded continuous action spec, got {type(action_spec)}."
        )
    if distribution not in ACTOR_DISTRIBUTIONS:
        raise ValueError(
            f"distribution must be one of {ACTOR_DISTRIBUTIONS}, got {distribution!r}."
        )
    _check_sizes("make_actor", depth=depth, num_cells=num_cells)
    action_dim = action_spec.shape[-1]
    low, high = action_spec.space.low, action_spec.space.high
    if distribution == "trunc_normal":
        if not (torch.all(low == -1) and torch.all(high == 1)):
            raise ValueError(
                "distribution='trunc_normal' expects actions in [-1, 1] (its loc is a tanh); "
                f"got bounds {low.tolist()} .. {high.tolist()}: rescale the env's actions."
            )
        backbone = TruncatedNormalParams(
            state_dim + belief_dim, action_dim, depth, num_cells, min_std
        )
        distribution_class = TruncatedNormal
        distribution_kwargs = {"low": low, "high": high, "tanh_loc": False}
    else:
        backbone = DreamerActor(action_dim, depth=depth, num_cells=num_cells)
        with torch.no_grad():  # materialise the lazy first layer so optimisers see every weight
            backbone(torch.zeros(1, state_dim), torch.zeros(1, belief_dim))
        distribution_class = TanhNormal
        distribution_kwargs = {"low": low, "high": high, "tanh_loc": True}
    return ProbabilisticActor(
        TensorDictModule(backbone, in_keys=["state", "belief"], out_keys=["loc", "scale"]),
        in_keys=["loc", "scale"],
        out_keys=[action_key],
        spec=action_spec,
        distribution_class=distribution_class,
        distribution_kwargs=distribution_kwargs,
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
    _check_sizes("make_value", depth=depth, num_cells=num_cells)
    mlp = MLP(
        in_features=state_dim + belief_dim,
        out_features=1,
        depth=depth,
        num_cells=num_cells,
        activation_class=nn.ELU,
    )
    return ValueOperator(mlp, in_keys=["state", "belief"], out_keys=[value_key])
