"""Evaluation metrics of a trained DMWM (or Dreamer baseline) agent on real episodes.

All functions take modules and an ``[E, T]`` episode TensorDict as produced by
:func:`~torchrl_dmwm.evaluation.collect_episodes` (``"action"``, ``"is_init"``,
``("next", obs_key)``, ``("next", "reward")`` and the ``"mask"`` of real steps), run without
gradients, and put the modules in eval mode for the call only (their training flags are
restored afterwards).

Alignment (the world model's layout): filtering step ``t`` applies ``action[t]`` to the latent of
``o_t`` and corrects it with ``("next", obs)[t] = o_{t+1}``, so ``("next", "state" | "belief")[t]``
is the posterior at ``o_{t+1}``, and ``action[t + 1]`` is the action taken from it.

- :func:`consistency_by_horizon`: the paper's logical consistency (Table 2 / Appendix I) of
  imagined rollouts from posterior starts, per imagination horizon.
- :func:`open_loop_error`: open-loop prediction error of observations and rewards with the real
  actions. It does not use LINN, so it compares any two world models.
- :func:`regulariser_satisfaction` and :func:`global_chain_diagnostic`: how well LINN's operators
  obey the logic laws r1–r14 and the global chain (Eq. 11) on held-out posterior features.
- :func:`logic_discrimination`: whether LINN tells a true next state from a mismatched one
  (another trajectory's, or an earlier one of the same trajectory; the AUC of their
  consistencies); 0.5 means it has collapsed to ``IMPLY ≡ T``.
- :func:`logic_heatmap`: the data of the paper's Figure 3 (:meth:`LINN.interpret`).
"""

from __future__ import annotations

import contextlib
import numbers
from collections.abc import Iterable

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import Tensor, nn
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_dmwm.evaluation.episodes import MASK_KEY
from torchrl_dmwm.modules.logic import LINN
from torchrl_dmwm.modules.observation import preprocess_pixels
from torchrl_dmwm.modules.rssm import prior_step
from torchrl_dmwm.modules.world_model import DMWMWorldModel

__all__ = [
    "DEFAULT_HORIZONS",
    "consistency_by_horizon",
    "consistency_per_episode",
    "filter_posterior",
    "global_chain_diagnostic",
    "imagine",
    "logic_discrimination",
    "logic_heatmap",
    "observation_target",
    "open_loop_error",
    "posterior_transitions",
    "regulariser_satisfaction",
]

#: Imagination horizons of the paper's Appendix I table.
DEFAULT_HORIZONS = (10, 30, 50, 100)


@contextlib.contextmanager
def _eval_mode(*modules: nn.Module):
    """Put ``modules`` in eval mode; restore every submodule's training flag on exit."""
    flags = [(m, m.training) for module in modules for m in module.modules()]
    for module in modules:
        module.eval()
    try:
        yield
    finally:
        for m, flag in flags:
            m.training = flag


def _global_rng_kept(device: torch.device):
    """Keep torch's global RNG (on ``device`` too) as it was.

    TorchRL's ``RSSMPrior`` / ``RSSMPosterior`` draw their noise even where only the mean is
    kept: a deterministic metric inside a training loop must not shift its random stream.
    """
    return torch.random.fork_rng(devices=[device] if device.type == "cuda" else [])


def _mask(episodes: TensorDictBase) -> Tensor:
    mask = episodes.get(MASK_KEY, None)
    if mask is None:
        return torch.ones(episodes.shape, dtype=torch.bool, device=episodes.device)
    return mask.bool().reshape(episodes.shape)


def _lengths(episodes: TensorDictBase) -> Tensor:
    return _mask(episodes).sum(-1)


def sorted_horizons(horizons: int | Iterable[int]) -> list[int]:
    """The distinct horizons, sorted; one int or an iterable of positive ints (not a string).

    Raises:
        ValueError: none given, or one that is not a positive int.
    """
    if isinstance(horizons, str):
        raise ValueError(f"horizons must be positive ints, got {horizons!r}.")
    given = [horizons] if isinstance(horizons, numbers.Integral) else list(horizons)
    if not all(
        isinstance(h, numbers.Integral) and not isinstance(h, bool) and h >= 1 for h in given
    ):
        raise ValueError(f"horizons must be positive ints, got {horizons!r}.")
    if not given:
        raise ValueError("horizons must be positive ints, got none.")
    return sorted({int(h) for h in given})


