"""Value regression on replayed posterior states: DreamerV3's replay critic loss.

Not in the DMWM paper (Appendix B.1 trains the value on imagined states only). A value trained
only on the actor's own imagined states is arbitrary off that distribution, and Dreamer-v1's
actor, whose gradient runs through ``v(s_H)``, then keeps to the states it already visits: on
state cartpole-swingup (cpu preset with the truncated-Normal actor) the value after ten episodes
was 21.6 after constant -1 (the actor's side) and -2.6 after +1, although the real returns of
the two are equal (``benchmarks/imagined_vs_real.py``).
Regressing the value also on the replayed posterior states, towards TD(λ) returns of the real
rewards, covers every state the replay holds (random seed episodes included), as DreamerV3 does.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torch import nn
from torchrl.objectives.value.functional import td_lambda_return_estimate


def replay_value_loss(
    value: nn.Module,
    batch: TensorDictBase,
    *,
    gamma: float,
    lmbda: float,
    bootstrap: nn.Module | None = None,
    value_key="state_value",
    reward_key="reward",
    done_key="done",
    terminated_key="terminated",
) -> torch.Tensor:
    """Mean squared error of ``v`` on replayed posterior states against their TD(λ) returns.

    The states are the posteriors ``DMWMLoss`` writes to ``("next", "state" | "belief")`` of a
    ``[B, L]`` replay batch (``s_t`` after observation ``o_{t+1}``); the target of ``v(s_t)`` for
    ``t < L - 1`` is the λ-return of the real rewards ``("next", "reward")`` of the steps that
    follow, bootstrapped with ``v`` or ``bootstrap`` (held out of the gradient) and cut at
    terminations (TorchRL's ``td_lambda_return_estimate``). A slice may cross episodes: the last
    state of an episode (``("next", done)`` set at ``t``) has no return inside its episode and is
    left out of the mean, and the returns of the states before it stop at it.

    Args:
        value: the value network (a TensorDict module writing ``value_key``).
        batch: the replay batch ``[B, L]`` after the world-model loss.
        gamma: discount.
        lmbda: λ of the returns.
        bootstrap: the network whose values bootstrap the returns, e.g. the slow value of
            :func:`~torchrl_dmwm.objectives.make_slow_value`; ``None`` bootstraps from ``value``.
        value_key: the entry ``value`` writes.
        reward_key: the reward under ``"next"`` (as ``DMWMLoss.set_keys(reward=...)``).
        done_key: the done flag under ``"next"``.
        terminated_key: the termination flag under ``"next"`` (``done_key``'s where absent).

    Returns:
        The loss, a scalar, averaged over the ``B × (L − 1)`` states less the episodes' last
        ones.
    """
    if batch.ndim < 1 or batch.shape[-1] < 2:
        raise ValueError(
            f"replay_value_loss needs a [..., L] replay batch with L >= 2, got {batch.shape}."
        )
    nxt = batch.get("next")
    missing = [k for k in ("state", "belief") if k not in nxt.keys()]
    if missing:
        raise KeyError(
            f"replay_value_loss: the batch has no ('next', {missing[0]!r}) entry; run the "
            "world-model loss on it first (it writes the posterior states)."
        )
    missing = [k for k in (reward_key, done_key) if k not in nxt.keys(include_nested=True)]
    if missing:
        raise KeyError(
            f"replay_value_loss: the batch has no ('next', {missing[0]!r}) entry; store the "
            "env's reward and done flags in the replay buffer."
        )
    states = nxt.select(*value.in_keys).detach()
    values = value(states).get(value_key)
    reward, done = nxt.get(reward_key), nxt.get(done_key)
    terminated = nxt.get(terminated_key, done)
    for key, flag in ((done_key, done), (terminated_key, terminated)):
        if flag.dtype != torch.bool:  # ~ on a uint8 flag is 255 / 254, not a mask
            raise TypeError(
                f"replay_value_loss: ('next', {key!r}) is {flag.dtype}, not torch.bool (store "
                f"the env's done flags as TorchRL writes them)."
            )
    with torch.no_grad():
        if bootstrap is not None:
            values_bootstrap = bootstrap(states.exclude(value_key)).get(value_key)
        else:
            values_bootstrap = values
        target = td_lambda_return_estimate(
            gamma,
            lmbda,
            values_bootstrap[..., 1:, :].float(),
            reward[..., 1:, :].float(),
            done[..., 1:, :],
            terminated[..., 1:, :],
        )
    within_episode = ~done[..., :-1, :]  # s_t's return would run on into the next episode
    squared = (values[..., :-1, :].float() - target).square()
    return (squared * within_episode).sum() / within_episode.sum().clamp_min(1)
