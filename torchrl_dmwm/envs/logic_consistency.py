"""LogicConsistency: System 2's per-step consistency of an imagined rollout (paper §2.2-2.3).

At every imagined step ``t`` the transform composes ``c_t = AND(E_s(f_t), E_a(f_t, a_t))``
(Eq. 8, ``f = cat(belief, state)``), chains the last ``α + 1`` compositions
``chain^α_t = c_{t-α} ∧ … ∧ c_t`` (Eq. 10, DESIGN §4) and writes
``C(φ^α_t) = Sim(IMPLY(chain^α_t, E_s(f_{t+1})), T)`` (Eq. 15's consistency function) under
``("next", "logic", "consistency")``. It gives the numbers :meth:`LINN.consistency` gives on the
whole trajectory in one batch, at a cost per step that does not grow with ``t``. Without
gradients the step is :class:`~torchrl_dmwm.envs.fused_consistency.FusedConsistency` (LINN's
linear maps folded together); with them, LINN's operators and :meth:`LINN.chain_last`.

Where the window lives. The last ``α`` compositions are held by the transform (like TorchRL's
``CatFrames``), in time-major ring buffers read through views, not in the TensorDict: TorchRL's
``rollout`` stacks every entry of every step, so an ``[α, d]`` window carried as state would
store ``H`` copies of it twice (root and ``"next"``): 1.5 GB and seconds of copying per actor
update at the paper's sizes (3200 starts, H = α = 30, d = 64), several times the rollout. The
TensorDict carries only the step index ``("logic", "step")``, so the transform can tell a
continuation of its rollout from a fresh start: a start without it (raw posterior starts) or at
step 0 (after ``env.reset``) begins a new chain; a continuation must be at the step the window is
at and hold the belief the transform last emitted, else it raises instead of mixing rollouts.
"""

from __future__ import annotations

import math
import warnings

import torch
from tensordict import TensorDictBase
from torch import Tensor
from torchrl.data import Composite, Unbounded
from torchrl.envs.transforms import Transform

from torchrl_dmwm.envs.fused_consistency import FusedConsistency
from torchrl_dmwm.envs.imagination import DMWMImaginationEnv
from torchrl_dmwm.modules.logic import LINN

__all__ = ["LogicConsistency"]

CONSISTENCY_KEY = ("logic", "consistency")
DEPTH0_KEY = ("logic", "consistency_depth0")
STEP_KEY = ("logic", "step")