def _check_episodes(episodes: TensorDictBase, name: str) -> None:
    if episodes.ndim != 2:
        raise ValueError(
            f"{name} expects [E, T] episodes (see collect_episodes), got batch size "
            f"{tuple(episodes.batch_size)}."
        )
    if episodes.shape[0] < 1:
        raise ValueError(f"{name}: no episodes (batch size {tuple(episodes.batch_size)}).")
    if (_lengths(episodes) < 1).any():
        raise ValueError(f"{name}: an episode has no valid step.")


def _spread(lengths: Tensor, count: int, *, low: int = 0, high_offset: int = 1) -> Tensor:
    """Evenly spaced indices in ``[low, length - high_offset]``, ``[E, count]``."""
    span = (lengths - high_offset - low).clamp_min(0).to(torch.float64)
    frac = torch.linspace(0.0, 1.0, count, dtype=torch.float64, device=lengths.device)
    return (low + (span[:, None] * frac[None, :]).round()).long()


def _gather(x: Tensor, index: Tensor) -> Tensor:
    """``x [E, T, D]`` at ``index [E, S]`` -> ``[E * S, D]``."""
    idx = index[..., None].expand(*index.shape, x.shape[-1])
    return torch.gather(x, 1, idx).reshape(-1, x.shape[-1])


def _features(state: Tensor, belief: Tensor) -> Tensor:
    return torch.cat([belief, state], -1)


# ---------------------------------------------------------------------------- System 1 rollouts
@torch.no_grad()
def filter_posterior(
    world_model: DMWMWorldModel, episodes: TensorDictBase, *, sample: bool = False
) -> TensorDict:
    """Filter real episodes through the world model's posterior, in eval mode.

    Same recursion as the world model's forward (start from zeros, reset where ``"is_init"`` is
    set, ``h_{t+1} = f(h_t, z_t, action[t])``, ``z_{t+1} ~ q(z | h_{t+1}, ("next", obs)[t])``),
    but by default the carried state is the posterior *mean*, so the filter is deterministic.
    ``sample=True`` runs the world model's own forward instead (posterior samples, as in
    training).

    Args:
        world_model: the :class:`DMWMWorldModel`.
        episodes: ``[..., T]`` episodes with ``"action"``, ``("next", obs_key)`` and optionally
            ``"is_init"``. They are not modified.

    Keyword Args:
        sample: carry posterior samples (the training path) instead of means.

    Returns:
        A new TensorDict with ``("next", "state" | "belief" | "features")`` (and, with
        ``sample=True``, every other output of the world model's forward).
    """
    obs_key = ("next", world_model.obs_key)
    for key in ("action", obs_key):
        if episodes.get(key, None) is None:
            raise KeyError(f"filter_posterior: the episodes have no entry {key!r}.")
    td = TensorDict(
        {"action": episodes.get("action"), obs_key: episodes.get(obs_key)},
        batch_size=episodes.batch_size,
        device=episodes.device,
    )
    world_model.check_input(td)  # shapes and dtypes, named
    is_init = episodes.get("is_init", None)
    if is_init is not None:
        td.set("is_init", is_init)
    if sample:
        with _eval_mode(world_model):
            return world_model(td)
    with _eval_mode(world_model), _global_rng_kept(td.device or torch.device("cpu")):
        embedding, _ = world_model.encoder(td.get(obs_key))
        action = td.get("action")
        steps = td.shape[-1]
        state = embedding.new_zeros(*td.shape[:-1], world_model.state_dim)
        belief = embedding.new_zeros(*td.shape[:-1], world_model.belief_dim)
        keep = None if is_init is None else (~is_init.bool()).to(embedding.dtype)
        states, beliefs = [], []
        for t in range(steps):
            if keep is not None:
                state, belief = state * keep[..., t, :], belief * keep[..., t, :]
            _, _, _, belief = prior_step(world_model.prior, state, belief, action[..., t, :])
            state, _, _ = world_model.posterior(belief, embedding[..., t, :])
            states.append(state)
            beliefs.append(belief)
    state, belief = torch.stack(states, -2), torch.stack(beliefs, -2)
    td.set(("next", "state"), state)
    td.set(("next", "belief"), belief)
    td.set(("next", "features"), _features(state, belief))
    return td


