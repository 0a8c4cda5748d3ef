"""The acting policy on the real env: posterior filter, actor, exploration noise, next belief.

At every env step the policy embeds the new observation, updates the posterior
``q(z_t | h_t, o_t)`` from the belief carried over (which already holds the previous action),
acts from a posterior sample when exploring (Dreamer's practice; or from its mean), adds
Gaussian exploration noise (``ExplorationType.RANDOM`` or none set), projects the action onto
the action spec, and computes the next belief ``h_{t+1} = f(h_t, z_t, a_t)`` from the action
actually executed (with ``z_t = 0`` at an episode's first step, as in training). The recurrent
``"state"`` / ``"belief"`` are declared with a ``TensorDictPrimer`` (zeros), so TorchRL
collectors reset them at every episode start.

The stored root ``"state"`` / ``"belief"`` of step ``t`` are the posterior at ``o_t``: the layout
TorchRL's Dreamer world model and ``DreamerActorLoss`` expect.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase, TensorDictSequential
from torch import nn
from torchrl.data import Bounded, Composite, TensorSpec, Unbounded
from torchrl.envs import TensorDictPrimer
from torchrl.envs.utils import ExplorationType, exploration_type
from torchrl.modules import AdditiveGaussianModule, MPCPlannerBase

from torchrl_dmwm.modules.rssm import prior_step
from torchrl_dmwm.modules.world_model import DMWMWorldModel


class _ActingEncoder(nn.Module):
    """The world model's encoder without dequantisation noise, for one observation at a time."""

    def __init__(self, encoder: nn.Module, obs_shape: torch.Size):
        super().__init__()
        self.encoder = encoder
        self.obs_shape = tuple(obs_shape)

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        if tuple(observation.shape[-len(self.obs_shape) :]) != self.obs_shape:
            raise ValueError(
                f"DMWMPolicy: the observation has shape {tuple(observation.shape)}, the world "
                f"model was built for {self.obs_shape} per step (another env?)."
            )
        training = self.encoder.training
        self.encoder.train(False)
        try:
            embedding, _ = self.encoder(observation)
        finally:
            self.encoder.train(training)
        return embedding


class _PosteriorFilter(nn.Module):
    """Posterior state: a sample when exploring (unless ``sample`` is off), else the mean.

    Exploring is ``ExplorationType.RANDOM`` or unset, as for TorchRL's exploration modules; any
    other type (deterministic, mode, mean, median) takes the mean.
    """

    def __init__(self, posterior: nn.Module, sample: bool = True):
        super().__init__()
        self.posterior = posterior
        self.sample = sample

    def forward(self, belief: torch.Tensor, embedding: torch.Tensor) -> torch.Tensor:
        mean, _, sample = self.posterior(belief, embedding)
        if self.sample and exploration_type() in (ExplorationType.RANDOM, None):
            return sample
        return mean


class _NextBelief(TensorDictModuleBase):
    """Belief after the executed action: ``h_{t+1} = f(h_t, z_t, a_t)`` (Eq. 1).

    Where ``"is_init"`` is set (an episode's first step) ``z_t`` is taken as 0, as the world
    model's training rollout does: it zeroes the carried state there and never encodes the reset
    observation, so the belief after the first action is ``f(0, 0, a_0)`` in both.
    """

    def __init__(self, prior: nn.Module):
        super().__init__()
        self.prior = prior
        self.in_keys = ["state", "belief", "action"]
        self.out_keys = [("next", "belief")]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        state = tensordict.get("state")
        is_init = tensordict.get("is_init", None)
        if is_init is not None:
            state = state * (~is_init).to(state.dtype)
        belief, action = tensordict.get("belief"), tensordict.get("action")
        _, _, _, belief = prior_step(self.prior, state, belief, action)
        tensordict.set(("next", "belief"), belief)
        return tensordict


