"""LINN-S2: the logic-integrated neural network ("System 2") of DMWM (paper §2.2, Eq. 3–14).

States and actions are embedded as logic vectors, learned operators NOT / AND / OR / IMPLY act on
them (:mod:`torchrl_dmwm.modules.logic_operators`), the regularisers r1–r14 keep the operators close
to Boolean algebra, and a depth-α chain of conjunctions of past (state ∧ action) compositions must
imply the next state. DESIGN.md §2–§4 settles where the paper is ambiguous; in particular the chain
is computed as α batched calls over the whole time grid, never as a loop over time steps.

Dtypes: under ``torch.autocast("cpu", torch.bfloat16)`` logic vectors are bf16, while scores
(:meth:`LINN.sim`, :meth:`LINN.consistency`) and every loss term are float32.
"""

from __future__ import annotations

import contextlib
import math
from typing import NamedTuple

import torch
from torch import Tensor, nn

from torchrl_dmwm.modules.logic_operators import (
    BinaryOperator,
    NotOperator,
    _mlp,
    logic_similarity,
    unit_vectors,
)

__all__ = ["LINN"]


class LINN(nn.Module):
    """Logic-integrated neural network, DMWM's System 2 (paper §2.2).

    Reference: Wang et al., "Dual-Mind World Models", NeurIPS 2025, §2.2 and Appendix G; operators
    after Shi et al., "Neural Logic Reasoning", CIKM 2020.

    Args:
        feature_dim: size ``F`` of the System 1 features (``cat(belief, state)``, DESIGN §2).
        action_dim: size ``A`` of an action.
        logic_dim: size ``d`` of a logic vector (paper: 64).
        embed_hidden: hidden width of the embeddings ``E_s``, ``E_a`` (Eq. 3).
        op_hidden: hidden width of the NOT / AND / OR MLPs (Eq. 4–6).
        depth: maximum reasoning depth ``Λ`` (paper: 30).
        cross: cross term of AND / OR: ``"lowrank"`` (default), ``"bilinear"`` (the paper's
            Conv2D over the Kronecker product, d³ weights) or ``"none"``. Measured with
            ``benchmarks/bench_linn.py --quality`` (synthetic system, negatives 2, d 64, depth 3,
            3 seeds): AUC lowrank 0.92, bilinear 0.94, none 0.91; loss cost at B 50 × T 64 ×
            depth 30: lowrank about 1.0-1.05x ``"none"``, bilinear about 7x lowrank (its chain
            fold pays d³ per vector).
        cross_rank: rank of the ``"lowrank"`` cross term.
        kappa: sharpness of ``Sim`` (scores in ``[sigmoid(-kappa), sigmoid(kappa)]``), > 0.
        input_swap: if ``True`` (the paper's) AND / OR swap their inputs at random per sample
            in training mode (order independence, DESIGN §2); ``False`` keeps the order in
            every mode, as the training script trained LINN from commit 5a1ef00 to 8710f07.
        negatives: number of mismatched next states per step that must be implied false (BCE as
            in Shi et al. 2020); ``0`` is the paper's setting.
        negatives_from: where a mismatched next state comes from: ``"batch"`` (default) any
            other ``(batch, time)`` position; ``"trajectory"`` another step of the same
            trajectory, a harder negative that only the dynamics tell apart (not in the paper).
        sum_depths: if ``True`` the logic loss sums over every depth ``0..depth`` (Eq. 14),
            otherwise it uses the deepest chain only.
        reg_samples: at most this many vectors form the regulariser set ``W`` per call.
        beta_reg: weight of ``L_reg``.
        beta_l2: weight of ``L_ℓ2`` (Eq. 13, vector part; the weight part of Eq. 13 is weight
            decay, which belongs to the optimiser).
        seed: seeds the fixed random unit vector ``T``; parameters follow the global RNG like any
            ``nn.Module``.

    Attributes:
        check_finite: if ``True`` (default) the trajectory-level methods raise ``ValueError`` on
            non-finite inputs; set to ``False`` to skip the check.

    Examples:
        >>> linn = LINN(feature_dim=10, action_dim=2, logic_dim=16, depth=3)
        >>> features, actions = torch.randn(4, 8, 10), torch.rand(4, 7, 2)
        >>> out = linn.loss(features, actions)
        >>> out["loss_s2"].backward()
        >>> linn.consistency(features, actions).shape
        torch.Size([4, 7])
    """

    check_finite: bool = True

    def __init__(
        self,
        feature_dim: int,
        action_dim: int,
        *,
        logic_dim: int = 64,
        embed_hidden: int = 200,
        op_hidden: int = 64,
        depth: int = 30,
        cross: str = "lowrank",
        cross_rank: int = 8,
        kappa: float = 1.0,
        input_swap: bool = True,
        negatives: int = 0,
        negatives_from: str = "batch",
        sum_depths: bool = True,
        reg_samples: int = 256,
        beta_reg: float = 1.0,
        beta_l2: float = 1e-5,
        seed: int = 0,
    ):
        super().__init__()
        if depth < 0 or negatives < 0 or reg_samples < 1:
            raise ValueError("depth and negatives must be >= 0 and reg_samples >= 1")
        sizes = dict(feature_dim=feature_dim, action_dim=action_dim, logic_dim=logic_dim)
        sizes.update(embed_hidden=embed_hidden, op_hidden=op_hidden)
        if cross == "lowrank":
            sizes["cross_rank"] = cross_rank
        if bad := [f"{name}={value}" for name, value in sizes.items() if value < 1]:
            raise ValueError(f"{', '.join(bad)}: LINN's sizes must be >= 1")
        if negatives_from not in ("batch", "trajectory"):
            raise ValueError(
                f"negatives_from must be 'batch' or 'trajectory', got {negatives_from!r}"
            )
        if not math.isfinite(kappa) or kappa <= 0:
            raise ValueError(f"kappa must be a finite number > 0, got {kappa}")
        self.feature_dim, self.action_dim, self.logic_dim = feature_dim, action_dim, logic_dim
        self.depth, self.cross_type, self.kappa = depth, cross, kappa
        self.negatives, self.sum_depths, self.reg_samples = negatives, sum_depths, reg_samples
        self.negatives_from = negatives_from
        self.beta_reg, self.beta_l2 = beta_reg, beta_l2
        self.state_embedding = _mlp(feature_dim, embed_hidden, logic_dim)
        self.action_embedding = _mlp(feature_dim + action_dim, embed_hidden, logic_dim)
        self.not_op = NotOperator(logic_dim, op_hidden)
        self.and_op = BinaryOperator(logic_dim, op_hidden, cross, cross_rank)
        self.or_op = BinaryOperator(logic_dim, op_hidden, cross, cross_rank)
        self.and_op.deterministic = self.or_op.deterministic = not input_swap
        true = torch.randn(logic_dim, generator=torch.Generator().manual_seed(seed))
        self.register_buffer("true_vector", true / true.norm())

    # ------------------------------------------------------------------ embeddings (Eq. 3, 8)
    def embed_state(self, features: Tensor) -> Tensor:
        """State logic embedding ``v = E_s(features)`` (Eq. 3), ``[..., F] -> [..., d]``."""
        self._check_dim(features, self.feature_dim, "features")
        return self.state_embedding(features)

    def embed_action(self, features: Tensor, action: Tensor) -> Tensor:
        """Action logic embedding ``m = E_a(cat(features, action))`` (Eq. 3), ``[..., d]``."""
        self._check_dim(features, self.feature_dim, "features")
        self._check_dim(action, self.action_dim, "action")
        return self.action_embedding(torch.cat([features, action.to(features.dtype)], dim=-1))

    def compose(self, features: Tensor, action: Tensor) -> Tensor:
        """Local composition ``c = AND(v, m)`` (Eq. 8), ``[..., d]``."""
        return self.logic_and(self.embed_state(features), self.embed_action(features, action))

    # ------------------------------------------------------------------ operators (Eq. 4-7)
    def logic_not(self, x: Tensor) -> Tensor:
        """``NOT(x) = x + MLP(x)`` (Eq. 6)."""
        return self.not_op(x)

    def logic_and(self, x: Tensor, y: Tensor) -> Tensor:
        """``AND(x, y) = MLP(cat(x, y)) + cross(x, y)`` (Eq. 4); random input swap in training."""
        return self.and_op(x, y)

    def logic_or(self, x: Tensor, y: Tensor) -> Tensor:
        """``OR(x, y) = MLP(cat(x, y)) + cross(x, y)`` (Eq. 5); random input swap in training."""
        return self.or_op(x, y)

    def logic_imply(self, x: Tensor, y: Tensor) -> Tensor:
        """``IMPLY(x, y) = OR(NOT(x), y)`` (Eq. 7)."""
        return self.or_op(self.not_op(x), y)

    def sim(self, x: Tensor, y: Tensor) -> Tensor:
        """``Sim(x, y) = sigmoid(kappa · cos(x, y))`` (after Eq. 12), ``[...]`` in >= float32."""
        return logic_similarity(x, y, self.kappa)

    @property
    def false_vector(self) -> Tensor:
        """``F = NOT(T)``, recomputed at every access (DESIGN §2)."""
        return self.logic_not(self.true_vector)

    @contextlib.contextmanager
    def deterministic_order(self):
        """Context in which AND / OR keep their input order even in training mode."""
        ops, before = (
            (self.and_op, self.or_op),
            (self.and_op.deterministic, self.or_op.deterministic),
        )
        for op in ops:
            op.deterministic = True
        try:
            yield
        finally:
            for op, flag in zip(ops, before, strict=True):
                op.deterministic = flag

    # ------------------------------------------------------------------ reasoning chain (§4)
    def _blocks(self, c: Tensor, depth: int) -> list[Tensor]:
        """The distinct chain values, ``min(depth, T-1)`` batched AND calls (DESIGN §4).

        ``blocks[j][..., s, :] = chain^j_{s+j}``: block ``j`` holds depth ``j`` at the positions
        ``t >= j`` only, because for ``t < j`` the chain has stopped growing
        (``chain^j_t = chain^t_t``, the first entry of block ``t``).
        """
        return list(self._iter_blocks(c, depth))

    def _iter_blocks(self, c: Tensor, depth: int):
        """:meth:`_blocks` one at a time, each computed when asked for."""
        steps = c.shape[-2]
        block = c
        yield block
        for j in range(1, min(depth, steps - 1) + 1):
            # chain^j_t = AND(c_{t-j}, chain^{j-1}_t) for t >= j
            block = self.logic_and(c[..., : steps - j, :], block[..., 1:, :])
            yield block

    @staticmethod
    def _deepest(blocks: list[Tensor]) -> Tensor:
        """Deepest chain at every position: ``chain^t_t`` for ``t < K``, then block ``K``."""
        if len(blocks) == 1:
            return blocks[0]
        return torch.cat([b[..., :1, :] for b in blocks[:-1]] + [blocks[-1]], dim=-2)

    def _fold(self, c: Tensor, depth: int) -> Tensor:
        """Chains ``[min(depth, T-1)+1, ..., T, d]`` (deeper ones would repeat the last)."""
        blocks = self._blocks(c, depth)
        firsts = [b[..., :1, :] for b in blocks]
        return torch.stack(
            [blocks[0]] + [torch.cat(firsts[:k] + [blocks[k]], -2) for k in range(1, len(blocks))]
        )

    @staticmethod
    def _repeat_last(x: Tensor, total: int) -> Tensor:
        """Pads ``x`` along dim 0 to ``total`` entries by repeating its last entry."""
        if x.shape[0] == total:
            return x
        return torch.cat([x, x[-1:].expand(total - x.shape[0], *x.shape[1:])])

    def chain(self, compositions: Tensor) -> Tensor:
        """Reasoning chain of DESIGN §4 (Eq. 10): ``[..., T, d] -> [depth+1, ..., T, d]``.

        ``chain^0_t = c_t``; ``chain^k_t = AND(c_{t-k}, chain^{k-1}_t)`` where ``t - k >= 0``, else
        ``chain^{k-1}_t``. Computed as ``min(depth, T-1)`` batched AND calls over the whole grid.
        The dtype is the promotion of the input's and the operators' (``chain^0`` is the input).
        """
        self._check_dim(compositions, self.logic_dim, "compositions")
        return self._repeat_last(self._fold(compositions, self.depth), self.depth + 1)

    def chain_last(self, c_window: Tensor) -> Tensor:
        """Chain at every depth for the newest position of a rolling window.

        Args:
            c_window: compositions ``[..., W, d]``, oldest to newest; only the newest
                ``depth + 1`` are used.

        Returns:
            ``[depth+1, ..., d]``; equals ``chain(c)[:, ..., -1, :]`` (in deterministic order)
            when the window covers the last ``min(T, depth+1)`` compositions of ``c``.
        """
        self._check_dim(c_window, self.logic_dim, "c_window")
        c_window = c_window[..., -(self.depth + 1) :, :]
        steps = c_window.shape[-2]
        prev = c_window[..., -1, :]
        out = [prev]
        for k in range(1, self.depth + 1):
            if k < steps:
                prev = self.logic_and(c_window[..., steps - 1 - k, :], prev)
            out.append(prev)
        return torch.stack(out)

    # ------------------------------------------------------------------ trajectories (Eq. 9-11)
    def _embed_trajectory(self, features: Tensor, actions: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Validates inputs; returns ``v [..., T, d]``, ``m [..., T-1, d]``, ``c [..., T-1, d]``."""
        self._check_trajectory(features, actions)
        steps = features.shape[-2]
        v = self.state_embedding(features)
        head = features[..., : steps - 1, :]
        m = self.action_embedding(
            torch.cat([head, actions[..., : steps - 1, :].to(features.dtype)], dim=-1)
        )
        return v, m, self.logic_and(v[..., : steps - 1, :], m)

    def implications(self, features: Tensor, actions: Tensor) -> Tensor:
        """``φ^k_t = IMPLY(chain^k_t, E_s(features_{t+1}))`` (Eq. 10), ``[depth+1, ..., T-1, d]``.

        Args:
            features: ``[..., T, F]``.
            actions: ``[..., T, A]`` or ``[..., T-1, A]``; ``actions[..., t, :]`` is taken at
                ``features[..., t, :]`` and leads to ``features[..., t+1, :]``.
        """
        v, _, c = self._embed_trajectory(features, actions)
        blocks = self._blocks(c, self.depth)
        layout = _Layout(c.shape[-2], len(blocks), self.depth, c.device)
        phi = self._imply_gathered(torch.cat(blocks, -2), v[..., 1:, :], layout.time)
        full = phi.index_select(-2, layout.every_depth)  # duplicates gathered, not recomputed
        return full.unflatten(-2, (self.depth + 1, c.shape[-2])).movedim(-3, 0)

    def consistency(self, features: Tensor, actions: Tensor, *, depth: int | None = None) -> Tensor:
        """Logical consistency ``C(φ) = Sim(φ^depth_t, T)`` per transition, ``[..., T-1]``.

        Args:
            features: ``[..., T, F]``.
            actions: ``[..., T, A]`` or ``[..., T-1, A]``.
            depth: chain depth (any ``>= 0``); ``None`` uses :attr:`depth`.
        """
        return self.sim(self.implication(features, actions, depth=depth), self.true_vector)

    def _imply_gathered(self, x: Tensor, y: Tensor, index: Tensor) -> Tensor:
        """``IMPLY(x, y.index_select(-2, index))`` without materialising the gathered ``y``."""
        return self.or_op(self.not_op(x), y, index)

    def implication(self, features: Tensor, actions: Tensor, *, depth: int | None = None) -> Tensor:
        """Deepest implication ``φ^depth_t`` per transition (Eq. 10), ``[..., T-1, d]``.

        :meth:`consistency` is ``Sim(φ, T)`` of it and :meth:`conjoin` folds it into the global
        chain, so callers needing both compute it once.
        """
        depth = self.depth if depth is None else depth
        if depth < 0:
            raise ValueError(f"depth must be >= 0, got {depth}")
        v, _, c = self._embed_trajectory(features, actions)
        return self.logic_imply(self._deepest(self._blocks(c, depth)), v[..., 1:, :])

    def conjoin(self, x: Tensor, *, normalize: bool = False) -> Tensor:
        """``x_0 ∧ … ∧ x_{n-1}`` over dim ``-2`` as a balanced pairwise fold, ``[..., d]``.

        ``ceil(log2(n))`` batched AND calls; the last element of an odd-length level is carried
        up unchanged.

        Args:
            x: ``[..., n, d]`` logic vectors.
            normalize: scale the operands of every level to unit norm. The cross term makes an
                AND's norm grow with the product of its operands' norms, so an unnormalised fold
                squares norms at every level and overflows for long sequences of vectors of norm
                above a few; truth is read from directions (``Sim`` is a cosine), which this
                keeps.
        """
        self._check_dim(x, self.logic_dim, "x")
        while x.shape[-2] > 1:
            length = x.shape[-2]
            if normalize:
                x = x / x.norm(dim=-1, keepdim=True).clamp_min(1e-8)
            pairs = self.logic_and(x[..., 0 : length - 1 : 2, :], x[..., 1:length:2, :])
            x = (
                torch.cat([pairs, x[..., length - 1 :, :].to(pairs.dtype)], -2)
                if length % 2
                else pairs
            )
        return x[..., 0, :]

    def global_chain(self, features: Tensor, actions: Tensor) -> Tensor:
        """Diagnostic of Eq. 11: ``Sim(φ_0 ∧ … ∧ φ_{T-2}, T)`` at the deepest depth, ``[...]``.

        The conjunction is :meth:`conjoin` with ``normalize=True`` (finite for any ``T``).
        """
        phi = self.implication(features, actions)
        return self.sim(self.conjoin(phi, normalize=True), self.true_vector)

    # ------------------------------------------------------------------ regularisers (§3)
    def regularisers(self, vectors: Tensor) -> dict[str, Tensor]:
        """Logic regularisers r1–r14 of DESIGN §3, each averaged over the set ``W``.

        Args:
            vectors: the set ``W`` as ``[..., d]`` (flattened to ``[N, d]``).

        Returns:
            ``{"r1": ..., ..., "r14": ...}``, float32 scalars carrying gradients.
        """
        self._check_dim(vectors, self.logic_dim, "vectors")
        w = vectors.reshape(-1, self.logic_dim)
        n = w.shape[0]
        t = self.true_vector.expand(1, -1)
        negated = self.logic_not(torch.cat([w, t]))
        not_w, f = negated[:n], negated[n:]
        not_not_w = self.logic_not(not_w)
        tt, ff = t.expand(n, -1), f.expand(n, -1)
        ands = self.logic_and(torch.cat([w, w, w, w]), torch.cat([tt, ff, w, not_w])).unflatten(
            0, (4, n)
        )
        # OR(w, F), OR(w, T), OR(w, w), OR(w, ¬w), then IMPLY(w, ·) = OR(¬w, ·) for T, F, w, ¬w
        ors = self.logic_or(
            torch.cat([w, w, w, w, not_w, not_w, not_w, not_w]),
            torch.cat([ff, tt, w, not_w, tt, ff, w, not_w]),
        ).unflatten(0, (8, n))
        sim = self.sim
        r = {
            "r1": sim(negated, torch.cat([w, t])).mean(),
            "r2": 1 - sim(not_not_w, w).mean(),
            "r3": 1 - sim(ands[0], w).mean(),
            "r4": 1 - sim(ands[1], f).mean(),
            "r5": 1 - sim(ands[2], w).mean(),
            "r6": 1 - sim(ands[3], f).mean(),
            "r7": 1 - sim(ors[0], w).mean(),
            "r8": 1 - sim(ors[1], t).mean(),
            "r9": 1 - sim(ors[2], w).mean(),
            "r10": 1 - sim(ors[3], t).mean(),
            "r11": 1 - sim(ors[4], t).mean(),
            "r12": 1 - sim(ors[5], not_w).mean(),
            "r13": 1 - sim(ors[6], t).mean(),
            "r14": 1 - sim(ors[7], not_w).mean(),
        }
        return r

    def _regulariser_set(self, groups: list[Tensor]) -> Tensor:
        """Stratified subsample of ``W``: up to ``reg_samples // len(groups)`` vectors per group."""
        flat = [g.reshape(-1, self.logic_dim) for g in groups]
        if sum(g.shape[0] for g in flat) <= self.reg_samples:
            return torch.cat(flat)
        quota = self.reg_samples // len(flat)
        picked = []
        for i, g in enumerate(flat):
            q = quota + (self.reg_samples % len(flat) if i == len(flat) - 1 else 0)
            if g.shape[0] > q:
                g = g[torch.randperm(g.shape[0], device=g.device)[:q]]
            picked.append(g)
        dtype = picked[0].dtype
        return torch.cat([g.to(dtype) for g in picked])

    # ------------------------------------------------------------------ System 2 loss (Eq. 12-14)
    def logic_loss(
        self, features: Tensor, actions: Tensor, *, negatives: int | None = None
    ) -> dict[str, Tensor]:
        """The logic loss alone (Eq. 12, with negatives if set), without the regularisers.

        One embedding and one chain fold give the loss and the consistency, without the
        regularisers' operator calls: this is the term the imagination feedback of Algorithm 1
        backpropagates into System 1.

        Args:
            features: ``[..., T, F]`` (T >= 2).
            actions: ``[..., T, A]`` or ``[..., T-1, A]``.
            negatives: mismatched next states per step; ``None`` uses :attr:`negatives`, ``0``
                gives Eq. 12 alone.

        Returns:
            Differentiable ``loss_logic``; detached ``consistency`` (mean ``C(φ^depth_t)``) and,
            with negatives, ``logic_negatives``.
        """
        v, _, c = self._embed_trajectory(features, actions)
        fold = self._logic_fold(v, c, self.negatives if negatives is None else negatives)
        out = {"loss_logic": fold.loss_logic, "consistency": fold.consistency}
        if fold.negatives is not None:
            out["logic_negatives"] = fold.negatives
        return out

    def _logic_fold(self, v: Tensor, c: Tensor, negatives: int) -> _LogicFold:
        """Eq. 12 over the chain of ``c`` with next states ``v[..., 1:, :]``."""
        steps, depth = c.shape[-2], self.depth
        v_next = v[..., 1:, :]
        units = unit_vectors(torch.stack([self.true_vector, self.false_vector]))
        # IMPLY once per distinct (depth, t), weighted by its multiplicity: block j right after
        # the AND that makes it (still in cache), against the next states at t >= j (the same
        # shape, nothing gathered); the bilinear cross in one call over all blocks with the next
        # states gathered, so that K·y is computed once per next state
        per_block = self.sum_depths and self.cross_type != "bilinear"
        blocks, implies, cosines = [], [], []
        for block in self._iter_blocks(c, depth):
            if per_block:
                implies.append((self.logic_not(block), len(blocks), None))
                cosines.append(self._imply_cosines(*implies[-1], v_next, units))
            blocks.append(block)
        layout = _Layout(steps, len(blocks), depth, c.device)
        packed = torch.cat(blocks, -2)  # every distinct conjunction once, [..., P, d]
        weights = layout.weights if self.sum_depths else None
        if not per_block:
            x, index = (packed, layout.time) if self.sum_depths else (self._deepest(blocks), None)
            implies = [(self.logic_not(x), 0, index)]
            cosines = [self._imply_cosines(*implies[0], v_next, units)]
        cos_t, cos_f = torch.cat(cosines, -2).unbind(-1)
        s_t = torch.sigmoid(self.kappa * cos_t)
        per_entry = (1 - s_t) + torch.sigmoid(self.kappa * cos_f)
        loss_logic = layout.weighted_mean(per_entry, weights)
        negative_term = None
        pool = v_next.shape[-2] if self.negatives_from == "trajectory" else v_next[..., 0].numel()
        if negatives > 0 and pool >= 2:
            wrong = self._mismatched(v_next, negatives)  # [negatives, ..., T-1, d]
            cos_neg = torch.cat(
                [self._imply_cosines(*imply, wrong, units[:1]) for imply in implies], -2
            )[..., 0]
            logsig = nn.functional.logsigmoid
            bce = -logsig(self.kappa * cos_t) - logsig(-self.kappa * cos_neg).mean(0)
            negative_term = layout.weighted_mean(bce, weights)
            loss_logic = loss_logic + negative_term
            negative_term = negative_term.detach()
        deepest = s_t if weights is None else s_t.index_select(-1, layout.deepest)
        return _LogicFold(
            loss_logic, negative_term, deepest.detach().mean(), per_entry, packed, layout, weights
        )

    def loss(self, features: Tensor, actions: Tensor) -> dict[str, Tensor]:
        """System 2 loss ``L_S2`` (Eq. 14) with every term and diagnostic.

        ``L_log^k = mean_t (1 - Sim(φ^k_t, T)) + Sim(φ^k_t, F)`` (Eq. 12, sign-corrected);
        ``loss_logic = sum_k L_log^k`` over ``k = 0..depth`` (or the deepest only); with
        ``negatives > 0`` a BCE term ``-log Sim(φ, T) - log(1 - Sim(φ_neg, T))`` (each class
        averaged) on ``negatives`` mismatched next states per step (see :meth:`_mismatched`)
        is added, summed over the same depths. ``W`` is a stratified
        subsample (``reg_samples`` in thirds) of the state embeddings ``v_t`` (next states
        included), the action embeddings ``m_t`` and the distinct chain conjunctions
        ``chain^k_t``, ``t >= k`` (for ``t < k`` the chain has stopped growing and repeats).
        ``l2`` is the mean squared norm of the ``v`` and ``m`` vectors (Eq. 13; weight decay on
        the parameters belongs to the optimiser).

        The sum over depths evaluates IMPLY once per distinct ``(k, t)`` and weights each by the
        number of depths it stands for (about 3/4 of the grid at T 64, depth 30; half when
        ``T ≈ depth``).

        Args:
            features: ``[..., T, F]`` (T >= 2).
            actions: ``[..., T, A]`` or ``[..., T-1, A]``.

        Returns:
            Differentiable ``loss_logic``, ``loss_logic_reg``, ``loss_s2``; detached metrics
            ``l2``, ``r1``..``r14``, ``logic_depth_0``..``logic_depth_{depth}``, ``consistency``
            and, with negatives, ``logic_negatives``.
        """
        v, m, c = self._embed_trajectory(features, actions)
        fold = self._logic_fold(v, c, self.negatives)
        out: dict[str, Tensor] = {}
        if fold.negatives is not None:
            out["logic_negatives"] = fold.negatives
        regs = self.regularisers(self._regulariser_set([v, m, fold.packed]))
        l_reg = torch.stack(list(regs.values())).mean()
        flat = torch.cat([v.reshape(-1, self.logic_dim), m.reshape(-1, self.logic_dim)])
        l2 = flat.float().square().sum(-1).mean()
        loss_reg = self.beta_reg * l_reg + self.beta_l2 * l2
        out.update(
            loss_logic=fold.loss_logic, loss_logic_reg=loss_reg, loss_s2=fold.loss_logic + loss_reg
        )
        out["l2"] = l2.detach()
        out.update({k: r.detach() for k, r in regs.items()})
        out["consistency"] = fold.consistency
        layout = fold.layout
        if fold.weights is None:  # per-depth metrics still reported: forward only
            with torch.no_grad():
                phi = self._imply_gathered(fold.packed, v[..., 1:, :], layout.time)
                all_t = self.sim(phi, self.true_vector)
                per_entry_all = (1 - all_t) + self.sim(phi, self.false_vector)
        else:
            per_entry_all = fold.per_entry.detach()
        per_depth = self._repeat_last(layout.per_depth(per_entry_all), self.depth + 1)
        out.update({f"logic_depth_{k}": per_depth[k] for k in range(self.depth + 1)})
        return out

    def _imply_cosines(self, not_x, start: int, index, y: Tensor, units: Tensor) -> Tensor:
        """``cos(OR(not_x, y[..., start:, :] gathered at index), u)`` (Eq. 7, 10)."""
        return self._cosines(self.or_op(not_x, y[..., start:, :], index), units)

    @staticmethod
    def _cosines(x: Tensor, units: Tensor) -> Tensor:
        """``cos(x, u)`` for unit vectors ``units`` ``[n, d]`` at once, ``[..., n]``, in fp32."""
        with torch.autocast(x.device.type, enabled=False):
            x = x.to(torch.promote_types(x.dtype, torch.float32))
            return (x @ units.to(x.dtype).t()) / x.norm(dim=-1, keepdim=True).clamp_min(1e-8)

    def _mismatched(self, v_next: Tensor, negatives: int) -> Tensor:
        """``negatives`` mismatched next states per step, ``[negatives, ..., T-1, d]``.

        ``negatives_from="batch"``: random derangements over all (batch, time) positions.
        ``"trajectory"``: step ``t`` takes the next state of step ``(t + k) mod (T-1)`` of its
        own trajectory, ``k`` uniform in ``[1, T-2]`` per entry (``k = T-2`` is the current state
        itself: "nothing moved").
        """
        if self.negatives_from == "trajectory":
            steps = v_next.shape[-2]
            shift = torch.randint(1, steps, (negatives, *v_next.shape[:-1]), device=v_next.device)
            index = (torch.arange(steps, device=v_next.device) + shift) % steps
            index = index.unsqueeze(-1).expand(*index.shape, self.logic_dim)
            return v_next.expand(negatives, *v_next.shape).gather(-2, index)
        flat = v_next.reshape(-1, self.logic_dim)
        n = flat.shape[0]
        # p[i] -> p[i+1] is a single cycle, so no position keeps its own next state
        perm = torch.argsort(torch.rand(negatives, n, device=flat.device), dim=1)
        index = torch.empty_like(perm).scatter_(1, perm, perm.roll(-1, dims=1))
        return flat[index].reshape(negatives, *v_next.shape)

    # ------------------------------------------------------------------ interpretation (Fig. 3)
    @torch.no_grad()
    def interpret(self, features: Tensor, actions: Tensor) -> Tensor:
        """Strength of every past (state_i ∧ action_j) pair implying the last state (Fig. 3).

        With ``L = depth`` and the last ``L`` transitions before the final state ``s_{T-1}``
        (positions ``p = T-1-L .. T-2``), entry ``[j, i]`` is
        ``mean_batch Sim(IMPLY(AND(E_s(s_{p_i}), E_a(s_{p_j}, a_{p_j})), E_s(s_{T-1})), T)``:
        rows index past actions ``a_j``, columns past states ``s_i`` (the paper's layout, so
        ``imshow`` reproduces Fig. 3); the diagonal holds the actual compositions ``c_t``.
        Computed without gradients and in deterministic operator order.

        Args:
            features: ``[..., T, F]`` with ``T >= depth + 1``.
            actions: ``[..., T, A]`` or ``[..., T-1, A]``.

        Returns:
            float32 ``[depth, depth]`` in ``[sigmoid(-kappa), sigmoid(kappa)]``.
        """
        self._check_trajectory(features, actions)
        steps, size = features.shape[-2], self.depth
        if size < 1 or steps < size + 1:
            raise ValueError(
                f"interpret needs depth >= 1 and T >= depth + 1 = {size + 1}, got T={steps}"
            )
        with self.deterministic_order():
            window = features[..., steps - 1 - size : steps - 1, :]
            v = self.state_embedding(window)  # [..., L, d] states i
            m = self.action_embedding(
                torch.cat(
                    [window, actions[..., steps - 1 - size : steps - 1, :].to(window.dtype)], -1
                )
            )
            pairs = self.logic_and(v.unsqueeze(-3), m.unsqueeze(-2))  # [..., j, i, d]
            target = self.state_embedding(features[..., -1, :])[..., None, None, :]
            strength = self.sim(self.logic_imply(pairs, target), self.true_vector)
        return strength.reshape(-1, size, size).mean(0).float()

    # ------------------------------------------------------------------ validation
    @staticmethod
    def _check_dim(x: Tensor, size: int, name: str) -> None:
        if x.ndim < 1 or x.shape[-1] != size:
            raise ValueError(f"{name} must have last dim {size}, got shape {tuple(x.shape)}")

    def _check_trajectory(self, features: Tensor, actions: Tensor) -> None:
        self._check_dim(features, self.feature_dim, "features")
        self._check_dim(actions, self.action_dim, "actions")
        if features.ndim < 2 or features.shape[-2] < 2:
            raise ValueError(
                f"features must be [..., T, F] with T >= 2, got {tuple(features.shape)}"
            )
        steps = features.shape[-2]
        if actions.ndim != features.ndim or actions.shape[-2] not in (steps, steps - 1):
            raise ValueError(
                f"mismatched T: actions {tuple(actions.shape)} must be [..., T or T-1, A] for "
                f"features {tuple(features.shape)}"
            )
        if actions.shape[:-2] != features.shape[:-2]:
            raise ValueError(
                f"batch shapes differ: features {tuple(features.shape)}, "
                f"actions {tuple(actions.shape)}"
            )
        if self.check_finite and not (
            torch.isfinite(features).all() and torch.isfinite(actions).all()
        ):
            raise ValueError("features or actions contain non-finite values (nan or inf)")

    def extra_repr(self) -> str:
        return (
            f"feature_dim={self.feature_dim}, action_dim={self.action_dim}, d={self.logic_dim}, "
            f"depth={self.depth}, cross={self.cross_type!r}, kappa={self.kappa}, "
            f"negatives={self.negatives}, negatives_from={self.negatives_from!r}, "
            f"sum_depths={self.sum_depths}"
        )


class _LogicFold(NamedTuple):
    """What :meth:`LINN._logic_fold` computes, for :meth:`LINN.loss` and :meth:`LINN.logic_loss`."""

    loss_logic: Tensor
    negatives: Tensor | None
    consistency: Tensor
    per_entry: Tensor
    packed: Tensor
    layout: _Layout
    weights: Tensor | None


class _Layout:
    """Bookkeeping of the packed distinct chains ``cat(blocks)`` of :meth:`LINN._blocks`.

    Block ``j`` covers positions ``t = j .. T'-1`` (``T' = T-1`` transitions). Entry ``(j, t)``
    stands for every depth ``k`` with ``min(k, t) = j``: one depth if ``j < t``, and the
    ``depth - t + 1`` depths ``k >= t`` if ``j = t``.
    """

    def __init__(self, steps: int, n_blocks: int, depth: int, device):
        lengths = [steps - j for j in range(n_blocks)]
        offsets = [0]
        for length in lengths[:-1]:
            offsets.append(offsets[-1] + length)
        self.steps, self.lengths = steps, lengths
        self.offsets = torch.tensor(offsets, device=device)
        #: time index t of every packed entry
        self.time = torch.cat([torch.arange(j, steps, device=device) for j in range(n_blocks)])
        weights = torch.ones(self.time.shape[0], device=device)
        weights[self.offsets] = torch.tensor(
            [float(depth - j + 1) for j in range(n_blocks)], device=device
        )
        #: multiplicity of each entry in sum_k (the first entry of block j is chain^j_j)
        self.weights = weights
        k = torch.arange(depth + 1, device=device)[:, None]
        t = torch.arange(steps, device=device)[None, :]
        j = torch.minimum(k, t)
        #: packed index of chain^k_t for k = 0..depth, t = 0..T'-1, flattened row-major
        self.every_depth = (self.offsets[j] + t - j).reshape(-1)
        #: packed index of the deepest chain at every t
        self.deepest = self.every_depth[-steps:]

    def weighted_mean(self, values: Tensor, weights: Tensor | None) -> Tensor:
        """``sum_k mean_t`` over the packed entries (or a plain mean of a single depth)."""
        if weights is None:
            return values.mean()
        return (values * weights.to(values.dtype)).sum(-1).mean() / self.steps

    def per_depth(self, values: Tensor) -> Tensor:
        """``mean_t`` of each depth ``0..K`` from packed per-entry values ``[..., P]``."""
        values = values.reshape(-1, values.shape[-1]).float().mean(0)
        sums = torch.stack([b.sum() for b in values.split(self.lengths)])
        firsts = values[self.offsets]
        before = torch.cumsum(firsts, 0) - firsts  # sum of chain^t_t over t < k
        return (sums + before) / self.steps