@torch.no_grad()
def imagine(
    world_model: DMWMWorldModel,
    actor: TensorDictModuleBase,
    state: Tensor,
    belief: Tensor,
    horizon: int,
    *,
    sample: bool = True,
    generator: torch.Generator | None = None,
) -> tuple[Tensor, Tensor]:
    """Imagine ``horizon`` steps through the prior with the deterministic actor.

    At each step the actor (under ``ExplorationType.DETERMINISTIC``: the tanh of its mean) acts
    from ``(state, belief)``, then ``world_model.prior`` gives the next belief and the prior state:
    a sample ``mean + std * noise`` with ``noise`` drawn from ``generator`` (``sample=True``, as
    in training imagination), or the prior mean (``sample=False``).

    Args:
        world_model: the :class:`DMWMWorldModel` whose prior is rolled.
        actor: TensorDict actor reading ``"state"`` / ``"belief"`` and writing ``"action"``.
        state: start states ``[N, state_dim]``.
        belief: start beliefs ``[N, belief_dim]``.
        horizon: number of imagined steps (``>= 1``).

    Keyword Args:
        sample: sample the prior state (default) or take its mean.
        generator: RNG of the prior noise (``None``: the global RNG).

    Returns:
        ``(features, actions)``: ``features = cat(belief, state)`` ``[N, horizon + 1, F]`` with
        the start included, and the actions ``[N, horizon, A]`` (``actions[:, t]`` leads from
        ``features[:, t]`` to ``features[:, t + 1]``, the layout of :meth:`LINN.consistency`).
    """
    if horizon < 1:
        raise ValueError(f"horizon must be >= 1, got {horizon}.")
    prior = world_model.prior
    features, actions = [_features(state, belief)], []
    # the global RNG serves only a sampled rollout without a generator
    sampling_globally = sample and generator is None
    keep = contextlib.nullcontext() if sampling_globally else _global_rng_kept(state.device)
    with set_exploration_type(ExplorationType.DETERMINISTIC), _eval_mode(world_model, actor), keep:
        for _ in range(horizon):
            td = TensorDict({"state": state, "belief": belief}, batch_size=state.shape[:-1])
            action = actor(td).get("action")
            mean, std, _, belief = prior(state, belief, action)
            if sample:
                noise = torch.randn(
                    mean.shape, generator=generator, dtype=mean.dtype, device=mean.device
                )
                state = mean + noise * std
            else:
                state = mean
            actions.append(action)
            features.append(_features(state, belief))
    return torch.stack(features, -2), torch.stack(actions, -2)


def _posterior_starts(
    world_model: DMWMWorldModel, episodes: TensorDictBase, starts_per_episode: int
) -> tuple[Tensor, Tensor]:
    """Posterior ``(state, belief)`` at evenly spaced valid steps, ``[E * S, .]`` each."""
    if starts_per_episode < 1:
        raise ValueError(f"starts_per_episode must be >= 1, got {starts_per_episode}.")
    post = filter_posterior(world_model, episodes)
    index = _spread(_lengths(episodes), starts_per_episode)
    state = _gather(post.get(("next", "state")), index)
    belief = _gather(post.get(("next", "belief")), index)
    return state, belief


# ---------------------------------------------------------------------------- consistency
@torch.no_grad()
def consistency_per_episode(
    agent: nn.Module,
    episodes: TensorDictBase,
    horizons: Iterable[int] = DEFAULT_HORIZONS,
    *,
    starts_per_episode: int = 10,
    sample: bool = True,
    seed: int = 0,
    depth: int | None = None,
) -> dict[int, Tensor]:
    """Logical consistency of imagined rollouts per episode and horizon, ``{H: [E]}``.

    The world model filters each real episode; ``starts_per_episode`` posterior states at evenly
    spaced steps are the starts; from each, :func:`imagine` rolls ``max(horizons)`` steps with the
    deterministic actor (one rollout serves every horizon: the chain at step ``t`` only looks at
    the past, so the first ``H`` steps of a longer rollout are an ``H``-step rollout). For a
    horizon ``H`` the score of a start is the mean over ``t < H`` of
    ``C(φ^α_t) = LINN.consistency(features[:, :H + 1], actions[:, :H], depth=α)`` (the start
    included, ``α = depth``), and the score of an episode the mean over its starts.

    Args:
        agent: an object with ``world_model``, ``linn`` and ``actor`` (a :class:`DMWMAgent`).
        episodes: ``[E, T]`` real episodes (see :func:`collect_episodes`).
        horizons: imagination horizons.

    Keyword Args:
        starts_per_episode: posterior starts per episode.
        sample: sample the prior (default, as in training imagination) or roll its mean.
        seed: seeds the prior noise, so the score is reproducible.
        depth: chain depth ``α``; ``None`` uses ``agent.linn.depth``.

    Returns:
        ``{H: float32 tensor [E]}``.
    """
    horizons = sorted_horizons(horizons)
    _check_episodes(episodes, "consistency_by_horizon")
    world_model, linn = agent.world_model, agent.linn
    n_episodes = episodes.shape[0]
    state, belief = _posterior_starts(world_model, episodes, starts_per_episode)
    generator = torch.Generator(device=state.device).manual_seed(seed)
    features, actions = imagine(
        world_model, agent.actor, state, belief, horizons[-1], sample=sample, generator=generator
    )
    out = {}
    with _eval_mode(linn):
        for h in horizons:
            score = linn.consistency(features[:, : h + 1], actions[:, :h], depth=depth)
            out[h] = score.mean(-1).reshape(n_episodes, starts_per_episode).mean(-1).float()
    return out