def _check_action_bounds(actor: nn.Module, action_spec: TensorSpec) -> None:
    """The actor (or planner) must act within the env's action bounds.

    Raises:
        ValueError: a planner's imagination env, or an actor's own action spec (a
            ``ProbabilisticActor``'s, as :func:`make_actor` builds it), has other action bounds
            than ``action_spec``.
    """
    if not hasattr(action_spec, "space"):
        return
    if isinstance(actor, MPCPlannerBase):
        acting, what = actor.env.action_spec_unbatched, "the planner's imagination env plans"
        fix = "build it with DMWMImaginationEnv.from_world_model(world_model, env)"
    else:
        acting, what = getattr(actor, "spec", None), "the actor acts"
        if isinstance(acting, Composite):
            acting = acting.get("action", None)
        fix = "build the actor on the env's action spec (make_actor, DMWMAgent.from_env)"
    if not isinstance(acting, Bounded):
        return
    planned = acting.space
    for name in ("low", "high"):
        bound = getattr(planned, name).cpu()
        # in the acting dtype: float64 env bounds are float32 ones in the model
        wanted = getattr(action_spec.space, name).cpu().to(bound.dtype)
        if bound.shape[-1:] != wanted.shape[-1:] or not torch.equal(
            torch.broadcast_to(bound, wanted.shape), wanted
        ):
            raise ValueError(
                f"{what} within [{planned.low.tolist()}, {planned.high.tolist()}], but the "
                f"action spec's bounds are [{action_spec.space.low.tolist()}, "
                f"{action_spec.space.high.tolist()}]: {fix}."
            )


class DMWMPolicy(TensorDictSequential):
    """Collector-ready policy: filter → actor → exploration noise → next belief.

    Args:
        world_model: the :class:`DMWMWorldModel` whose encoder, posterior and prior it shares.
        actor: a TensorDict actor reading ``"state"`` / ``"belief"`` and writing ``"action"``
            (e.g. :func:`~torchrl_dmwm.modules.make_actor`).
        action_spec: the env's action spec (actions are projected onto it).
        exploration_noise: std of the additive Gaussian noise (Table 3: 0.3); 0 disables it.
        sample_posterior: when exploring, act from a sample of the posterior state (Dreamer's
            practice, the default) or, if ``False``, from its mean; the actor still samples.
    """

    def __init__(
        self,
        world_model: DMWMWorldModel,
        actor: TensorDictModule,
        action_spec: TensorSpec,
        *,
        exploration_noise: float = 0.3,
        sample_posterior: bool = True,
    ):
        if action_spec.shape[-1] != world_model.action_dim:
            raise ValueError(
                f"action spec has {action_spec.shape[-1]} dims but the world model was built "
                f"for {world_model.action_dim}."
            )
        _check_action_bounds(actor, action_spec)
        modules = [
            TensorDictModule(
                _ActingEncoder(world_model.encoder, world_model.obs_shape),
                in_keys=[world_model.obs_key],
                out_keys=["encoded_latents"],
            ),
            TensorDictModule(
                _PosteriorFilter(world_model.posterior, sample=sample_posterior),
                in_keys=["belief", "encoded_latents"],
                out_keys=["state"],
            ),
            actor,
        ]
        if exploration_noise > 0:
            modules.append(
                AdditiveGaussianModule(
                    spec=action_spec,
                    sigma_init=1.0,
                    sigma_end=1.0,
                    annealing_num_steps=1,
                    std=exploration_noise,
                )
            )
        modules.append(_NextBelief(world_model.prior))
        # Keep only what a replay buffer needs; the embedding and the actor's loc/scale are dropped.
        super().__init__(*modules, selected_out_keys=["state", "action", ("next", "belief")])
        self.state_dim = world_model.state_dim
        self.belief_dim = world_model.belief_dim
        self.action_spec = action_spec

    def make_tensordict_primer(self) -> TensorDictPrimer:
        """Zero-initialised ``"state"`` / ``"belief"``, reset by the env at episode start."""
        return TensorDictPrimer(
            state=Unbounded((self.state_dim,)),
            belief=Unbounded((self.belief_dim,)),
            default_value=0.0,
            random=False,
        )


def make_policy(
    world_model: DMWMWorldModel,
    actor: TensorDictModule,
    action_spec: TensorSpec,
    *,
    exploration_noise: float = 0.3,
    sample_posterior: bool = True,
) -> DMWMPolicy:
    """Build the acting policy; see :class:`DMWMPolicy`."""
    return DMWMPolicy(
        world_model,
        actor,
        action_spec,
        exploration_noise=exploration_noise,
        sample_posterior=sample_posterior,
    )
