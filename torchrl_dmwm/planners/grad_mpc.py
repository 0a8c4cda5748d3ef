"""GradMPCPlanner: DMWM-GD, gradient-based MPC in the world model (Appendix B.2, Algorithm 2).

``J`` candidate action sequences of length ``H`` are sampled around the previous plan (shifted
by one step: warm start), imagined through the world model's prior, scored by their predicted
return, and improved by ``I`` steps of gradient **ascent** on that return with a piecewise step
size (Table 3: 0.1 → 0.01 → 0.005 → 0.0001). The first action of the best candidate is taken.
The paper writes the update as ``a ← a − η∇R`` while maximising ``R``; the ascent direction is
used here (docs/DESIGN.md §2).

Two departures from Algorithm 2's plain gradient step, both switchable: the steps are Adam's
(``optimizer="adam"``: each action moves by about ``η``, whatever the scale of the return; the
plain step ``a ← a + η∇R``, with the ascent sign, is ``optimizer="sgd"``), and each candidate
keeps its best iterate (``keep_best``). On a trained cartpole-balance model ``|∂R/∂a|`` is
100-250, so the plain step of 0.1 moves an action by 10-25 and throws every candidate onto the
bounds: the planned return fell below that of the first draws (``benchmarks/plan_checkpoint.py``,
README).
"""

from __future__ import annotations

import numbers
from collections.abc import Mapping, Sequence

import torch
from tensordict import TensorDictBase, unravel_key
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import TensorSpec
from torchrl.envs import EnvBase
from torchrl.modules.planners import MPCPlannerBase

from torchrl_dmwm.envs.imagination import DMWMImaginationEnv
from torchrl_dmwm.modules.world_model import DMWMWorldModel

OPTIMIZERS = ("adam", "sgd")

# the training script's ``planner.*`` entries (examples/dmwm_config.py) -> keyword arguments
CONFIG_ARGS = {
    "horizon": "planning_horizon",
    "candidates": "num_candidates",
    "iterations": "optim_steps",
    "init_std": "init_std",
    "optimizer": "optimizer",
    "keep_best": "keep_best",
}


def _is_int(value) -> bool:
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


def _check_value(value: nn.Module, env: DMWMImaginationEnv) -> None:
    """The value must map one ``(state, belief)`` of ``env``'s world model to one number."""
    state = torch.zeros(1, env.state_dim, device=env.device)
    belief = torch.zeros(1, env.belief_dim, device=env.device)
    try:
        with torch.no_grad():
            out = value(state, belief)
    except RuntimeError as error:
        raise ValueError(
            f"GradMPCPlanner: the value does not take this world model's state "
            f"({env.state_dim}) and belief ({env.belief_dim}): {error}"
        ) from error
    if not isinstance(out, torch.Tensor) or out.shape != (1, 1):
        shape = tuple(out.shape) if isinstance(out, torch.Tensor) else type(out).__name__
        raise ValueError(f"GradMPCPlanner: the value must give [N, 1] values, got {shape}.")