def consistency_by_horizon(
    agent: nn.Module,
    episodes: TensorDictBase,
    horizons: Iterable[int] = DEFAULT_HORIZONS,
    *,
    starts_per_episode: int = 10,
    sample: bool = True,
    seed: int = 0,
    depth: int | None = None,
) -> dict[int, tuple[float, float]]:
    """Logical consistency by imagination horizon as the paper reports it (Table 2, App. I).

    Mean and (population) standard deviation over episodes of the per-episode scores of
    :func:`consistency_per_episode` (same arguments). With ``kappa = 1`` the score lies in
    ``[0.269, 0.731]``; the paper reports DMWM at 0.72–0.73 for ``H = 30``.

    Returns:
        ``{H: (mean, std)}`` as Python floats.

    Examples:
        >>> # agent = DMWMAgent.from_checkpoint("run/checkpoints/last.pt")
        >>> # consistency_by_horizon(agent, episodes, (10, 30))
        >>> # {10: (0.71, 0.01), 30: (0.70, 0.02)}
    """
    per_episode = consistency_per_episode(
        agent,
        episodes,
        horizons,
        starts_per_episode=starts_per_episode,
        sample=sample,
        seed=seed,
        depth=depth,
    )
    return {h: (float(v.mean()), float(v.std(unbiased=False))) for h, v in per_episode.items()}


# ---------------------------------------------------------------------------- open loop
def observation_target(world_model: DMWMWorldModel, observation: Tensor) -> Tensor:
    """An observation in the space the decoder predicts (noise-free bit-depth pixels, or as is)."""
    if world_model.from_pixels:
        return preprocess_pixels(observation, world_model.bit_depth, noise=False)
    return observation.float()