class LogicConsistency(Transform):
    """Per-step logical consistency ``C(φ^α_t)`` of an imagined rollout (Eq. 10, 15).

    Writes ``("next", "logic", "consistency")`` ``[..., 1]`` (float32) at every step and, with
    ``depth0=True``, ``("next", "logic", "consistency_depth0")`` (the one-step rule
    ``φ_t: c_t → f_{t+1}``, Eq. 9); both are observations, so after ``step_mdp`` the root holds
    the score of the transition into the current state (NaN after a reset, where there is none).
    ``("logic", "step")`` counts the imagined steps since the start.

    Scores are computed in LINN's deterministic operator order (DESIGN §2: no random AND / OR
    input swap), so they match ``LINN.consistency`` in eval mode, and without gradients unless
    ``reward_shaping`` is set. With ``fused=True`` (default) a no-gradient step is computed by
    :class:`~torchrl_dmwm.envs.fused_consistency.FusedConsistency`, LINN's operators with their
    consecutive linear maps folded into one matrix each (one small GEMM per chain depth), where
    LINN has the MLP + low-rank (or no) cross form; it is checked against
    :meth:`LINN.consistency` the first time it is built and falls back to LINN's operators
    (:meth:`LINN.chain_last` over the window) if they disagree.

    Reward shaping (NOT in the paper, off by default): with ``reward_shaping=λ > 0`` the step's
    reward becomes ``r + λ ln C(φ^α_t)``. Gradients then flow from the shaped reward through the
    imagined features and actions into the actor; the LINN parameters are not trained by it
    (``DreamerActorLoss`` holds the whole env, this transform included, out of the graph with
    ``hold_out_net``; elsewhere freeze LINN yourself). This path keeps the window as a list of
    compositions, stacks it at each step (a copy of ``α + 1`` vectors per sample) and uses
    ``chain_last``.

    Use on a ``TransformedEnv`` of :class:`~torchrl_dmwm.envs.DMWMImaginationEnv`; start each
    rollout from ``env.reset(starts)`` (as ``DreamerActorLoss`` does) and do not interleave
    rollouts of one env. Partial resets are not supported (imagination never resets). Outside
    an env, calling the transform on a ``[..., T]`` rollout scores it in one batch (see
    :meth:`forward`).

    Args:
        linn: the LINN (System 2); its ``depth`` is the chain depth ``α``.

    Keyword Args:
        depth0: also write the depth-0 consistency.
        reward_shaping: ``λ`` of the shaped reward ``r + λ ln C``; ``0`` disables it.
        reward_key: the reward entry that shaping modifies.
        fused: use the folded operators where LINN's form allows it.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.envs import TransformedEnv
        >>> from torchrl_dmwm.envs import DMWMImaginationEnv
        >>> from torchrl_dmwm.modules.logic import LINN
        >>> from torchrl_dmwm.modules.world_model import DMWMWorldModel
        >>> wm = DMWMWorldModel((5,), 2, belief_dim=16, state_dim=4, hidden_dim=16,
        ...                     embedding_dim=16)
        >>> linn = LINN(wm.feature_dim, 2, logic_dim=8, embed_hidden=16, op_hidden=8, depth=3)
        >>> env = TransformedEnv(DMWMImaginationEnv(wm), LogicConsistency(linn))
        >>> starts = TensorDict({"state": torch.randn(8, 4), "belief": torch.randn(8, 16)}, [8])
        >>> rollout = env.rollout(5, auto_reset=False, tensordict=env.reset(starts))
        >>> rollout["next", "logic", "consistency"].shape
        torch.Size([8, 5, 1])
    """

    def __init__(
        self,
        linn: LINN,
        *,
        depth0: bool = False,
        reward_shaping: float = 0.0,
        reward_key="reward",
        fused: bool = True,
    ):
        if not isinstance(linn, LINN):
            raise TypeError(f"LogicConsistency needs a LINN, got {type(linn).__name__}.")
        if reward_shaping < 0 or not math.isfinite(reward_shaping):
            raise ValueError(f"reward_shaping must be a finite λ >= 0, got {reward_shaping}.")
        out_keys = [CONSISTENCY_KEY, STEP_KEY] + ([DEPTH0_KEY] if depth0 else [])
        super().__init__(in_keys=["belief", "state", "action"], out_keys=out_keys)
        self.linn = linn
        self.depth0 = depth0
        self.reward_shaping = float(reward_shaping)
        self.reward_key = reward_key
        self.fused = fused and FusedConsistency.supports(linn)
        self._fused_checked = False
        self._clear()

    def train(self, mode: bool = True) -> LogicConsistency:
        """Set this transform's mode, not the mode of the LINN it shares with its owner.

        TorchRL's ``TransformedEnv`` puts every transform it receives in eval mode, and
        ``nn.Module.train`` would pass that on to the LINN, which ``DMWMLoss`` trains with the
        random AND / OR input swap of training mode (DESIGN §2). The scores here use LINN's
        deterministic order in either mode, so the LINN's own mode is left to its owner.
        """
        if not isinstance(mode, bool):
            raise ValueError(f"training mode is expected to be boolean, got {mode!r}.")
        self.training = mode  # the LINN is this transform's only submodule
        return self

    # ------------------------------------------------------------------ window state
    def _clear(self) -> None:
        self._count = 0  # compositions pushed since the start of the rollout
        # the window lives in one of three places (the others are None): the folded scorer's
        # rings (no-grad, fused), a ring buffer [2W, M, d] (no-grad, LINN's operators) or the
        # last W compositions (gradient)
        self._scorer: FusedConsistency | None = None  # rebuilt per rollout: LINN may have trained
        self._buffer: Tensor | None = None
        self._history: list[Tensor] | None = None
        self._v_next: Tensor | None = None  # E_s(f_{t+1}) of the last step = v of the next one
        self._last_belief: Tensor | None = None
        self._last_step: Tensor | None = None  # the step count this transform last wrote
        self._batch: torch.Size | None = None

    @property
    def _width(self) -> int:
        """Compositions the deepest chain reads: ``α + 1``."""
        return self.linn.depth + 1

    def _new_scorer(self) -> FusedConsistency | None:
        """A :class:`FusedConsistency` of the current LINN weights (checked on the first build)."""
        if not self.fused:
            return None
        scorer = FusedConsistency(self.linn)
        if not self._fused_checked:
            if not scorer.check(self.linn):
                warnings.warn(
                    "LogicConsistency: the folded operators disagree with LINN.consistency for "
                    "this LINN; falling back to LINN's operators.",
                    stacklevel=4,
                )
                self.fused = False
                return None
            self._fused_checked = True
        return scorer

    def _entries(self) -> list[Tensor]:
        """The held compositions ``[M, d]``, oldest to newest."""
        if self._history is not None:
            return list(self._history)
        if self._scorer is not None and self._scorer.count == self._count:
            return self._scorer.entries()
        if self._buffer is None or self._count == 0:
            return []
        return list(self._ring_window().unbind(0))

    def _ring_window(self) -> Tensor:
        """The held entries as a time-major view ``[n, M, d]``, oldest first."""
        width, last = self._width, (self._count - 1) % self._width
        n = min(self._count, width)
        return self._buffer[last + width - n + 1 : last + width + 1]

    def _write(self, step: int, entry: Tensor) -> None:
        position = step % self._width  # written twice, so that the window is one slice
        self._buffer[position] = entry
        self._buffer[position + self._width] = entry

    def _push(self, c: Tensor, grad: bool) -> Tensor:
        """Append ``c_t`` ``[M, d]`` to the window of LINN's operators; return ``chain^α_t``."""
        width, linn = self._width, self.linn
        if grad:  # differentiable: a list of compositions, stacked (copied) once per step
            history = self._history if self._history is not None else self._entries()
            self._history, self._buffer = (history + [c])[-width:], None
        else:
            buffer = self._buffer
            if buffer is None or buffer.dtype != c.dtype or buffer.shape[1] != c.shape[0]:
                entries = self._entries()  # (re)build, e.g. after a switch of path
                # time-major [2W, M, d]: every entry is one contiguous block
                self._buffer, self._history = c.new_empty(2 * width, *c.shape), None
                for j, entry in enumerate(entries):
                    self._write(self._count - len(entries) + j, entry.to(c.dtype))
            self._write(self._count, c)
        self._scorer = None
        self._count += 1
        if grad:
            return linn.chain_last(torch.stack(self._history, -2))[-1]
        return linn.chain_last(self._ring_window().transpose(0, 1))[-1]

    def _fused_step(
        self, latents: tuple[Tensor, ...], action: Tensor
    ) -> tuple[Tensor, Tensor | None] | None:
        """The step with the folded operators, or ``None`` where they are not used.

        ``latents``: flat ``belief``, ``state``, ``next belief``, ``next state``.
        """
        belief, state, next_belief, next_state = latents
        device = belief.device.type
        dtype = (
            torch.get_autocast_dtype(device)
            if torch.is_autocast_enabled(device)
            else torch.promote_types(belief.dtype, state.dtype)
        )
        scorer = self._scorer
        if scorer is None or scorer.count != self._count:  # new rollout, or a switch of path
            entries = self._entries()
            scorer = self._new_scorer()
            if scorer is None:
                return None
            if self._count == 0:
                scorer.start(belief, state, dtype)
            else:
                scorer.load(entries, self._count, belief, state, dtype)
        elif not scorer.matches(belief.shape[0], dtype):
            scorer.load(scorer.entries(), self._count, belief, state, dtype)
        out = scorer.step(action, next_belief, next_state, self.depth0)
        self._scorer, self._buffer, self._history, self._v_next = scorer, None, None, None
        self._count = scorer.count
        return out

    def _resume(self, step: Tensor | None, belief: Tensor, batch: torch.Size) -> bool:
        """Whether this step continues the held rollout (``False``: start a fresh chain)."""
        if step is None:
            return False
        if step is self._last_step and belief is self._last_belief and batch == self._batch:
            return True  # this transform's own last output: no look at (and wait for) the values
        low, high = (int(x) for x in step.aminmax())
        if high == 0:
            return False
        last = self._last_belief
        if (
            low == high == self._count
            and self._batch == batch
            and last is not None
            and (belief is last or (belief.shape == last.shape and torch.equal(belief, last)))
        ):
            return True
        if low == high == self._count and self._batch is not None and batch != self._batch:
            raise RuntimeError(
                f"LogicConsistency: step {high} comes with batch {tuple(batch)}, a part of the "
                f"rollout's {tuple(self._batch)}: partial steps (a rollout stepping only its "
                "unfinished elements, as break_when_all_done=True does) are not supported; roll "
                "out with break_when_any_done=True."
            )
        if low != high:
            raise RuntimeError(
                f"LogicConsistency: {STEP_KEY} ranges over {low}..{high} in this batch; partial "
                "resets are not supported (imagination rollouts start and stop together)."
            )
        raise RuntimeError(
            f"LogicConsistency: the input is at imagined step {high}, but the window this "
            f"transform holds belongs to another rollout (at step {self._count}, batch "
            f"{tuple(self._batch or ())}). Start each rollout from env.reset(starts) and do not "
            "interleave rollouts of one env."
        )

    # ------------------------------------------------------------------ TorchRL hooks
    def _reset(
        self, tensordict: TensorDictBase | None, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        reset = None if tensordict is None else tensordict.get("_reset", None)
        if reset is not None and not reset.all():
            raise NotImplementedError(
                "LogicConsistency: partial resets are not supported (imagination rollouts "
                "start and stop together); reset the whole batch."
            )
        self._clear()
        shape = tensordict_reset.batch_size
        device = tensordict_reset.device
        tensordict_reset.set(STEP_KEY, torch.zeros(*shape, 1, dtype=torch.int64, device=device))
        undefined = torch.full((*shape, 1), float("nan"), device=device)
        tensordict_reset.set(CONSISTENCY_KEY, undefined)
        if self.depth0:
            tensordict_reset.set(DEPTH0_KEY, undefined.clone())
        return tensordict_reset

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        linn, batch = self.linn, tensordict.batch_size
        belief = self._get(tensordict, "belief")
        next_belief = self._get(next_tensordict, "belief")

        def flat(x):  # the window is kept for a flat batch [M, ...]
            return x.reshape(-1, x.shape[-1])

        state = self._get(tensordict, "state")
        action = self._get(tensordict, "action")
        env = getattr(self, "container", None)
        if env is not None and isinstance(env.base_env, DMWMImaginationEnv):
            action = env.base_env.clip_action(action)  # E_a reads the action that acted
        action = flat(action)
        next_state = self._get(next_tensordict, "state")
        if not self._resume(tensordict.get(STEP_KEY, None), belief, batch):
            self._clear()
        grad = self.reward_shaping > 0 and torch.is_grad_enabled()
        fused = None
        if not grad and self.fused:
            with torch.no_grad():
                fused = self._fused_step(
                    tuple(map(flat, (belief, state, next_belief, next_state))), action
                )
        if fused is not None:
            consistency, depth0 = fused
        else:
            features = flat(torch.cat([belief, state], -1))  # f_t
            next_features = flat(torch.cat([next_belief, next_state], -1))
            with torch.set_grad_enabled(grad), linn.deterministic_order():
                if self._count > 0 and self._v_next is not None:
                    v = self._v_next  # E_s(f_t), computed as E_s(f_{t+1}) at the last step
                else:
                    v = linn.embed_state(features)
                # m_t = E_a(cat(f_t, a_t)) (Eq. 3), concatenated in one go
                m = linn.action_embedding(torch.cat([features, action.to(features.dtype)], -1))
                c = linn.logic_and(v, m)  # c_t (Eq. 8)
                deepest = self._push(c, grad)  # chain^α_t (Eq. 10); chain^0_t is c_t
                self._v_next = linn.embed_state(next_features)
                imply = linn.logic_imply
                consistency = linn.sim(imply(deepest, self._v_next), linn.true_vector)
                if self.depth0:
                    depth0 = linn.sim(imply(c, self._v_next), linn.true_vector)
        self._last_belief, self._batch = next_belief, batch
        next_tensordict.set(CONSISTENCY_KEY, consistency.reshape(*batch, 1))
        if self.depth0:
            next_tensordict.set(DEPTH0_KEY, depth0.reshape(*batch, 1))
        count = torch.full((*batch, 1), self._count, dtype=torch.int64, device=state.device)
        next_tensordict.set(STEP_KEY, count)
        self._last_step = count
        if self.reward_shaping > 0:
            reward = self._get(next_tensordict, self.reward_key)
            bonus = self.reward_shaping * torch.log(consistency).reshape(*batch, 1)
            next_tensordict.set(self.reward_key, reward + bonus.to(reward.dtype))
        return next_tensordict

    def _get(self, tensordict: TensorDictBase, key) -> Tensor:
        value = tensordict.get(key, None)
        if value is None:
            raise KeyError(f"LogicConsistency: the step's TensorDict has no entry {key!r}.")
        return value

    def transform_action_spec(self, action_spec: Composite) -> Composite:
        action = action_spec.get("action", None)
        if action is not None and action.shape[-1:] != (self.linn.action_dim,):
            raise ValueError(
                f"the env's actions have shape {tuple(action.shape)}, the LINN expects "
                f"{self.linn.action_dim}-dim actions."
            )
        return action_spec

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        for key in ("state", "belief"):
            if key not in observation_spec.keys():
                raise KeyError(
                    f"LogicConsistency needs an env with a {key!r} observation (an imagination "
                    f"env); this one has {list(observation_spec.keys(True, True))}."
                )
        feature_dim = observation_spec["state"].shape[-1] + observation_spec["belief"].shape[-1]
        if feature_dim != self.linn.feature_dim:
            raise ValueError(
                f"the env's features cat(belief, state) have {feature_dim} dims, the LINN "
                f"expects {self.linn.feature_dim}."
            )
        shape, device = observation_spec.shape, observation_spec.device
        specs = {
            "consistency": Unbounded((*shape, 1), device=device),
            "step": Unbounded((*shape, 1), dtype=torch.int64, device=device),
        }
        if self.depth0:
            specs["consistency_depth0"] = Unbounded((*shape, 1), device=device)
        logic = observation_spec.get("logic", None)
        if logic is None:
            observation_spec["logic"] = Composite(specs, shape=shape, device=device)
        else:
            logic.update(specs)
        return observation_spec

    # ------------------------------------------------------------------ outside an env
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Score a whole ``[..., T]`` rollout in one batch with :meth:`LINN.consistency`.

        Reads root ``"belief"`` / ``"state"`` / ``"action"`` and ``("next", "belief" |
        "state")``, uses ``features = [f_0, f_1, …, f_T]`` (the start, then every next state)
        and writes ``("next", "logic", "consistency")`` (and the depth-0 score) as the env
        transform would for a rollout started from a reset. No gradients unless
        ``reward_shaping`` is set; the reward is not modified.
        """
        if tensordict.ndim < 1:
            raise ValueError("LogicConsistency.forward: expected a [..., T] rollout.")
        start = torch.cat([self._get(tensordict, "belief"), self._get(tensordict, "state")], -1)[
            ..., :1, :
        ]
        following = torch.cat(
            [self._get(tensordict, ("next", "belief")), self._get(tensordict, ("next", "state"))],
            -1,
        )
        features = torch.cat([start, following], -2)
        actions = self._get(tensordict, "action")
        linn = self.linn
        with torch.set_grad_enabled(self.reward_shaping > 0), linn.deterministic_order():
            tensordict.set(
                ("next", *CONSISTENCY_KEY), linn.consistency(features, actions)[..., None]
            )
            if self.depth0:
                depth0 = linn.consistency(features, actions, depth=0)
                tensordict.set(("next", *DEPTH0_KEY), depth0[..., None])
        return tensordict