class GradMPCPlanner(MPCPlannerBase):
    """Gradient-based MPC planner over a :class:`DMWMImaginationEnv` (DMWM-GD).

    Reads the current posterior ``"state"`` / ``"belief"`` (e.g. inside
    :func:`~torchrl_dmwm.modules.make_policy`, which filters the observation first) and writes
    ``"action"``. The imagined rollout runs on plain tensors through the env's prior and reward
    head (prior means: the return is a smooth function of the actions); an optional value
    network bootstraps the return at the horizon. At an episode's first step (``"is_init"``
    set) the imagined transition takes ``z = 0`` with the given belief, as the acting policy's
    next belief and the world model's training rollout do.

    Args:
        env: the imagination env of the world model to plan in.

    Keyword Args:
        planning_horizon: ``H``, imagined steps per candidate.
        num_candidates: ``J`` (Table 3: 1000).
        optim_steps: ``I`` gradient iterations (Table 3: 40).
        step_sizes: step sizes of ``I`` equal stages of the iterations (Table 3).
        init_std: std of the candidates around the warm-start mean (the centre of the action
            bounds without a plan), in units of the bounds' half width.
        gamma: discount of the imagined return.
        value: optional value ``v(state, belief) -> [..., 1]`` added as ``gamma^H v(s_H)``: the
            ``ValueOperator`` of :func:`~torchrl_dmwm.modules.make_value` or its MLP (any
            ``nn.Module`` called with ``(state, belief)``; TorchRL's ``MLP`` concatenates them).
        warm_start: sample around the previous plan shifted by one step; the plan is dropped
            where ``"is_init"`` is set and whenever the batch shape or the device changes.
        optimizer: ``"adam"`` (Adam steps, ``step_sizes`` as its learning rates) or ``"sgd"``
            (the paper's plain step ``a ← a + η ∇R``, ascent sign).
        keep_best: score every iterate and keep each candidate's best (the scores come with
            the gradients, so this costs no extra rollout); ``False`` takes the last iterates.
        action_key: where the action is written.

    Examples:
        >>> imagination = DMWMImaginationEnv.from_world_model(world_model, env)  # doctest: +SKIP
        >>> planner = GradMPCPlanner(imagination, num_candidates=64)  # doctest: +SKIP
        >>> policy = make_policy(world_model, planner, env.action_spec)  # doctest: +SKIP
    """

    def __init__(
        self,
        env: DMWMImaginationEnv,
        *,
        planning_horizon: int = 12,
        num_candidates: int = 1000,
        optim_steps: int = 40,
        step_sizes: Sequence[float] = (0.1, 0.01, 0.005, 0.0001),
        init_std: float = 0.3,
        gamma: float = 0.99,
        value: nn.Module | None = None,
        warm_start: bool = True,
        optimizer: str = "adam",
        keep_best: bool = True,
        action_key="action",
    ):
        if not isinstance(env, DMWMImaginationEnv):
            raise TypeError(f"GradMPCPlanner needs a DMWMImaginationEnv, got {type(env).__name__}.")
        if optimizer not in OPTIMIZERS:
            raise ValueError(
                f"GradMPCPlanner: optimizer must be one of {OPTIMIZERS}, got {optimizer!r}."
            )
        counts = dict(planning_horizon=planning_horizon, num_candidates=num_candidates)
        counts["optim_steps"] = optim_steps
        flags = dict(warm_start=warm_start, keep_best=keep_best)
        if bad := [f"{k}={v!r}" for k, v in counts.items() if not _is_int(v)] + [
            f"{k}={v!r}" for k, v in flags.items() if not isinstance(v, bool)
        ]:
            raise TypeError(
                f"GradMPCPlanner: {', '.join(bad)}: the counts must be ints and the flags bools."
            )
        if planning_horizon < 1 or num_candidates < 1 or optim_steps < 0 or not step_sizes:
            raise ValueError(
                "planning_horizon and num_candidates must be >= 1, optim_steps >= 0, "
                "and step_sizes non-empty."
            )
        if not all(s > 0 for s in step_sizes) or not init_std >= 0 or not 0 < gamma <= 1:
            raise ValueError(
                f"GradMPCPlanner: need step_sizes > 0, init_std >= 0 and 0 < gamma <= 1, got "
                f"step_sizes={tuple(step_sizes)}, init_std={init_std}, gamma={gamma}."
            )
        super().__init__(env, action_key=action_key)
        self.in_keys = ["state", "belief", "is_init"]  # is_init: z = 0 and a fresh plan
        self.planning_horizon = planning_horizon
        self.num_candidates = num_candidates
        self.optim_steps = optim_steps
        self.step_sizes = tuple(float(s) for s in step_sizes)
        self.init_std = init_std
        self.gamma = gamma
        if isinstance(value, TensorDictModule):
            if [unravel_key(k) for k in value.in_keys] != ["state", "belief"]:
                raise ValueError(
                    f"GradMPCPlanner: the value must read ['state', 'belief'], got in_keys "
                    f"{value.in_keys}."
                )
            value = value.module
        if value is not None:
            _check_value(value, env)
        self.value = value
        self.warm_start = warm_start
        self.optimizer = optimizer
        self.keep_best = keep_best
        self._plan: torch.Tensor | None = None

    @classmethod
    def from_config(
        cls,
        planner: Mapping,
        world_model: DMWMWorldModel,
        env: EnvBase | None = None,
        *,
        value: nn.Module | None = None,
        gamma: float | None = None,
    ) -> GradMPCPlanner:
        """The planner of the training script's ``planner.*`` config, over ``world_model``.

        Args:
            planner: the ``planner`` entries (``horizon``, ``candidates``, ``iterations``,
                ``init_std``, ``optimizer``, ``keep_best``, ``value_bootstrap``); those it
                lacks (a checkpoint of an earlier version) take the planner's defaults, and
                any other entry (a typo, or a later version's field) raises a ValueError.
            world_model: the :class:`~torchrl_dmwm.modules.DMWMWorldModel` to plan in.
            env: the real env, for the action spec.
            value: the learned value, used where ``value_bootstrap`` (default true).
            gamma: discount of the imagined return (the run's ``actor_critic.gamma``).
        """
        unknown = set(planner) - set(CONFIG_ARGS) - {"value_bootstrap"}
        if unknown:
            raise ValueError(
                f"GradMPCPlanner.from_config: unknown planner entries {sorted(unknown)}."
            )
        options = {arg: planner[key] for key, arg in CONFIG_ARGS.items() if key in planner}
        if gamma is not None:
            options["gamma"] = gamma
        bootstrap = planner.get("value_bootstrap", True)
        if not isinstance(bootstrap, bool):
            raise TypeError(f"GradMPCPlanner.from_config: value_bootstrap={bootstrap!r}: a bool.")
        if not bootstrap:
            value = None
        imagination = DMWMImaginationEnv.from_world_model(world_model, env)
        return cls(imagination, value=value, **options)

    @property
    def action_spec(self) -> TensorSpec:
        """The imagination env's action spec, read at each call.

        Actions are projected on the bounds the env has now (``set_specs_from_env`` may come
        after the planner is built), the bounds the candidates were optimised in.
        """
        return self.env.action_spec

    @action_spec.setter
    def action_spec(self, spec: TensorSpec) -> None:
        # MPCPlannerBase.__init__ stores env.action_spec; any other spec would plan in one set
        # of bounds and project on another
        if spec is not self.env.action_spec:
            raise AttributeError(
                "GradMPCPlanner.action_spec is its imagination env's: set the env's action spec "
                "(DMWMImaginationEnv.set_specs_from_env) instead."
            )

    def reset_plan(self) -> None:
        """Forget the warm-start plan (e.g. between evaluation episodes)."""
        self._plan = None

    def step_size(self, iteration: int) -> float:
        """Step size of ``iteration``: ``step_sizes`` spread over equal stages of the run."""
        stage = iteration * len(self.step_sizes) // max(self.optim_steps, 1)
        return self.step_sizes[min(stage, len(self.step_sizes) - 1)]

    def imagined_return(
        self, state: torch.Tensor, belief: torch.Tensor, actions: torch.Tensor
    ) -> torch.Tensor:
        """``sum_k gamma^k r(s_{k+1}) (+ gamma^H v(s_H))`` of ``actions [..., H, A]``, ``[...]``.

        Predicted terminations (a continuation head) are not used: every imagined step counts,
        as in Algorithm 2.
        """
        prior, reward_net = self.env.prior, self.env.reward_net
        batch = actions.shape[:-2]  # GRUCell takes one batch dim: flatten, then restore
        state, belief = state.reshape(-1, state.shape[-1]), belief.reshape(-1, belief.shape[-1])
        actions = actions.reshape(-1, *actions.shape[-2:])
        total = actions.new_zeros(actions.shape[0])
        discount = 1.0
        for k in range(actions.shape[-2]):
            mean, _, _, belief = prior(state, belief, actions[..., k, :])
            state = mean
            total = total + discount * reward_net(torch.cat([state, belief], -1)).squeeze(-1)
            discount *= self.gamma
        if self.value is not None:
            total = total + discount * self.value(state, belief).squeeze(-1)
        return total.reshape(batch)

    def _best(
        self,
        returns: torch.Tensor,
        candidates: torch.Tensor,
        best_returns: torch.Tensor | None,
        best_candidates: torch.Tensor | None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Each candidate's best iterate so far (with ``keep_best``), else the latest one.

        ``candidates`` are updated in place afterwards: what is kept is a copy.
        """
        if best_returns is None or not self.keep_best:
            return returns, candidates.clone()
        improved = returns > best_returns
        return (
            torch.where(improved, returns, best_returns),
            torch.where(improved[..., None, None], candidates, best_candidates),
        )

    def planning(self, tensordict: TensorDictBase) -> torch.Tensor:
        """Optimise the candidates and return the best one's first action, ``[..., A]``."""
        for key in ("state", "belief"):
            if tensordict.get(key, None) is None:
                raise KeyError(f"GradMPCPlanner: the input TensorDict has no entry {key!r}.")
        batch = tensordict.batch_size
        spec = self.env.action_spec_unbatched  # [A] bounds, whatever the env's batch size
        low, high = spec.space.low, spec.space.high
        # an Unbounded spec holds finfo's extremes, whose width overflows: no bound there
        finite = (high - low).isfinite()
        centre = torch.where(finite, (low + high) / 2, 0.0)
        half_width = torch.where(finite, (high - low) / 2, 1.0)
        shape = (*batch, self.num_candidates, self.planning_horizon, *spec.shape[-1:])
        is_init = tensordict.get("is_init", None)
        mean = centre.expand(*batch, 1, *shape[-2:])
        previous = self._plan
        if previous is not None and (previous.shape[:-2] != batch or previous.device != low.device):
            previous = None  # another batch, or the planner was moved: start afresh
        if self.warm_start and previous is not None:
            shifted = torch.cat([previous[..., 1:, :], centre.expand_as(previous[..., :1, :])], -2)
            if is_init is not None:  # a new episode: no plan to carry on
                shifted = torch.where(is_init.bool().reshape(*batch, 1, 1), centre, shifted)
            mean = shifted.unsqueeze(-3)
        noise = torch.randn(shape, device=low.device)
        candidates = (mean + self.init_std * half_width * noise).clamp(low, high)
        state = tensordict.get("state")
        if is_init is not None:  # an episode's first transition takes z = 0 (see above)
            state = state * (~is_init.bool()).to(state.dtype)
        state = state.unsqueeze(-2).expand(*shape[:-2], -1)
        belief = tensordict.get("belief").unsqueeze(-2).expand(*shape[:-2], -1)
        inference = torch.is_inference_mode_enabled()
        with torch.inference_mode(False), torch.enable_grad():
            if inference:  # inference tensors cannot enter autograd: plan on normal copies
                candidates, state, belief = candidates.clone(), state.clone(), belief.clone()
            candidates = candidates.detach().requires_grad_(True)
            adam = None
            if self.optimizer == "adam":
                adam = torch.optim.Adam([candidates], maximize=True)
            best_returns, best_candidates = None, None
            for iteration in range(self.optim_steps):
                returns = self.imagined_return(state, belief, candidates)
                (grad,) = torch.autograd.grad(returns.sum(), candidates)
                if self.keep_best:
                    best_returns, best_candidates = self._best(
                        returns.detach(), candidates.detach(), best_returns, best_candidates
                    )
                step = self.step_size(iteration)
                with torch.no_grad():
                    if adam is None:
                        candidates += step * grad
                    else:
                        candidates.grad = grad
                        adam.param_groups[0]["lr"] = step
                        adam.step()
                    candidates.clamp_(low, high)
        with torch.no_grad():
            candidates = candidates.detach()
            returns = self.imagined_return(state, belief, candidates)
            best_returns, best_candidates = self._best(
                returns, candidates, best_returns, best_candidates
            )
        best = best_returns.argmax(-1)
        index = best.reshape(*batch, 1, 1, 1).expand(*batch, 1, *shape[-2:])
        plan = best_candidates.gather(-3, index).squeeze(-3)
        self._plan = plan
        return plan[..., 0, :]