@torch.no_grad()
def open_loop_error(
    world_model: DMWMWorldModel,
    episodes: TensorDictBase,
    *,
    context: int = 5,
    horizon: int = 50,
    windows_per_episode: int = 1,
) -> dict[str, Tensor | int]:
    """Open-loop prediction error of observations and rewards with the real actions.

    The posterior filters the first ``context`` real steps (``action[:context]`` and
    ``("next", obs)[:context]``, from a zero latent like training), then the prior *mean* is
    rolled ``horizon`` steps with the real actions ``action[context + k]``; step ``k`` predicts
    ``("next", obs)[context + k]`` (decoder) and ``("next", "reward")[context + k]`` (reward head
    on ``cat(state, belief)``). Errors are squared errors in the decoder's target space
    (noise-free bit-depth-preprocessed pixels, or the raw vector), averaged over the observation
    elements. LINN plays no part, so any two world models compare on equal terms.

    With ``windows_per_episode = W > 1``, ``W`` windows start at evenly spaced offsets ``s`` of
    each episode; the filter then covers ``[0, s + context)`` (so at least ``context`` steps) and
    an episode's error is the mean over its windows.

    Args:
        world_model: the :class:`DMWMWorldModel`.
        episodes: ``[E, T]`` real episodes; those with fewer than ``context + horizon`` real
            steps are left out.

    Keyword Args:
        context: filtered steps before the open-loop prediction (``>= 1``).
        horizon: predicted steps (``>= 1``).
        windows_per_episode: windows per episode.

    Returns:
        ``{"obs_mse": [H], "obs_mse_std": [H], "reward_mse": [H], "reward_mse_std": [H],
        "context": int, "horizon": int, "episodes": int}``: per-step mean and population std
        over the episodes used (float32 tensors).

    Raises:
        ValueError: if no episode has ``context + horizon`` real steps.
    """
    if context < 1 or horizon < 1 or windows_per_episode < 1:
        raise ValueError("context, horizon and windows_per_episode must be >= 1.")
    _check_episodes(episodes, "open_loop_error")
    lengths = _lengths(episodes)
    needed = context + horizon
    keep = lengths >= needed
    if not keep.any():
        raise ValueError(
            f"open_loop_error needs episodes of at least context + horizon = {needed} steps; "
            f"the longest has {int(lengths.max())}."
        )
    episodes, lengths = episodes[keep], lengths[keep]
    n_episodes = episodes.shape[0]
    if windows_per_episode == 1:
        offsets = torch.zeros(n_episodes, 1, dtype=torch.long, device=lengths.device)
    else:
        offsets = _spread(lengths, windows_per_episode, high_offset=needed)
    filtered = int(offsets.max()) + context
    post = filter_posterior(world_model, episodes[:, :filtered])
    last = offsets + context - 1
    state = _gather(post.get(("next", "state")), last)
    belief = _gather(post.get(("next", "belief")), last)
    obs_key = ("next", world_model.obs_key)
    action = episodes.get("action")
    observation = episodes.get(obs_key)
    reward = episodes.get(("next", "reward"))
    rows = torch.arange(n_episodes, device=offsets.device)[:, None].expand_as(offsets).reshape(-1)
    cols = (offsets + context).reshape(-1)
    obs_err, reward_err = [], []
    with _eval_mode(world_model):
        for k in range(horizon):
            mean, _, _, belief = world_model.prior(state, belief, action[rows, cols + k])
            state = mean
            reco = world_model.decoder(state, belief)
            target = observation_target(world_model, observation[rows, cols + k])
            obs_err.append((reco - target).pow(2).flatten(1).mean(-1))
            predicted = world_model.reward_net(torch.cat([state, belief], -1))
            reward_err.append((predicted - reward[rows, cols + k]).pow(2).flatten(1).mean(-1))

    def _per_episode(errors: list[Tensor]) -> Tensor:
        return torch.stack(errors, -1).reshape(n_episodes, windows_per_episode, horizon).mean(1)

    obs_err, reward_err = _per_episode(obs_err), _per_episode(reward_err)
    return {
        "obs_mse": obs_err.mean(0).float(),
        "obs_mse_std": obs_err.std(0, unbiased=False).float(),
        "reward_mse": reward_err.mean(0).float(),
        "reward_mse_std": reward_err.std(0, unbiased=False).float(),
        "context": context,
        "horizon": horizon,
        "episodes": n_episodes,
    }


# ---------------------------------------------------------------------------- LINN diagnostics
@torch.no_grad()
def posterior_transitions(
    world_model: DMWMWorldModel, episodes: TensorDictBase
) -> tuple[Tensor, Tensor]:
    """Posterior features and the actions taken from them, as LINN is trained on them.

    Returns ``features = ("next", "features")`` ``[E, L, F]`` and ``actions = action[:, 1:L]``
    ``[E, L - 1, A]`` (the transition ``features_t -> features_{t+1}`` is made by
    ``action[t + 1]``, as in :class:`~torchrl_dmwm.objectives.DMWMLoss`), truncated to the
    shortest episode's length ``L``.
    """
    _check_episodes(episodes, "posterior_transitions")
    length = int(_lengths(episodes).min())
    if length < 2:
        raise ValueError("posterior transitions need episodes of at least 2 steps.")
    episodes = episodes[:, :length]
    features = filter_posterior(world_model, episodes).get(("next", "features"))
    return features, episodes.get("action")[:, 1:]


