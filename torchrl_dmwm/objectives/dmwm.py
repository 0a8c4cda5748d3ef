"""DMWMLoss: System 1, System 2 and their feedback as one TorchRL ``LossModule``.

Paper §2.1 Eq. 2 (RSSM-S1 ELBO with dynamics / representation KL), §2.2 Eq. 12–14 (LINN-S2),
§2.3 Eq. 15–16 and Algorithm 1 (S2 → S1 feedback); decisions in DESIGN.md §2.
"""

from __future__ import annotations

import contextlib
import logging
import math
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey, unravel_key
from torch import nn
from torch.distributions import Normal, kl_divergence
from torch.nn import functional as F
from torchrl.data import Composite
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.objectives import LossModule

from torchrl_dmwm.modules.logic import LINN
from torchrl_dmwm.modules.world_model import DMWMWorldModel

_LOGGER = logging.getLogger("torchrl_dmwm")

# The caller's entries; every other tensor key is a name DMWMWorldModel reads or writes itself.
RENAMABLE_KEYS = ("reward", "terminated", "traj_ids")


def _next(key: NestedKey) -> tuple:
    return ("next", *((key,) if isinstance(key, str) else unravel_key(key)))


def _reset_module(module: nn.Module) -> None:
    # descendants first, so that a parent's own init (e.g. LowRankCross's small P) comes last
    for sub in reversed(list(module.modules())):
        if sub is not module and hasattr(sub, "reset_parameters"):
            sub.reset_parameters()


@contextlib.contextmanager
def _held_out(module: nn.Module):
    """Hold ``module``'s trainable parameters out of the graph, then restore exactly those.

    TorchRL's ``hold_out_net`` reads the first parameter's ``requires_grad`` only and sets every
    flag back to ``True``: it would undo a partial freeze (e.g. a pretrained LINN embedding) and
    skip the hold-out when the first parameter is the frozen one.
    """
    trainable = [p for p in module.parameters() if p.requires_grad]
    for param in trainable:
        param.requires_grad_(False)
    try:
        yield
    finally:
        for param in trainable:
            param.requires_grad_(True)


