"""Real episodes of a trained agent, as one padded ``[E, T]`` TensorDict.

Every metric of :mod:`torchrl_dmwm.evaluation.metrics` reads this layout: TorchRL's rollout keys
(``"action"``, ``"is_init"``, ``("next", obs_key)``, ``("next", "reward")``, ...) stacked over
``E`` episodes and padded at the end to the longest one, plus a boolean ``"mask"`` ``[E, T]``
that is ``True`` on the real steps.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase, pad
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import EnvBase, TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type

__all__ = ["MASK_KEY", "collect_episodes", "episode_returns", "stack_episodes"]

#: Key of the ``[E, T]`` boolean mask of real (non-padded) steps.
MASK_KEY = "mask"

_DEFAULT_MAX_STEPS = 10_000


def _has_recurrent_primer(env: EnvBase) -> bool:
    keys = set(env.full_state_spec.keys(True)) | set(env.full_observation_spec.keys(True))
    return "state" in keys and "belief" in keys


def stack_episodes(episodes: list[TensorDictBase]) -> TensorDict:
    """Stack ``[T_i]`` episode TensorDicts into one ``[E, max T_i]`` TensorDict with a mask.

    Args:
        episodes: one 1-D TensorDict per episode (e.g. ``env.rollout(...)`` outputs).

    Returns:
        The episodes padded with zeros at the end, with ``"mask"`` ``[E, T]`` marking real steps.

    Raises:
        ValueError: if ``episodes`` is empty or an episode is not one-dimensional.
    """
    if not episodes:
        raise ValueError("stack_episodes needs at least one episode.")
    if any(ep.ndim != 1 for ep in episodes):
        raise ValueError("every episode must be a 1-D [T] TensorDict.")
    length = max(ep.shape[0] for ep in episodes)
    padded = []
    for ep in episodes:
        ep = ep.to_tensordict() if not isinstance(ep, TensorDict) else ep.clone(recurse=False)
        mask = torch.ones(ep.shape[0], dtype=torch.bool, device=ep.device)
        ep.set(MASK_KEY, mask)
        if ep.shape[0] < length:
            ep = pad(ep, [0, length - ep.shape[0]])
        padded.append(ep)
    return torch.stack(padded)


@torch.no_grad()
def collect_episodes(
    env: EnvBase,
    policy: TensorDictModuleBase,
    n_episodes: int,
    *,
    max_steps: int | None = None,
    exploration: ExplorationType = ExplorationType.DETERMINISTIC,
) -> TensorDict:
    """Run ``n_episodes`` episodes of ``policy`` in ``env``, deterministic by default.

    The policy acts under ``exploration``, by default ``ExplorationType.DETERMINISTIC`` (for a
    :class:`DMWMPolicy`: posterior mean, actor mean, no exploration noise), and without
    gradients; ``ExplorationType.RANDOM`` plays the exploration policy of training collection
    (posterior and actor samples, the policy's noise), drawing from torch's global generator.
    If ``env`` does not already carry the recurrent ``"state"`` / ``"belief"`` entries, the
    policy's ``make_tensordict_primer()`` is appended to a wrapper of ``env`` (``env`` itself is not
    modified), so the latent state is reset at every episode start.

    Args:
        env: a single (non-batched) TorchRL env, e.g. from :func:`~torchrl_dmwm.envs.make_env`.
        policy: e.g. ``make_policy(agent.world_model, agent.actor, agent.action_spec,
            exploration_noise=0)``.
        n_episodes: number of episodes.

    Keyword Args:
        max_steps: cap on the agent steps of one episode; ``None`` lets the env end it (its
            time limit), with a safety cap of 10 000 steps.
        exploration: the exploration type the policy acts under.

    Returns:
        A ``[E, T]`` TensorDict padded to the longest episode, with ``"mask"`` (see
        :func:`stack_episodes`).

    Examples:
        >>> from torchrl_dmwm.envs import make_env
        >>> from torchrl_dmwm.modules.policy import make_policy
        >>> env = make_env("cartpole-swingup", seed=1, max_episode_steps=20)
        >>> # agent = DMWMAgent.from_checkpoint("run/checkpoints/last.pt")
        >>> # policy = make_policy(agent.world_model, agent.actor, agent.action_spec,
        >>> #                      exploration_noise=0)
        >>> # episodes = collect_episodes(env, policy, 3)   # [3, 20]
    """
    if n_episodes < 1:
        raise ValueError(f"n_episodes must be >= 1, got {n_episodes}.")
    if env.batch_size != torch.Size([]):
        raise ValueError(f"collect_episodes needs an unbatched env, got {tuple(env.batch_size)}.")
    if not _has_recurrent_primer(env) and hasattr(policy, "make_tensordict_primer"):
        env = TransformedEnv(env, policy.make_tensordict_primer(), auto_unwrap=False)
    steps = _DEFAULT_MAX_STEPS if max_steps is None else int(max_steps)
    if steps < 1:
        raise ValueError(f"max_steps must be >= 1, got {max_steps}.")
    episodes = []
    with set_exploration_type(exploration):
        for _ in range(n_episodes):
            episodes.append(env.rollout(steps, policy, break_when_any_done=True, auto_reset=True))
    return stack_episodes(episodes)


def episode_returns(episodes: TensorDictBase) -> torch.Tensor:
    """Undiscounted return of every episode, ``[E]`` (padded steps excluded)."""
    reward = episodes.get(("next", "reward")).squeeze(-1)
    mask = episodes.get(MASK_KEY, None)
    if mask is not None:
        reward = reward * mask.to(reward.dtype)
    return reward.sum(-1)