@torch.no_grad()
def regulariser_satisfaction(
    linn: LINN, features: Tensor, actions: Tensor, *, max_vectors: int | None = 4096, seed: int = 0
) -> dict[str, float]:
    """The logic regularisers r1–r14 of LINN's operators on held-out trajectories.

    The set ``W`` is what LINN is regularised on (DESIGN §2): the state embeddings ``v_t`` (next
    states included), the action embeddings ``m_t`` and the chain conjunctions of every depth,
    here all of them (or a random subset of ``max_vectors``), in eval mode. Each ``r_i`` is a
    loss: lower is better; with ``Sim = sigmoid(kappa cos)`` its floor is ``sigmoid(-kappa)``
    (0.269 for ``kappa = 1``), reached when the law holds exactly.

    Args:
        linn: the :class:`LINN`.
        features: held-out posterior features ``[..., T, F]`` (see
            :func:`posterior_transitions`).
        actions: ``[..., T - 1, A]`` or ``[..., T, A]``.

    Keyword Args:
        max_vectors: cap on ``|W|`` (``None``: no cap).
        seed: seeds the subset.

    Returns:
        ``{"r1": ..., ..., "r14": ..., "mean": ...}`` as Python floats.
    """
    with _eval_mode(linn):
        linn._check_trajectory(features, actions)
        steps = features.shape[-2]
        v = linn.embed_state(features)
        m = linn.embed_action(features[..., : steps - 1, :], actions[..., : steps - 1, :])
        c = linn.logic_and(v[..., : steps - 1, :], m)
        chains = linn.chain(c)[: min(linn.depth, steps - 2) + 1]
        d = linn.logic_dim
        w = torch.cat([v.reshape(-1, d), m.reshape(-1, d), chains.reshape(-1, d)])
        if max_vectors is not None and w.shape[0] > max_vectors:
            generator = torch.Generator().manual_seed(seed)
            w = w[torch.randperm(w.shape[0], generator=generator)[:max_vectors].to(w.device)]
        regs = {name: float(value) for name, value in linn.regularisers(w).items()}
    regs["mean"] = sum(regs.values()) / len(regs)
    return regs


@torch.no_grad()
def global_chain_diagnostic(linn: LINN, features: Tensor, actions: Tensor) -> dict[str, float]:
    """Eq. 11's global chain ``Sim(φ_0 ∧ … ∧ φ_{T-2}, T)`` per trajectory: mean and std.

    A diagnostic only (DESIGN §2: the literal Eq. 11 is trivially true by r11).

    Args:
        linn: the :class:`LINN`.
        features: ``[N, T, F]``.
        actions: ``[N, T - 1, A]`` or ``[N, T, A]``.

    Returns:
        ``{"mean": float, "std": float}`` over the ``N`` trajectories.
    """
    with _eval_mode(linn):
        score = linn.global_chain(features, actions).float().reshape(-1)
    return {"mean": float(score.mean()), "std": float(score.std(unbiased=False))}


def auc(positives: Tensor, negatives: Tensor) -> float:
    """Mann-Whitney AUC ``P(pos > neg) + P(pos == neg) / 2`` of two score samples."""
    pos, neg = positives.reshape(-1, 1).float(), negatives.reshape(1, -1).float()
    return float((pos > neg).float().mean() + 0.5 * (pos == neg).float().mean())