class DMWMLoss(LossModule):
    """The DMWM world-model loss: RSSM-S1, LINN-S2 and the S2 → S1 feedback terms.

    ``forward`` runs the world model on a ``[B, T]`` replay slice and returns one TensorDict:

    - ``loss_model_reco``, ``loss_model_reward`` (and ``loss_model_continue`` with a
      continuation head), ``loss_model_dyn = KL[sg(q) ‖ p]`` and ``loss_model_rep =
      KL[q ‖ sg(p)]`` (Eq. 2), free nats applied to the KL summed over state dims per (batch,
      time) element, each already weighted. Reconstruction and reward errors are squared errors
      summed over the observation's own dims and averaged over batch and time.
    - ``loss_logic`` and ``loss_logic_reg``: L_S2 (Eq. 14) on **detached** posterior features,
      so only LINN learns from them (S1 → S2).
    - ``loss_feedback_posterior = −mean ln C(φ)`` on the posterior features with LINN frozen:
      the logical ELBO term (Eq. 16), gradient into System 1 only. ``φ`` is the implication at
      depth ``feedback_posterior_depth``: LINN's α by default; 0 is Eq. 16's one-step rule
      ``z_{t-1} ∧ a_{t-1} → z_t`` (Appendix A) taken literally.
    - ``loss_feedback_imagination``: the logic loss (Eq. 12, summed over depths, without
      LINN's negatives) of
      ``imagination_horizon``-step prior rollouts from detached posterior starts under the given
      actor (actions detached, actor and LINN frozen): gradient into the transition model (prior
      MLPs + GRU) only (Algorithm 1). Absent (with ``consistency_imagination``) when no actor is
      given or ``feedback_imagination_weight`` is 0.
    - detached metrics: ``kl`` (before free nats), ``reco_error`` (per-element MSE),
      ``consistency_posterior``, ``consistency_imagination``, ``global_chain``, ``logic_r1`` …
      ``logic_r14``, ``logic_depth_0`` … and ``logic_l2``.

    The detached posterior ``("next", "state")`` / ``("next", "belief")`` are written back into
    the input batch: they are the imagination starts of TorchRL's ``DreamerActorLoss``.

    With both feedback weights at 0 it is the Dreamer baseline, while LINN is still trained on
    the same data (``logic_weight`` scales S2's own loss), so its consistency can be compared;
    with ``logic_weight`` at 0 too, LINN is not evaluated at all (plain Dreamer-v1 cost).

    The LINN terms read transitions ``(features_t, action_{t+1}) → features_{t+1}`` along the
    slice, so a slice must not cross an episode boundary (TorchRL's ``SliceSampler`` guarantees
    it); an ``is_init`` after the first step raises.

    Reference: Wang et al., "DMWM: Dual-Mind World Model with Long-Term Imagination",
    NeurIPS 2025, Algorithm 1.

    Args:
        world_model: a :class:`~torchrl_dmwm.modules.DMWMWorldModel`.
        linn: a :class:`~torchrl_dmwm.modules.LINN` on ``world_model.feature_dim`` features.

    Keyword Args:
        free_nats: KL free nats (Table 3: 3).
        dyn_weight: weight of the dynamics KL ``KL[sg(q) ‖ p]``.
        rep_weight: weight of the representation KL ``KL[q ‖ sg(p)]``.
        reco_weight: weight of the reconstruction error.
        reward_weight: weight of the reward error.
        continue_weight: weight of the continuation BCE (models with a continuation head).
        logic_weight: weight of LINN's own loss (``loss_logic`` and ``loss_logic_reg``); at 0
            those terms are detached and LINN stays as it is (a fixed, e.g. pretrained, System
            2 for the feedback).
        feedback_posterior_weight: weight of the S2 → S1 logical ELBO term.
        feedback_imagination_weight: weight of the imagination feedback term.
        feedback_posterior_depth: chain depth of ``φ`` in the posterior feedback (and in
            ``consistency_posterior`` / ``global_chain``); ``None`` uses ``linn.depth``.
        imagination_horizon: imagined steps for the imagination feedback (paper: 30).
        imagination_starts: number of posterior states the imagination starts from, sampled
            without replacement from the ``B * T`` of a batch; ``None`` uses all of them.
        actor: actor reading ``"state"`` / ``"belief"`` and writing ``"action"``; needed for the
            imagination feedback.
        check_finite: raise ``ValueError`` on a batch with non-finite entries and
            ``FloatingPointError`` on non-finite world-model features or a non-finite loss,
            instead of letting NaN reach the parameters. (LINN checks its own inputs unless
            its ``check_finite`` is off.)

    Examples:
        >>> from torchrl.data import Bounded
        >>> from torchrl_dmwm import DMWMWorldModel, LINN, DMWMLoss
        >>> from torchrl_dmwm.modules import make_actor
        >>> wm = DMWMWorldModel((5,), 1, belief_dim=16, state_dim=4, hidden_dim=16,
        ...                     embedding_dim=16)
        >>> linn = LINN(wm.feature_dim, 1, logic_dim=8, depth=3)
        >>> actor = make_actor(Bounded(-1.0, 1.0, (1,)), state_dim=4, belief_dim=16)
        >>> loss = DMWMLoss(wm, linn, actor=actor, imagination_horizon=5)
        >>> batch = TensorDict({"action": torch.rand(2, 8, 1),
        ...                     ("next", "observation"): torch.randn(2, 8, 5),
        ...                     ("next", "reward"): torch.randn(2, 8, 1)}, [2, 8])
        >>> sorted(k for k in loss(batch).keys() if k.startswith("loss_"))  # doctest: +ELLIPSIS
        ['loss_feedback_imagination', 'loss_feedback_posterior', 'loss_logic', ...]
    """

    @dataclass
    class _AcceptedKeys:
        """Keys read from the input TensorDict; model outputs are read under ``"next"``.

        Only ``reward``, ``terminated`` and ``traj_ids`` (the caller's entries) can be renamed
        with :meth:`set_keys`; the others are the names the world model reads and writes.

        Attributes:
            action (NestedKey): the action taken at each step. Defaults to ``"action"``.
            reward (NestedKey): the true reward, read at ``("next", reward)`` before the world
                model overwrites it with its prediction. Defaults to ``"reward"``.
            terminated (NestedKey): termination flag at ``("next", terminated)``, the
                continuation target. Defaults to ``"terminated"``.
            is_init (NestedKey): episode-start flag. Defaults to ``"is_init"``.
            traj_ids (NestedKey): trajectory id of each step, as TorchRL's collectors write it;
                where the batch has it, every slice must keep one id (a ``[T, B]`` reshape of
                the sampled slices mixes them). Defaults to ``("collector", "traj_ids")``.
            observation (NestedKey): the raw observation at ``("next", observation)``.
                Defaults to the world model's observation key (``"pixels"`` or
                ``"observation"``).
            observation_target (NestedKey): the reconstruction target at ``("next", ...)``.
                Defaults to ``"<observation>_target"``.
            reco_observation (NestedKey): the reconstruction at ``("next", ...)``. Defaults to
                ``"reco_<observation>"``.
            prior_mean (NestedKey): Defaults to ``"prior_mean"`` (under ``"next"``).
            prior_std (NestedKey): Defaults to ``"prior_std"`` (under ``"next"``).
            posterior_mean (NestedKey): Defaults to ``"posterior_mean"`` (under ``"next"``).
            posterior_std (NestedKey): Defaults to ``"posterior_std"`` (under ``"next"``).
            predicted_reward (NestedKey): the reward prediction. Defaults to ``"reward"``
                (under ``"next"``, as in TorchRL's Dreamer world model).
            continue_logits (NestedKey): Defaults to ``"continue_logits"`` (under ``"next"``).
            state (NestedKey): posterior state. Defaults to ``"state"`` (under ``"next"``).
            belief (NestedKey): posterior belief. Defaults to ``"belief"`` (under ``"next"``).
            features (NestedKey): ``cat(belief, state)``. Defaults to ``"features"``.
        """

        action: NestedKey = "action"
        reward: NestedKey = "reward"
        terminated: NestedKey = "terminated"
        is_init: NestedKey = "is_init"
        traj_ids: NestedKey = ("collector", "traj_ids")
        observation: NestedKey = "pixels"
        observation_target: NestedKey = "pixels_target"
        reco_observation: NestedKey = "reco_pixels"
        prior_mean: NestedKey = "prior_mean"
        prior_std: NestedKey = "prior_std"
        posterior_mean: NestedKey = "posterior_mean"
        posterior_std: NestedKey = "posterior_std"
        predicted_reward: NestedKey = "reward"
        continue_logits: NestedKey = "continue_logits"
        state: NestedKey = "state"
        belief: NestedKey = "belief"
        features: NestedKey = "features"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys

    def __init__(
        self,
        world_model: DMWMWorldModel,
        linn: LINN,
        *,
        free_nats: float = 3.0,
        dyn_weight: float = 1.0,
        rep_weight: float = 1.0,
        reco_weight: float = 1.0,
        reward_weight: float = 1.0,
        continue_weight: float = 1.0,
        logic_weight: float = 1.0,
        feedback_posterior_weight: float = 1.0,
        feedback_imagination_weight: float = 1.0,
        feedback_posterior_depth: int | None = None,
        imagination_horizon: int = 30,
        imagination_starts: int | None = None,
        actor: TensorDictModule | None = None,
        check_finite: bool = True,
    ):
        super().__init__()
        if linn.feature_dim != world_model.feature_dim:
            raise ValueError(
                f"LINN expects {linn.feature_dim} features but the world model produces "
                f"{world_model.feature_dim} (belief_dim + state_dim)."
            )
        if linn.action_dim != world_model.action_dim:
            raise ValueError(
                f"LINN expects {linn.action_dim}-dim actions, the world model "
                f"{world_model.action_dim}."
            )
        if imagination_horizon < 1:
            raise ValueError(f"imagination_horizon must be >= 1, got {imagination_horizon}.")
        if imagination_starts is not None and imagination_starts < 1:
            raise ValueError(f"imagination_starts must be >= 1 or None, got {imagination_starts}.")
        if feedback_posterior_depth is not None and feedback_posterior_depth < 0:
            raise ValueError(
                f"feedback_posterior_depth must be >= 0 or None, got {feedback_posterior_depth}."
            )
        self.world_model = world_model
        self.linn = linn
        self.free_nats = free_nats
        self.dyn_weight = dyn_weight
        self.rep_weight = rep_weight
        self.reco_weight = reco_weight
        self.reward_weight = reward_weight
        self.continue_weight = continue_weight
        self.logic_weight = logic_weight
        self.feedback_posterior_weight = feedback_posterior_weight
        self.feedback_imagination_weight = feedback_imagination_weight
        self.feedback_posterior_depth = feedback_posterior_depth
        self.imagination_horizon = imagination_horizon
        self.imagination_starts = imagination_starts
        self.check_finite = check_finite
        # The actor is used frozen and must not be counted among this loss' parameters.
        self.__dict__["actor"] = actor
        spec = getattr(actor, "spec", None)  # TorchRL's Actor without a spec: {"action": None}
        action_spec = spec.get("action", None) if isinstance(spec, Composite) else None
        action_dim = action_spec.shape[-1] if action_spec is not None else None
        if action_dim is not None and action_dim != world_model.action_dim:
            raise ValueError(
                f"DMWMLoss: the actor's action has {action_dim} dims but the world model was "
                f"built for {world_model.action_dim}."
            )
        if actor is None and feedback_imagination_weight != 0:
            # A logged message, not a Python warning: the default path stays warning-free.
            _LOGGER.warning(
                "DMWMLoss: no actor given, so loss_feedback_imagination is skipped; pass "
                "actor=... to train the transition model on imagined rollouts (Algorithm 1)."
            )
        observation_keys = ("observation", "observation_target", "reco_observation")
        self.set_keys(**{name: self._world_model_key(name) for name in observation_keys})

    def _world_model_key(self, name: str) -> NestedKey:
        """The name ``DMWMWorldModel`` (and its rollout) reads or writes for key ``name``."""
        obs = self.world_model.obs_key
        derived = {
            "observation": obs,
            "observation_target": f"{obs}_target",
            "reco_observation": f"reco_{obs}",
        }
        return derived.get(name, self.default_keys.__dataclass_fields__[name].default)

    def set_keys(self, **kwargs) -> None:
        """Rename the caller's ``reward`` / ``terminated`` / ``traj_ids`` entries (``set_keys``).

        Every other key is a name the world model reads or writes itself, so it cannot be
        renamed here.

        Raises:
            ValueError: renaming a key the world model fixes, or an unknown key.
        """
        fields = self.default_keys.__dataclass_fields__
        fixed = {}
        for name, value in kwargs.items():
            if name in fields and name not in RENAMABLE_KEYS:
                if value is None:
                    kwargs[name] = value = self._world_model_key(name)
                if value != self._world_model_key(name):
                    fixed[name] = value
        if fixed:
            raise ValueError(
                f"DMWMLoss.set_keys: {fixed} are names DMWMWorldModel reads or writes itself "
                f"and cannot be renamed; only {', '.join(RENAMABLE_KEYS)} can."
            )
        super().set_keys(**kwargs)

    @property
    def uses_linn(self) -> bool:
        """``False`` when every logic weight is 0: LINN is then not evaluated at all."""
        return any(
            w != 0
            for w in (
                self.logic_weight,
                self.feedback_posterior_weight,
                self.feedback_imagination_weight,
            )
        )

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    def reset_parameters_recursive(self) -> None:
        """Re-initialise the world model and LINN.

        TorchRL's ``LossModule`` version only visits modules kept outside ``_modules``.
        """
        _reset_module(self.world_model)
        _reset_module(self.linn)

    # ------------------------------------------------------------------------------ forward
    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        """Compute every loss term and metric on a ``[B, T]`` replay slice."""
        keys = self.tensor_keys
        self._check_batch(tensordict)
        data = tensordict.copy()
        true_reward = data.get(_next(keys.reward))
        data = self.world_model(data)
        # The posterior states are the actor-critic's imagination starts: hand them back.
        for key in (keys.state, keys.belief):
            tensordict.set(_next(key), data.get(_next(key)).detach())
        out = {}
        out.update(self._model_losses(data, true_reward))
        if self.uses_linn:
            features = data.get(_next(keys.features))
            if self.check_finite and not torch.isfinite(features).all():
                raise FloatingPointError(
                    "DMWMLoss: the world model's posterior features are non-finite on a finite "
                    "batch (its parameters hold nan / inf)."
                )
            actions = data.get(keys.action)[..., 1:, :]
            out.update(self._logic_losses(features, actions))
        if self.actor is not None and self.feedback_imagination_weight != 0:
            out.update(self._imagination_feedback(data))
        result = TensorDict(out, [])
        if self.check_finite:
            # loss terms only: a diagnostic may be non-finite without harming the parameters
            losses = {k: v for k, v in result.items() if k.startswith("loss_")}
            bad = [k for k, v in losses.items() if not torch.isfinite(v).all()]
            if bad:
                raise FloatingPointError(f"DMWMLoss: non-finite loss terms {bad}.")
        return result

    def _check_batch(self, tensordict: TensorDictBase) -> None:
        keys = self.tensor_keys
        required = [keys.action, _next(keys.observation), _next(keys.reward)]
        for key in required:
            if tensordict.get(key, None) is None:
                raise KeyError(f"DMWMLoss: the batch has no entry {key!r}.")
        if tensordict.ndim != 2:
            raise ValueError(
                f"DMWMLoss expects a [B, T] batch of slices, got batch size "
                f"{tuple(tensordict.batch_size)}."
            )
        if tensordict.shape[-1] < 2:
            raise ValueError("DMWMLoss needs slices of at least 2 steps for the logic terms.")
        is_init = tensordict.get(keys.is_init, None)
        if is_init is not None and is_init[:, 1:].any():
            raise ValueError(
                "DMWMLoss: a slice crosses an episode boundary (is_init after its first step); "
                "sample slices within episodes (SliceSampler with a trajectory key)."
            )
        traj_ids = tensordict.get(keys.traj_ids, None)
        if traj_ids is not None and (traj_ids != traj_ids[:, :1]).any():
            raise ValueError(
                f"DMWMLoss: a slice mixes trajectories ({keys.traj_ids!r} changes along its time "
                f"dim): reshape the sampled batch to [num_slices, slice_len], i.e. "
                f"buffer.sample().reshape(B, T), not (T, B)."
            )
        reward = tensordict.get(_next(keys.reward))
        if reward.shape != (*tensordict.shape, 1):
            raise ValueError(
                f"DMWMLoss: ('next', {keys.reward!r}) has shape {tuple(reward.shape)}, expected "
                f"{(*tensordict.shape, 1)}."
            )
        dtype = next(self.world_model.parameters()).dtype
        if reward.dtype != dtype:
            raise TypeError(
                f"DMWMLoss: ('next', {keys.reward!r}) is {reward.dtype}, the world model's "
                f"parameters {dtype} (a float64 reward, as DMControl's, needs TorchRL's "
                f"DoubleToFloat transform)."
            )
        if self.check_finite:
            for key in required:
                value = tensordict.get(key)
                if value.is_floating_point() and not torch.isfinite(value).all():
                    raise ValueError(f"DMWMLoss: the batch entry {key!r} has non-finite values.")

    def _model_losses(self, data: TensorDictBase, true_reward: torch.Tensor) -> dict:
        keys = self.tensor_keys
        # the KL in float32 also under bf16 autocast (log-ratios of small scales)
        prior = Normal(*(data.get(_next(k)).float() for k in (keys.prior_mean, keys.prior_std)))
        post = Normal(
            *(data.get(_next(k)).float() for k in (keys.posterior_mean, keys.posterior_std))
        )
        prior_sg = Normal(prior.loc.detach(), prior.scale.detach())
        post_sg = Normal(post.loc.detach(), post.scale.detach())
        kl_dyn = kl_divergence(post_sg, prior).sum(-1)
        kl_rep = kl_divergence(post, prior_sg).sum(-1)
        reco = data.get(_next(keys.reco_observation))
        target = data.get(_next(keys.observation_target))
        if reco.shape != target.shape:
            raise ValueError(
                f"DMWMLoss: the reconstruction {_next(keys.reco_observation)} has shape "
                f"{tuple(reco.shape)}, its target {_next(keys.observation_target)} "
                f"{tuple(target.shape)}; the decoder must output the observation's shape."
            )
        obs_dims = tuple(range(data.ndim, reco.ndim))
        # one fused pass forward and backward: 47 against 130 ms for sub then pow on 16x50
        # frames, one thread (docs/results/speed.md, fourteenth session)
        reco_error = F.mse_loss(reco, target, reduction="none").sum(obs_dims)
        reward_error = (data.get(_next(keys.predicted_reward)) - true_reward).pow(2).squeeze(-1)
        out = {
            "loss_model_dyn": self.dyn_weight * kl_dyn.clamp_min(self.free_nats).mean(),
            "loss_model_rep": self.rep_weight * kl_rep.clamp_min(self.free_nats).mean(),
            "loss_model_reco": self.reco_weight * reco_error.mean(),
            "loss_model_reward": self.reward_weight * reward_error.mean(),
            "kl": kl_rep.detach().mean(),
            "reco_error": reco_error.detach().mean() / math.prod(reco.shape[data.ndim :]),
        }
        logits = data.get(_next(keys.continue_logits), None)
        if logits is not None:
            terminated = data.get(_next(keys.terminated), None)
            if terminated is None:
                raise KeyError(
                    f"DMWMLoss: the world model has a continuation head but the batch has no "
                    f"{_next(keys.terminated)!r}."
                )
            target_continue = (~terminated.bool()).to(logits.dtype)
            out["loss_model_continue"] = self.continue_weight * (
                nn.functional.binary_cross_entropy_with_logits(logits, target_continue)
            )
        return out

    def _logic_losses(self, features: torch.Tensor, actions: torch.Tensor) -> dict:
        # logic_weight 0: a fixed System 2 (pretrained LINN as the feedback's judge); its
        # terms stay detached, so that no optimiser (nor its weight decay) moves LINN
        with torch.no_grad() if self.logic_weight == 0 else contextlib.nullcontext():
            s2 = self.linn.loss(features.detach(), actions.detach())
        out = {
            "loss_logic": self.logic_weight * s2["loss_logic"],
            "loss_logic_reg": self.logic_weight * s2["loss_logic_reg"],
            "logic_l2": s2["l2"],
        }
        for name, value in s2.items():
            if name.startswith("r") or name.startswith("logic_"):
                out[f"logic_{name}" if name.startswith("r") else name] = value
        with _held_out(self.linn):
            phi = self.linn.implication(
                features, actions.detach(), depth=self.feedback_posterior_depth
            )
            consistency = self.linn.sim(phi, self.linn.true_vector)
            out["loss_feedback_posterior"] = (
                -self.feedback_posterior_weight * consistency.clamp_min(1e-6).log().mean()
            )
            with torch.no_grad():
                chain = self.linn.conjoin(phi.detach(), normalize=True)
                out["global_chain"] = self.linn.sim(chain, self.linn.true_vector).mean()
        out["consistency_posterior"] = consistency.detach().mean()
        return out

    def _imagination_feedback(self, data: TensorDictBase) -> dict:
        keys = self.tensor_keys
        state = data.get(_next(keys.state)).detach().flatten(0, -2)
        belief = data.get(_next(keys.belief)).detach().flatten(0, -2)
        if self.imagination_starts is not None and self.imagination_starts < state.shape[0]:
            index = torch.randperm(state.shape[0], device=state.device)[: self.imagination_starts]
            state, belief = state[index], belief[index]
        features, actions = [torch.cat([belief, state], -1)], []
        prior = self.world_model.prior
        with _held_out(self.actor), set_exploration_type(ExplorationType.RANDOM):
            for _ in range(self.imagination_horizon):
                with torch.no_grad():
                    td = TensorDict(
                        {"state": state.detach(), "belief": belief.detach()}, [state.shape[0]]
                    )
                    action = self.actor(td).get("action")
                _, _, state, belief = prior(state, belief, action)
                actions.append(action)
                features.append(torch.cat([belief, state], -1))
        features = torch.stack(features, -2)
        actions = torch.stack(actions, -2)
        with _held_out(self.linn):
            # Eq. 12 alone: the negatives train LINN's discrimination, not System 1
            logic = self.linn.logic_loss(features, actions, negatives=0)
        return {
            "loss_feedback_imagination": self.feedback_imagination_weight * logic["loss_logic"],
            "consistency_imagination": logic["consistency"],
        }
