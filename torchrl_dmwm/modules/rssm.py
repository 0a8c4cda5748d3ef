"""RSSM-S1 (paper §2.1, Eq. 1): posterior rollout over time and the prior-only step.

The cells are TorchRL's Dreamer-v1 ``RSSMPrior`` (GRU belief ``h_t = f(h_{t-1}, z_{t-1}, a_{t-1})``
and prior ``p(z_t | h_t)``) and ``RSSMPosterior`` (``q(z_t | h_t, o_t)``). What this file adds:

- :class:`RSSMPosteriorRollout`, a rollout over a ``[..., T]`` replay slice on plain tensors (no
  per-step TensorDict traffic) that resets belief and state to zero where ``is_init`` is set, so
  an episode boundary inside a slice does not leak the previous episode's latent state;
- :class:`RSSMPriorStep`, the prior-only transition for imagination and planning, and
  :func:`prior_step`, one prior transition on tensors of any leading batch shape (TorchRL's GRU
  cell takes at most one batch dim).
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.modules import RSSMPosterior, RSSMPrior


def _require(tensordict: TensorDictBase, key, owner: str) -> torch.Tensor:
    value = tensordict.get(key, None)
    if value is None:
        raise KeyError(f"{owner}: the input TensorDict has no entry {key!r}.")
    return value


def prior_step(
    prior: RSSMPrior, state: torch.Tensor, belief: torch.Tensor, action: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """``prior(state, belief, action)`` (Eq. 1's transition) for any batch shape, ``[]`` too.

    Returns:
        ``(prior_mean, prior_std, prior_state, next_belief)``, each ``[*batch, dim]``.
    """
    batch = state.shape[:-1]
    if len(batch) == 1:
        return prior(state, belief, action)
    flat = (x.reshape(-1, x.shape[-1]) for x in (state, belief, action))
    return tuple(out.reshape(*batch, out.shape[-1]) for out in prior(*flat))


class RSSMPosteriorRollout(TensorDictModuleBase):
    """Filter a replay slice through the RSSM: priors and posteriors at every step.

    At step ``t`` the prior consumes ``(state_t, belief_t, action_t)`` and the posterior the
    embedding of the next observation, following TorchRL's Dreamer layout: outputs live under
    ``"next"``. The rollout starts from zeros (PlaNet / Dreamer-v1 practice: stored beliefs are
    stale once the model has moved on) or, with ``start="stored"``, from the batch's root
    ``"state"`` / ``"belief"`` at the first step, as TorchRL's ``RSSMRollout`` does.

    Args:
        prior: TorchRL ``RSSMPrior``.
        posterior: TorchRL ``RSSMPosterior``.
        start: ``"zeros"`` (default) or ``"stored"``.
        reset_key: boolean ``[..., T, 1]`` entry marking the first step of an episode; where it
            is set, the carried belief and state are zeroed before the step. ``None`` disables it.
    """

    def __init__(
        self,
        prior: RSSMPrior,
        posterior: RSSMPosterior,
        *,
        start: str = "zeros",
        reset_key="is_init",
    ):
        super().__init__()
        if start not in ("zeros", "stored"):
            raise ValueError(f"start must be 'zeros' or 'stored', got {start!r}.")
        self.prior = prior
        self.posterior = posterior
        self.start = start
        self.reset_key = reset_key
        self.in_keys = ["action", ("next", "encoded_latents")]
        if start == "stored":
            self.in_keys += ["state", "belief"]
        if reset_key is not None:
            self.in_keys.append(reset_key)
        self.out_keys = [
            ("next", "prior_mean"),
            ("next", "prior_std"),
            ("next", "belief"),
            ("next", "posterior_mean"),
            ("next", "posterior_std"),
            ("next", "state"),
        ]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Run the rollout and write the ``("next", ...)`` entries in place."""
        name = type(self).__name__
        if tensordict.ndim < 1:
            raise ValueError(f"{name}: expected a TensorDict with a time dimension, got batch [].")
        if tensordict.ndim != 2:  # TorchRL's GRUCell takes [N, ...]: run on [prod(batch), T]
            flat = self.forward(tensordict.reshape(-1, tensordict.shape[-1]))
            for key in self.out_keys:
                value = flat.get(key)
                tensordict.set(key, value.reshape(*tensordict.shape, *value.shape[2:]))
            return tensordict
        action = _require(tensordict, "action", name)
        embedding = _require(tensordict, ("next", "encoded_latents"), name)
        reset = None
        if self.reset_key is not None:
            reset = tensordict.get(self.reset_key, None)
        if reset is not None and reset.shape != (*tensordict.shape, 1):
            raise ValueError(
                f"{name}: {self.reset_key!r} has shape {tuple(reset.shape)}, expected "
                f"{(*tensordict.shape, 1)} (the batch size + (1,), as TorchRL's envs write it)."
            )
        *batch, steps = tensordict.batch_size
        state_dim = self.prior.state_dim
        belief_dim = self.prior.rnn_hidden_dim
        if self.start == "stored":
            state = _require(tensordict, "state", name)[..., 0, :]
            belief = _require(tensordict, "belief", name)[..., 0, :]
        else:
            state = embedding.new_zeros(*batch, state_dim)
            belief = embedding.new_zeros(*batch, belief_dim)
        keep = None if reset is None else (~reset.bool()).to(embedding.dtype)
        posterior_step = self._posterior_step(embedding)
        outputs = []
        for t in range(steps):
            if keep is not None:
                state = state * keep[..., t, :]
                belief = belief * keep[..., t, :]
            prior_mean, prior_std, _, belief = self.prior(state, belief, action[..., t, :])
            post_mean, post_std, state = posterior_step(belief, t)
            outputs.append((prior_mean, prior_std, belief, post_mean, post_std, state))
        for key, values in zip(self.out_keys, zip(*outputs, strict=True), strict=True):
            tensordict.set(key, torch.stack(values, -2))
        return tensordict

    def _posterior_step(self, embedding: torch.Tensor):
        """Posterior ``q(z_t | h_t, e_t)`` as a function of ``(belief, t)``.

        TorchRL's ``RSSMPosterior`` applies one ``Linear`` to ``cat(belief, embedding)``. Its
        embedding half does not depend on the recurrence, so it is computed for every step in
        one matmul before the loop; the loop only multiplies the belief half. Same maths, same
        random draws as calling the posterior step by step.
        """
        projector = self.posterior.obs_rnn_to_post_projector
        first = projector[0]
        belief_dim = self.prior.rnn_hidden_dim
        if not isinstance(first, torch.nn.Linear) or isinstance(
            first, torch.nn.modules.lazy.LazyModuleMixin
        ):
            return lambda belief, t: self.posterior(belief, embedding[..., t, :])
        weight_belief = first.weight[:, :belief_dim]
        embedded = torch.nn.functional.linear(embedding, first.weight[:, belief_dim:], first.bias)
        # unbind once: its backward is one stack, where indexing per step would allocate and
        # zero-fill a full-size gradient at every step
        embedded = embedded.unbind(-2)
        rest = projector[1:]

        def step(belief: torch.Tensor, t: int):
            hidden = torch.nn.functional.linear(belief, weight_belief) + embedded[t]
            mean, std = rest(hidden)
            return mean, std, mean + torch.randn_like(std) * std

        return step


class RSSMPriorStep(TensorDictModuleBase):
    """One prior transition ``(state, belief, action) -> (next belief, prior state)``.

    Used by the imagination env and by Grad-MPC. Writes the next ``"state"`` and ``"belief"``
    (and the prior's ``"prior_mean"`` / ``"prior_std"``) under ``out_prefix`` (``()`` for
    the root, ``("next",)`` for TorchRL's step layout).

    Args:
        prior: TorchRL ``RSSMPrior``.
        out_prefix: tuple of keys the outputs are nested under.
        sample: sample the prior state (``True``) or take its mean.
    """

    def __init__(self, prior: RSSMPrior, *, out_prefix: tuple = (), sample: bool = True):
        super().__init__()
        self.prior = prior
        self.sample = sample
        self.in_keys = ["state", "belief", "action"]
        prefix = tuple(out_prefix)
        self.out_keys = [
            prefix + ("prior_mean",) if prefix else "prior_mean",
            prefix + ("prior_std",) if prefix else "prior_std",
            prefix + ("state",) if prefix else "state",
            prefix + ("belief",) if prefix else "belief",
        ]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Step the prior and write its outputs."""
        name = type(self).__name__
        state, belief, action = (_require(tensordict, key, name) for key in self.in_keys)
        prior_mean, prior_std, prior_state, next_belief = prior_step(
            self.prior, state, belief, action
        )
        if not self.sample:
            prior_state = prior_mean
        for key, value in zip(
            self.out_keys, (prior_mean, prior_std, prior_state, next_belief), strict=True
        ):
            tensordict.set(key, value)
        return tensordict