@torch.no_grad()
def logic_discrimination(
    linn: LINN,
    features: Tensor,
    actions: Tensor,
    *,
    window: int | None = None,
    mismatch: str = "batch",
    seed: int = 0,
) -> dict[str, float]:
    """Does LINN score a true last transition above one with a mismatched next state?

    The last step of every trajectory is scored twice by :meth:`LINN.consistency` (deepest
    chain): as observed, and with its final features replaced by a mismatched state. A LINN that
    has collapsed to ``IMPLY ≡ T`` scores both alike (AUC 0.5) even when its consistency is at
    the ``sigmoid(kappa)`` ceiling.

    Args:
        linn: the :class:`LINN`.
        features: ``[N, T, F]``.
        actions: ``[N, T - 1, A]`` or ``[N, T, A]``.
        window: if set, every run of ``window`` consecutive steps of every trajectory is scored
            (on its last transition) instead of the trajectories' last steps only: more samples
            from a few long episodes. ``linn.depth + 2`` gives every scored step a full chain.
        mismatch: ``"batch"`` takes another trajectory's final features (a random derangement);
            ``"trajectory"`` takes the same trajectory's features at a random earlier step
            (``T - 2``, the current state, included): the harder test, told apart only by the
            dynamics.
        seed: seeds the mismatch.

    Returns:
        ``{"auc", "true", "mismatched", "saturated"}``: the AUC, both mean consistencies, and the
        fraction of true scores within 1e-3 of the ceiling ``sigmoid(kappa)``.
    """
    if features.ndim != 3:
        raise ValueError(f"logic_discrimination needs [N, T, F] features, got {features.shape}.")
    if mismatch not in ("batch", "trajectory"):
        raise ValueError(f"mismatch must be 'batch' or 'trajectory', got {mismatch!r}.")
    if window is not None:
        if not 2 <= window <= features.shape[1]:
            raise ValueError(f"window must be in [2, T = {features.shape[1]}], got {window}.")
        actions = actions[:, : features.shape[1] - 1]
        # [N, T - W + 1, F, W] -> [N * (T - W + 1), W, F]: every window of W steps
        features = features.unfold(1, window, 1).flatten(0, 1).transpose(1, 2)
        actions = actions.unfold(1, window - 1, 1).flatten(0, 1).transpose(1, 2)
    if features.shape[0] < 2:
        raise ValueError(
            f"logic_discrimination needs N >= 2 trajectories (or windows), got {features.shape}."
        )
    count, steps = features.shape[:2]
    generator = torch.Generator().manual_seed(seed)
    mismatched = features.clone()
    if mismatch == "trajectory":
        earlier = torch.randint(0, steps - 1, (count,), generator=generator).to(features.device)
        mismatched[:, -1] = features[torch.arange(count, device=features.device), earlier]
    else:
        shift = torch.randint(1, count, (), generator=generator)
        order = torch.randperm(count, generator=generator)
        donor = torch.empty_like(order)
        donor[order] = order.roll(-int(shift))  # no trajectory keeps its own final state
        mismatched[:, -1] = features[donor.to(features.device), -1]
    with _eval_mode(linn):
        true = linn.consistency(features, actions)[:, -1].float()
        wrong = linn.consistency(mismatched, actions)[:, -1].float()
    ceiling = torch.sigmoid(torch.tensor(float(linn.kappa)))
    return {
        "auc": auc(true, wrong),
        "true": float(true.mean()),
        "mismatched": float(wrong.mean()),
        "saturated": float((true > ceiling - 1e-3).float().mean()),
    }


@torch.no_grad()
def logic_heatmap(
    agent: nn.Module,
    episodes: TensorDictBase,
    *,
    source: str = "imagination",
    starts_per_episode: int = 4,
    sample: bool = True,
    seed: int = 0,
) -> Tensor:
    """Data of the paper's Figure 3: strength of every past ``s_i ∧ a_j`` implying the last state.

    ``source="imagination"`` (the paper's caption: ``s_0 ∧ a_0 ∧ … ∧ s_{α-1} ∧ a_{α-1} →
    s_α``): :func:`imagine` rolls ``α = linn.depth`` steps from posterior starts (as in
    :func:`consistency_per_episode`) and :meth:`LINN.interpret` reads the rollouts.
    ``source="posterior"``: the last ``α + 1`` posterior features of the episodes cut to the
    shortest one's length (:func:`posterior_transitions`; it needs ``α + 1`` steps), i.e. the
    same steps of every episode.

    Args:
        agent: an object with ``world_model``, ``linn`` and ``actor``.
        episodes: ``[E, T]`` real episodes.

    Keyword Args:
        source: ``"imagination"`` or ``"posterior"``.
        starts_per_episode: imagination starts per episode.
        sample: sample the prior (default) or roll its mean.
        seed: seeds the prior noise.

    Returns:
        float32 ``[α, α]``: rows past actions ``a_j``, columns past states ``s_i``
        (``imshow`` reproduces the figure's layout).
    """
    linn = agent.linn
    depth = linn.depth
    if depth < 1:
        raise ValueError("logic_heatmap needs a LINN of depth >= 1.")
    _check_episodes(episodes, "logic_heatmap")
    if source == "imagination":
        state, belief = _posterior_starts(agent.world_model, episodes, starts_per_episode)
        generator = torch.Generator(device=state.device).manual_seed(seed)
        features, actions = imagine(
            agent.world_model, agent.actor, state, belief, depth, sample=sample, generator=generator
        )
    elif source == "posterior":
        features, actions = posterior_transitions(agent.world_model, episodes)
        if features.shape[-2] < depth + 1:
            raise ValueError(
                f"logic_heatmap(source='posterior') needs episodes of at least {depth + 1} steps."
            )
        features, actions = features[:, -(depth + 1) :], actions[:, -depth:]
    else:
        raise ValueError(f"source must be 'imagination' or 'posterior', got {source!r}.")
    with _eval_mode(linn):
        return linn.interpret(features, actions)
