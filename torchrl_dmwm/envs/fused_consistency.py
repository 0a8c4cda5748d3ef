"""FusedConsistency: LogicConsistency's per-step score with LINN's linear maps folded together.

One imagined step of :class:`~torchrl_dmwm.envs.LogicConsistency` evaluates (paper Eq. 3, 7, 8,
10, 15) ``v = E_s(f)``, ``m = E_a(f, a)``, ``c_t = AND(v_t, m_t)``, the chain
``y = c_{t-α} ∧ (… ∧ c_t)``, ``φ = OR(NOT(y), E_s(f_{t+1}))`` and ``C = Sim(φ, T)``. Every
operator is a two-layer MLP (plus the low-rank cross term ``P((U x) ⊙ (V y))`` of AND / OR), so
between two non-linearities there are only linear maps, and consecutive linear maps are one
matrix. Written in the *hidden form* ``s = [relu(pre), (U x) ⊙ (V y)]`` of a binary operator,
whose output is ``s @ w_out + b2``:

- ``E_s``'s second layer is folded into its two consumers: the y-side of OR at the step that
  scores ``f_{t+1}`` and the x-side of AND at the next step (one GEMM from the hidden layer);
- ``E_a``'s second layer into AND's y-side; ``E_a``'s and ``E_s``'s first layers share one GEMM
  over ``f_{t+1}`` (the action term is added at the next step);
- ``c_t`` is kept in hidden form ``s_0``; the chain recursion ``s_k = [relu(W1x c_{t-k} + b1 +
  W1y y_{k-1}), U c_{t-k} ⊙ V y_{k-1}]`` is one ``[M, h+r] x [h+r, h+r]`` GEMM per depth with
  ``G = w_outᵀ [W1y; V]ᵀ``, and the x-side terms of each composition are computed once, when it
  enters the window (a ring of ``α + 1`` slots, contiguous per slot);
- NOT's first layer and OR's x-side read the deepest hidden state directly.

Per step: about a dozen GEMMs and a dozen element-wise ops, against about sixty kernels and
their Python dispatch for the operator calls. The maths is :meth:`LINN.consistency`'s up to
floating-point reassociation; :meth:`check` compares the two on a random trajectory, and
:class:`~torchrl_dmwm.envs.LogicConsistency` falls back to LINN's own operators if they ever
disagree.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from torchrl_dmwm.modules.logic import LINN
from torchrl_dmwm.modules.logic_operators import BinaryOperator, LowRankCross, NotOperator

__all__ = ["FusedConsistency"]


def _is_mlp(module: nn.Module) -> bool:
    """``Linear -> ReLU -> Linear`` with biases (LINN's ``_mlp``)."""
    return (
        isinstance(module, nn.Sequential)
        and len(module) == 3
        and isinstance(module[0], nn.Linear)
        and type(module[1]) is nn.ReLU
        and isinstance(module[2], nn.Linear)
        and module[0].bias is not None
        and module[2].bias is not None
    )


def _binary_parts(op: BinaryOperator, d: int):
    """``(W1x, W1y, b1, U, V, w_out, b2)`` of ``MLP(cat(x, y)) + P((U x) ⊙ (V y))`` in fp32.

    ``w_out = [W2, P]`` maps the hidden form ``[relu(pre), U x ⊙ V y]`` to the output.
    """
    first, last = op.mlp[0], op.mlp[2]
    w1 = first.weight.float()
    if op.cross is None:
        u = v = w1.new_zeros(0, d)
        p = w1.new_zeros(d, 0)
    else:
        u, v = op.cross.left.weight.float(), op.cross.right.weight.float()
        p = op.cross.out.weight.float()
    w_out = torch.cat([last.weight.float(), p], 1)
    return w1[:, :d], w1[:, d:], first.bias.float(), u, v, w_out, last.bias.float()


class FusedConsistency:
    """The no-gradient per-step score of :class:`LogicConsistency`, with folded weights.

    Built from a :class:`LINN` whose embeddings are ``Linear-ReLU-Linear``, whose AND / OR are
    :class:`BinaryOperator` s with the low-rank (or no) cross term and whose NOT is a
    :class:`NotOperator` (:meth:`supports`). The weights are read at construction: build one
    per rollout (LINN trains between rollouts). It holds the rolling window of the rollout:
    call :meth:`start` (or :meth:`load` to continue from compositions held elsewhere), then
    :meth:`step` once per imagined step.

    Args:
        linn: the LINN (System 2).
    """

    def __init__(self, linn: LINN):
        d, depth = linn.logic_dim, linn.depth
        self.d, self.window, self.feature_dim = d, depth + 1, linn.feature_dim
        device = linn.true_vector.device.type
        with torch.no_grad(), torch.autocast(device, enabled=False):  # exact fp32 products
            self._fold(linn)
        self.kappa = float(linn.kappa)
        self._cast: dict[torch.dtype, dict[str, Tensor]] = {}
        self._rings: dict[str, Tensor] | None = None
        self._features: Tensor | None = None  # f of the step, in the compute dtype
        self._count = 0
        self._carry: tuple[Tensor, Tensor] | None = None

    def _fold(self, linn: LINN) -> None:
        d = self.d
        es1, es2 = linn.state_embedding[0], linn.state_embedding[2]
        ea1, ea2 = linn.action_embedding[0], linn.action_embedding[2]
        features = linn.feature_dim
        a_x, a_y, a_b1, a_u, a_v, a_out, a_b2 = _binary_parts(linn.and_op, d)
        o_x, o_y, o_b1, o_u, o_v, o_out, o_b2 = _binary_parts(linn.or_op, d)
        n1, n2 = linn.not_op.mlp[0], linn.not_op.mlp[2]
        h, r = a_x.shape[0], a_u.shape[0]
        ho, ro = o_x.shape[0], o_u.shape[0]
        self.h, self.r, self.ho, self.ro = h, r, ho, ro
        self.embed_hidden = es1.weight.shape[0]
        mats = {}
        # f @ [W_s1; W_a1,f]^T: E_s's first layer now, E_a's feature part at the next step
        mats["first"] = torch.cat([es1.weight.float(), ea1.weight.float()[:, :features]]).T
        mats["first_b"] = torch.cat([es1.bias.float(), ea1.bias.float()])
        mats["action"] = ea1.weight.float()[:, features:].T  # [A, He]
        # E_s hidden -> [OR y-side (Yo) | AND x-side (Xa)] of v = E_s(f)
        consumers = torch.cat([torch.cat([o_y, o_v]), torch.cat([a_x, a_u])]).T  # [d, ho+ro+h+r]
        mats["state"] = es2.weight.float().T @ consumers
        mats["state_b"] = es2.bias.float() @ consumers + torch.cat(
            [o_b1, o_b1.new_zeros(ro + h + r)]
        )
        # E_a hidden -> AND y-side (Ya) of m = E_a(f, a), with AND's first bias
        and_y = torch.cat([a_y, a_v]).T  # [d, h+r]
        mats["act2"] = ea2.weight.float().T @ and_y
        mats["act2_b"] = ea2.bias.float() @ and_y + torch.cat([a_b1, a_b1.new_zeros(r)])
        # hidden form s of an AND output y = s @ w_out^T + b2
        w_right = torch.cat([a_y, a_v])  # y-side of the next chain step
        mats["chain"] = a_out.T @ w_right.T  # G: s_{k+1} = s_k @ G + (x-side of c_{t-k-1})
        g0 = a_b2 @ w_right.T
        mats["compose"] = a_out.T  # s_0 -> c_t
        mats["compose_b"] = a_b2
        mats["bias"] = a_out.T @ torch.cat([a_x, a_x.new_zeros(r, d)]).T  # s_0 -> x-side + g0
        mats["bias_b"] = (
            a_b2 @ torch.cat([a_x, a_x.new_zeros(r, d)]).T
            + torch.cat([a_b1, a_b1.new_zeros(r)])
            + g0
        )
        mats["left"] = a_out.T @ a_u.T  # s_0 -> U c_t
        mats["left_b"] = a_b2 @ a_u.T
        # the same x-side terms from a composition c itself (windows loaded from elsewhere)
        mats["ext"] = torch.cat([a_x, a_x.new_zeros(r, d), a_u]).T
        mats["ext_b"] = torch.cat([a_b1 + g0[:h], g0[h:], a_b1.new_zeros(r)])
        # IMPLY(y, v) = OR(NOT(y), v): NOT's first layer and OR's x-side from the hidden form
        or_x = torch.cat([o_x, o_u]).T  # [d, ho+ro]
        mats["not"] = a_out.T @ n1.weight.float().T
        mats["not_b"] = a_b2 @ n1.weight.float().T + n1.bias.float()
        mats["imply"] = a_out.T @ or_x
        mats["imply_b"] = (a_b2 + n2.bias.float()) @ or_x
        mats["imply_not"] = n2.weight.float().T @ or_x
        mats["or_out"] = o_out.T
        mats["or_b"] = o_b2
        mats["true"] = linn.true_vector.float() / linn.true_vector.float().norm()
        self._fp32 = {k: v.contiguous() for k, v in mats.items()}

    @staticmethod
    def supports(linn: LINN) -> bool:
        """Whether every operator of ``linn`` has the form the folding assumes."""

        def binary(op) -> bool:
            return (
                type(op) is BinaryOperator
                and _is_mlp(op.mlp)
                and (op.cross is None or type(op.cross) is LowRankCross)
            )

        return (
            _is_mlp(linn.state_embedding)
            and _is_mlp(linn.action_embedding)
            and binary(linn.and_op)
            and binary(linn.or_op)
            and type(linn.not_op) is NotOperator
            and _is_mlp(linn.not_op.mlp)
        )

    def _mats(self, dtype: torch.dtype) -> dict[str, Tensor]:
        if dtype not in self._cast:
            cast = {k: v.to(dtype) for k, v in self._fp32.items()}
            cast["true"] = self._fp32["true"]  # Sim is computed in fp32
            self._cast[dtype] = cast
        return self._cast[dtype]

    # ------------------------------------------------------------------ window
    @property
    def count(self) -> int:
        """Compositions pushed since the start."""
        return self._count

    def _allocate(self, batch: int, dtype: torch.dtype, device) -> None:
        width, d, h, r = self.window, self.d, self.h, self.r
        self._rings = {
            "c": torch.empty(width, batch, d, dtype=dtype, device=device),
            "bias": torch.empty(width, batch, h + r, dtype=dtype, device=device),
            "left": torch.empty(width, batch, r, dtype=dtype, device=device),
        }
        self._features = torch.empty(batch, self.feature_dim, dtype=dtype, device=device)
        # views made once: per depth step, only the GEMM and two in-place ops are dispatched
        self._slots = {k: list(v.unbind(0)) for k, v in self._rings.items()}
        pingpong = list(torch.empty(2, batch, h + r, dtype=dtype, device=device).unbind(0))
        self._chain_states = [(s, s[:, :h], s[:, h:]) for s in pingpong]
        self._count, self._carry = 0, None

    def _gather(self, belief: Tensor, state: Tensor) -> Tensor:
        """``cat(belief, state)`` ``[M, F]`` in the compute dtype, cast while copied."""
        features, split = self._features, belief.shape[-1]
        features[:, :split].copy_(belief)
        features[:, split:].copy_(state)
        return features

    def matches(self, batch: int, dtype: torch.dtype) -> bool:
        """Whether the held window is for this flat batch size and compute dtype."""
        rings = self._rings
        return rings is not None and rings["c"].shape[1] == batch and rings["c"].dtype == dtype

    def start(self, belief: Tensor, state: Tensor, dtype: torch.dtype) -> None:
        """Begin a rollout at ``f_0 = cat(belief, state)`` (``[M, ...]``) in compute ``dtype``."""
        self._allocate(belief.shape[0], dtype, belief.device)
        with torch.no_grad(), torch.autocast(belief.device.type, enabled=False):
            self._carry = self._embed(self._gather(belief, state))[1:]

    def load(
        self,
        compositions: list[Tensor],
        count: int,
        belief: Tensor,
        state: Tensor,
        dtype: torch.dtype,
    ) -> None:
        """Continue a rollout at step ``count`` from its compositions (oldest first) and ``f_t``.

        ``f_t = cat(belief, state)``; only the last ``α + 1`` compositions are read.
        """
        self._allocate(belief.shape[0], dtype, belief.device)
        m = self._mats(dtype)
        kept = compositions[-self.window :]
        h, r = self.h, self.r
        with torch.no_grad(), torch.autocast(belief.device.type, enabled=False):
            for j, c in enumerate(kept):
                slot = (count - len(kept) + j) % self.window
                c = c.to(dtype)
                extras = torch.addmm(m["ext_b"], c, m["ext"])
                self._rings["c"][slot] = c
                self._rings["bias"][slot] = extras[:, : h + r]
                self._rings["left"][slot] = extras[:, h + r :]
            self._carry = self._embed(self._gather(belief, state))[1:]
        self._count = count

    def entries(self) -> list[Tensor]:
        """The held compositions ``c`` ``[M, d]``, oldest to newest."""
        if self._rings is None:
            return []
        n = min(self._count, self.window)
        ring = self._rings["c"]
        return [ring[(self._count - n + j) % self.window] for j in range(n)]

    # ------------------------------------------------------------------ one step
    def _embed(self, features: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """``f -> (Yo, Xa, E_a feature part)``: OR y-side, AND x-side of ``E_s(f)``."""
        m = self._mats(features.dtype)
        he = self.embed_hidden
        pre = torch.addmm(m["first_b"], features, m["first"])  # [M, 2 He]
        hidden = pre[:, :he].relu_()
        sides = torch.addmm(m["state_b"], hidden, m["state"])
        yo = sides[:, : self.ho + self.ro]
        xa = sides[:, self.ho + self.ro :]
        return yo, xa, pre[:, he:]

    def _score(self, s: Tensor, yo: Tensor) -> Tensor:
        """``Sim(IMPLY(y, v), T)`` of ``y`` in hidden form ``s``, ``v`` given by its ``Yo``."""
        m, ho = self._mats(s.dtype), self.ho
        not_hidden = torch.addmm(m["not_b"], s, m["not"]).relu_()
        x = torch.addmm(m["imply_b"], s, m["imply"]).addmm_(not_hidden, m["imply_not"])
        x[:, :ho].add_(yo[:, :ho]).relu_()
        x[:, ho:].mul_(yo[:, ho:])
        phi = torch.addmm(m["or_b"], x, m["or_out"]).float()
        cos = (phi @ m["true"]).div_(torch.linalg.vector_norm(phi, dim=-1).clamp_min_(1e-8))
        return torch.sigmoid(cos.mul_(self.kappa))

    def step(
        self, action: Tensor, next_belief: Tensor, next_state: Tensor, depth0: bool = False
    ) -> tuple[Tensor, Tensor | None]:
        """Push ``c_t`` (from the carried ``f_t`` and ``action``) and score the step to ``f_{t+1}``.

        Args:
            action: ``a_t`` ``[M, A]``.
            next_belief: belief of ``f_{t+1}`` ``[M, B]``.
            next_state: state of ``f_{t+1}`` ``[M, S]``.
            depth0: also return the depth-0 score.

        Returns:
            ``C(φ^α_t)`` ``[M]`` (float32) and the depth-0 score or ``None``.
        """
        with torch.no_grad(), torch.autocast(next_belief.device.type, enabled=False):
            return self._step(action, self._gather(next_belief, next_state), depth0)

    def _step(self, action: Tensor, next_features: Tensor, depth0: bool):
        m, h, width = self._mats(next_features.dtype), self.h, self.window
        xa, feature_part = self._carry
        act_hidden = torch.addmm(feature_part, action.to(feature_part.dtype), m["action"]).relu_()
        s0 = torch.addmm(m["act2_b"], act_hidden, m["act2"])  # Ya, becomes s_0 in place
        s0[:, :h].add_(xa[:, :h]).relu_()
        s0[:, h:].mul_(xa[:, h:])
        slot, rings = self._count % width, self._rings
        torch.addmm(m["compose_b"], s0, m["compose"], out=rings["c"][slot])
        torch.addmm(m["bias_b"], s0, m["bias"], out=rings["bias"][slot])
        torch.addmm(m["left_b"], s0, m["left"], out=rings["left"][slot])
        self._count += 1
        s = s0  # the chain (Eq. 10) in hidden form, newest to oldest composition
        bias, left, chain = self._slots["bias"], self._slots["left"], m["chain"]
        for k in range(1, min(self._count, width)):
            older = (slot - k) % width
            out, hidden, cross = self._chain_states[k % 2]
            s = torch.addmm(bias[older], s, chain, out=out)
            hidden.relu_()
            cross.mul_(left[older])
        yo, xa_next, feature_next = self._embed(next_features)
        self._carry = (xa_next, feature_next)
        return self._score(s, yo), (self._score(s0, yo) if depth0 else None)

    # ------------------------------------------------------------------ self-check
    def check(self, linn: LINN, seed: int = 0) -> bool:
        """Whether the fused steps give ``linn.consistency`` (and depth 0) on a random trajectory.

        The trajectory is longer than the window, so that it wraps; computed in fp32. The
        tolerance allows the rounding of the folded products: on a trained LINN (state
        cartpole-balance at 50k env steps) one score in the middle of Sim's range, where the
        cosine is ill-conditioned, differed by 7.5e-6 while the rest agreed to 1e-7; a wrong
        fold moves the scores by 1e-2 or more.
        """
        gen = torch.Generator().manual_seed(seed)
        steps, device = self.window + 2, self._fp32["first"].device
        features = torch.randn(2, steps + 1, linn.feature_dim, generator=gen).to(device)
        actions = torch.rand(2, steps, linn.action_dim, generator=gen).to(device) * 2 - 1
        belief, state = features[..., :1], features[..., 1:]  # any split of f
        with torch.no_grad(), torch.autocast(device.type, enabled=False):
            with linn.deterministic_order():
                expected = linn.consistency(features, actions)
                expected0 = linn.consistency(features, actions, depth=0)
            self.start(belief[:, 0], state[:, 0], torch.float32)
            scores = [
                self.step(actions[:, t], belief[:, t + 1], state[:, t + 1], True)
                for t in range(steps)
            ]
            got, got0 = zip(*scores, strict=True)
            self._rings, self._features, self._count, self._carry = None, None, 0, None

        def close(a, b):
            return bool(torch.allclose(torch.stack(a, -1), b, rtol=1e-4, atol=1e-5))

        return close(got, expected) and close(got0, expected0)
