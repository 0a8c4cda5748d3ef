"""Neural logic operators of LINN-S2: NOT, AND / OR (with a cross term) and Sim.

Plain modules acting on logic vectors ``[..., d]``; :class:`~torchrl_dmwm.modules.logic.LINN`
assembles them. See DESIGN.md §2 for the decisions taken where the paper (Eq. 4–6) is ambiguous.

Dtype rule (also under ``torch.autocast``): an operator returns the dtype its networks compute in,
so under ``torch.autocast("cpu", torch.bfloat16)`` logic vectors are bf16; a similarity score is
computed in at least float32 (:func:`logic_similarity`), so scores and losses are float32.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn
from torch.nn import functional as F

__all__ = [
    "CROSS_VARIANTS",
    "BilinearCross",
    "LowRankCross",
    "NotOperator",
    "BinaryOperator",
    "unit_vectors",
    "logic_similarity",
]

#: accepted values of ``cross``
CROSS_VARIANTS = ("bilinear", "lowrank", "none")

_EPS = 1e-8


def unit_vectors(x: Tensor) -> Tensor:
    """Normalises ``x`` along its last dim in at least float32 (norm clamped at 1e-8)."""
    x = x.to(torch.promote_types(x.dtype, torch.float32))
    return x / x.norm(dim=-1, keepdim=True).clamp_min(_EPS)


def logic_similarity(x: Tensor, y: Tensor, kappa: float = 1.0) -> Tensor:
    """Logic similarity ``Sim(x, y) = sigmoid(kappa * cos(x, y))`` (paper §2.2, after Eq. 12).

    Args:
        x: logic vectors ``[..., d]``.
        y: logic vectors broadcastable against ``x``.
        kappa: sharpness; the score lies in ``[sigmoid(-kappa), sigmoid(kappa)]``.

    Returns:
        Scores of the broadcast leading shape, in at least float32.
    """
    cos = (unit_vectors(x) * unit_vectors(y)).sum(-1)
    return torch.sigmoid(kappa * cos)


def _mlp(in_features: int, hidden: int, out_features: int) -> nn.Sequential:
    """``W2 f(W1 x + b1) + b2`` with ReLU ``f``: the two-layer form of Eq. 3–6."""
    return nn.Sequential(nn.Linear(in_features, hidden), nn.ReLU(), nn.Linear(hidden, out_features))


class _PermuteRows(torch.autograd.Function):
    """``x.index_select(0, perm)`` for a permutation: the backward gathers with ``inverse``.

    (``index_select``'s own backward scatter-adds into a zero-filled buffer.)
    """

    @staticmethod
    def forward(ctx, x: Tensor, perm: Tensor, inverse: Tensor) -> Tensor:
        ctx.save_for_backward(perm, inverse)
        return x.index_select(0, perm)

    @staticmethod
    def backward(ctx, grad: Tensor):
        perm, inverse = ctx.saved_tensors
        return _PermuteRows.apply(grad, inverse, perm), None, None


class BilinearCross(nn.Module):
    """Full bilinear cross term ``out_k = sum_ij K_kij x_i y_j`` (d^3 weights).

    This is the paper's ``Conv2D(v ⊗ m, K)`` of Eq. 4–5 with a kernel spanning the d×d outer-product
    map (one output channel per logic dim). It is computed as the Kronecker (outer) product
    flattened to ``d*d`` times ``K`` viewed as ``[d, d*d]``: one matmul, which is faster on CPU than
    ``einsum`` or :func:`torch.nn.functional.bilinear`.

    Args:
        dim: logic vector size ``d``.
    """

    def __init__(self, dim: int):
        super().__init__()
        self.dim = dim
        self.weight = nn.Parameter(torch.empty(dim, dim, dim))
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """Small start (bound 1/d): the operator begins close to its MLP part."""
        nn.init.uniform_(self.weight, -1 / self.dim, 1 / self.dim)

    def forward(self, x: Tensor, y: Tensor) -> Tensor:
        """Cross term of two broadcast-compatible ``[..., d]`` tensors."""
        outer = (x.unsqueeze(-1) * y.unsqueeze(-2)).flatten(-2)
        return outer @ self.weight.view(self.dim, self.dim * self.dim).t().to(outer.dtype)


class LowRankCross(nn.Module):
    """Rank-``r`` factorisation of the bilinear cross term: ``K_kij = sum_r P_kr U_ri V_rj``.

    ``out = P((U x) ⊙ (V y))``: ``3 d r`` weights and ``O(d r)`` work per vector instead of ``d^3``.

    Args:
        dim: logic vector size ``d``.
        rank: factorisation rank ``r``.
    """

    def __init__(self, dim: int, rank: int):
        super().__init__()
        if rank < 1:
            raise ValueError(f"cross_rank must be >= 1, got {rank}")
        self.left = nn.Linear(dim, rank, bias=False)
        self.right = nn.Linear(dim, rank, bias=False)
        self.out = nn.Linear(rank, dim, bias=False)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """``P`` small (bound ``1/sqrt(r d)``); ``U`` and ``V`` keep ``nn.Linear``'s init.

        Call it after ``self.out.reset_parameters()`` when resetting the whole module tree.
        """
        bound = 1 / math.sqrt(self.out.in_features * self.out.out_features)
        nn.init.uniform_(self.out.weight, -bound, bound)

    def forward(self, x: Tensor, y: Tensor) -> Tensor:
        """Cross term of two broadcast-compatible ``[..., d]`` tensors."""
        return self.out(self.left(x) * self.right(y))


class NotOperator(nn.Module):
    """Residual negation ``NOT(v) = v + W2 f(W1 v + b1) + b2`` (Eq. 6).

    Args:
        dim: logic vector size ``d``.
        hidden: hidden width of the MLP.
    """

    def __init__(self, dim: int, hidden: int):
        super().__init__()
        self.mlp = _mlp(dim, hidden, dim)

    def forward(self, x: Tensor) -> Tensor:
        """Negates ``x`` ``[..., d]``; the result has the MLP's compute dtype.

        The ReLU runs in place and the second layer accumulates onto the residual (one GEMM
        into ``x``, then the bias), so no ``[..., d]`` temporary is allocated beyond the hidden
        layer and the result.
        """
        first, second = self.mlp[0], self.mlp[2]
        flat = x.reshape(-1, x.shape[-1])  # 2-D: the GEMM outputs are not views (in place)
        hidden = F.relu(first(flat), inplace=True)
        out = torch.addmm(flat.to(hidden.dtype), hidden, second.weight.to(hidden.dtype).t())
        return out.add_(second.bias.to(out.dtype)).view(x.shape)


class BinaryOperator(nn.Module):
    """AND or OR: ``MLP(cat(x, y)) + cross(x, y)`` (Eq. 4–5, DESIGN §2).

    In training mode the two inputs are swapped at random per sample (the paper's "randomly
    disrupted" inputs, which teach order independence); in eval mode, or while
    :attr:`deterministic` is set, the order is kept.

    Two evaluation paths compute the same function. Operands of equal shape are concatenated
    (``joint``; a random swap gathers ``[x; y]`` or ``[y; x]`` per entry). Operands that
    broadcast, such as the chains of every depth against the shared next state in IMPLY, take
    the ``split`` path: the first MLP layer and the low-rank factors are linear in each operand
    (``W1 [a; b] = W_a a + W_b b``), so ``y`` is projected on its own (un-broadcast) shape, and
    under a random swap both operands are projected through both slots and each entry picks
    its pair (``where``). For the bilinear cross this precomputes ``K·y`` once for the
    smaller operand (``d^3`` per shared vector, then ``d^2`` per broadcast element instead of
    ``d^3``).

    Args:
        dim: logic vector size ``d``.
        hidden: hidden width of the MLP (``W1 ∈ R^{hidden×2d}``).
        cross: ``"bilinear"`` (:class:`BilinearCross`), ``"lowrank"`` (:class:`LowRankCross`)
            or ``"none"``.
        cross_rank: rank of the ``"lowrank"`` variant.
    """

    def __init__(self, dim: int, hidden: int, cross: str, cross_rank: int):
        super().__init__()
        if cross not in CROSS_VARIANTS:
            raise ValueError(f"cross must be one of {CROSS_VARIANTS}, got {cross!r}")
        self.dim, self.hidden = dim, hidden
        self.mlp = _mlp(2 * dim, hidden, dim)
        if cross == "bilinear":
            self.cross = BilinearCross(dim)
        elif cross == "lowrank":
            self.cross = LowRankCross(dim, cross_rank)
        else:
            self.cross = None
        self.deterministic = False

    def forward(self, x: Tensor, y: Tensor, index: Tensor | None = None) -> Tensor:
        """Applies the operator to broadcast-compatible ``[..., d]`` tensors.

        With ``index`` (``[P]`` positions along ``y``'s dim -2), computes
        ``OP(x, y.index_select(-2, index))`` for ``x`` ``[..., P, d]`` without materialising the
        gathered ``y``: its projections (and, for the bilinear cross, ``K·y``) are computed once
        per position of ``y``.
        """
        if index is not None:
            shape = torch.broadcast_shapes(x.shape, y.shape[:-2] + (index.shape[0], y.shape[-1]))
        else:
            shape = torch.broadcast_shapes(x.shape, y.shape)
        swap = None
        if self.training and not self.deterministic:
            swap = torch.rand(shape[:-1] + (1,), device=x.device) < 0.5
        if index is None and x.shape == y.shape:
            return self._joint(x, y, swap)
        return self._split(x, y, shape, swap, index)

    def _joint(self, x: Tensor, y: Tensor, swap: Tensor | None) -> Tensor:
        d, lead = self.dim, x.shape[:-1]
        # z is 2-D, so that the GEMM outputs are not views (their ReLU runs in place)
        if swap is None:
            z = torch.cat([x, y], dim=-1).view(-1, 2 * d)
        else:  # [x; y] or [y; x] per entry: one gather from the stacked pairs (where is slower)
            pairs = torch.stack([x, y], -2).view(-1, d)
            rows = torch.arange(pairs.shape[0], device=x.device).view(-1, 2)
            rows = (rows + swap.reshape(-1, 1) * rows.new_tensor([1, -1])).view(-1)
            z = _PermuteRows.apply(pairs, rows, rows).view(-1, 2 * d)
        pre = self.mlp[0](z)
        if isinstance(self.cross, LowRankCross):  # U a, V b as one GEMM: [U 0; 0 V] [a; b]
            u, v = self.cross.left.weight, self.cross.right.weight
            low = F.linear(z, torch.cat([F.pad(u, (0, d)), F.pad(v, (d, 0))]))
            left, right = low.split(u.shape[0], -1)
            return self._head(pre, left * right).view(lead + (d,))
        out = self._head(pre, None)
        if self.cross is not None:
            a, b = z.view(-1, 2, d).unbind(1)
            out = out + self.cross(a, b).to(out.dtype)
        return out.view(lead + (d,))

    def _head(self, pre: Tensor, low_rank: Tensor | None) -> Tensor:
        """``W2 f(pre) + b2 (+ P low_rank)`` (Eq. 4-5 after the first layer), ``[..., d]``.

        ``pre`` is a fresh first-layer output, so the ReLU runs in place; with the low-rank
        cross term the second layer is one GEMM accumulated into ``P (U a ⊙ V b) + b2``.
        """
        second = self.mlp[2]
        hidden = F.relu(pre, inplace=True)
        if low_rank is None:
            return second(hidden)
        flat = hidden.reshape(-1, self.hidden)
        out = F.linear(low_rank.reshape(flat.shape[0], -1), self.cross.out.weight, second.bias)
        out = out.addmm_(flat, second.weight.to(out.dtype).t())
        return out.view(hidden.shape[:-1] + (self.dim,))

    def _head_of(self, px: Tensor, py: Tensor) -> Tensor:
        """:meth:`_head` of the per-operand projections ``px`` (first slot), ``py`` (second)."""
        if not isinstance(self.cross, LowRankCross):
            return self._head(px + py, None)
        # split (not slicing): its backward is one cat, not a zero-filled buffer per slice
        sizes = [self.hidden, self.cross.left.weight.shape[0]]
        (px, px_low), (py, py_low) = px.split(sizes, -1), py.split(sizes, -1)
        return self._head(px + py, px_low * py_low)

    def _slot_weights(self) -> tuple[Tensor, Tensor, Tensor]:
        """Per-operand projections ``[W_a; U]``, ``[W_b; V]`` and the bias ``[b1; 0]``.

        ``W1 [a; b] + b1 = W_a a + W_b b + b1`` and the low-rank factors ``U a``, ``V b`` are
        linear in each operand; the first slot takes ``W_a`` (and ``U``), the second ``W_b``
        (and ``V``). The bias is zero-padded over the low-rank factors; in the deterministic
        order it rides on the second slot's projections.
        """
        first, d = self.mlp[0], self.dim
        slot_a, slot_b, bias = first.weight[:, :d], first.weight[:, d:], first.bias
        if isinstance(self.cross, LowRankCross):
            slot_a = torch.cat([slot_a, self.cross.left.weight])
            slot_b = torch.cat([slot_b, self.cross.right.weight])
            bias = F.pad(bias, (0, self.cross.left.weight.shape[0]))
        return slot_a, slot_b, bias

    def _split(self, x: Tensor, y: Tensor, shape: torch.Size, swap, index=None) -> Tensor:
        slot_a, slot_b, bias = self._slot_weights()
        if swap is None:
            py = F.linear(y, slot_b, bias)
            py = py if index is None else py.index_select(-2, index)
            out = self._head_of(F.linear(x, slot_a), py)
        else:
            out = self._swapped(x, y, swap, index, slot_a, slot_b, bias)
        if not isinstance(self.cross, BilinearCross):
            return out
        if index is not None:
            return out + self._bilinear_gathered(x, y, index, shape, swap).to(out.dtype)
        return out + self._bilinear_split(x, y, shape, swap).to(out.dtype)

    def _swapped(self, x, y, swap, index, slot_a, slot_b, bias) -> Tensor:
        """The MLP (and low-rank) part with a random order per entry: ``where`` over both slots.

        Each operand is projected through both slots in one GEMM (on its own, un-broadcast
        shape); each entry then takes its first slot from ``x`` or ``y`` and its second from
        the other. Exactly one of the two comes from ``y``, so the bias rides on both of
        ``y``'s projections. Sorting the entries by order instead, so that each operand is
        projected through one slot only, saves the FLOPs and spends them on gathers: LINN's
        loss with random swaps took 1.46x / 1.42x its deterministic time sorted, 1.44x / 1.39x
        this way (B 16, T 50, α 10 / B 50, T 64, α 30; one thread, CPU time, sixteenth session).
        """
        k = slot_a.shape[0]
        both = torch.cat([slot_a, slot_b])
        px = F.linear(x, both)
        py = F.linear(y, both, torch.cat([bias, bias]))
        if index is not None:
            py = py.index_select(-2, index)
        (x_first, x_second), (y_first, y_second) = px.split(k, -1), py.split(k, -1)
        first = torch.where(swap, y_first, x_first)
        second = torch.where(swap, x_second, y_second)
        return self._head_of(first, second)

    def _bilinear_matrices(self, flat: Tensor) -> tuple[Tensor, Tensor]:
        """``K·s`` for ``s`` ``[m, d]`` in the first and in the second slot: two ``[m, d, d]``."""
        d, weight = self.dim, self.cross.weight.to(flat.dtype)
        # K(s, b)[k] = sum_j (sum_i K_kij s_i) b_j ;  K(b, s)[k] = sum_i (sum_j K_kij s_j) b_i
        as_first = (flat @ weight.permute(1, 0, 2).reshape(d, d * d)).view(-1, d, d)
        as_second = (flat @ weight.permute(2, 0, 1).reshape(d, d * d)).view(-1, d, d)
        return as_first, as_second

    def _bilinear_gathered(self, x, y, index, shape, swap) -> Tensor:
        """``K(x_e, y_{index[e]})``, or ``K(y_{index[e]}, x_e)`` where swapped.

        ``x`` is scattered into a zero-padded ``[position of y, slot]`` grid, so that one bmm
        with the precomputed ``K·y`` per position of ``y`` covers all of its entries.
        """
        d, n, entries = self.dim, y.shape[-2], index.shape[0]
        counts = torch.bincount(index, minlength=n)
        width = int(counts.max())
        order = torch.argsort(index, stable=True)
        starts = torch.cumsum(counts, 0) - counts
        slot = torch.empty_like(index)
        slot[order] = torch.arange(entries, device=index.device) - starts[index[order]]
        padded_at = index * width + slot  # [P] position of entry e in the [n * width] grid
        lead = shape[:-2]
        xs = x.expand(*lead, entries, d).reshape(-1, entries, d)
        ys = y.expand(*lead, n, d).reshape(-1, n, d)
        grid = xs.new_zeros(xs.shape[0], n * width, d).index_copy(1, padded_at, xs)
        wide = grid.view(-1, width, d).transpose(1, 2)  # [M n, d, width]
        as_first, as_second = self._bilinear_matrices(ys.reshape(-1, d))

        def apply(matrices: Tensor) -> Tensor:
            out = torch.bmm(matrices, wide.to(matrices.dtype)).transpose(1, 2)
            return out.reshape(-1, n * width, d).index_select(1, padded_at).reshape(shape)

        # y sits in the second slot when kept, in the first when swapped
        out = apply(as_second)
        return out if swap is None else torch.where(swap, apply(as_first), out)

    def _bilinear_split(self, x: Tensor, y: Tensor, shape: torch.Size, swap) -> Tensor:
        """``K(x, y)`` (or ``K(y, x)`` where swapped) with ``K·s`` precomputed for the smaller s."""
        d = self.dim
        small_is_y = y.numel() <= x.numel()
        small, big = (y, x) if small_is_y else (x, y)
        core = small
        while core.ndim > 1 and core.shape[0] == 1:
            core = core.squeeze(0)
        suffix = shape[len(shape) - core.ndim :]
        if big.shape != shape or core.shape != suffix:  # general broadcasting: materialise
            x, y = x.expand(shape), y.expand(shape)
            if swap is not None:
                x, y = torch.where(swap, y, x), torch.where(swap, x, y)
            return self.cross(x, y)
        m = core[..., 0].numel()
        as_first, as_second = self._bilinear_matrices(core.reshape(m, d))
        wide = big.reshape(-1, m, d).permute(1, 2, 0)  # [m, d, E]

        def apply(matrices: Tensor) -> Tensor:
            return torch.bmm(matrices, wide.to(matrices.dtype)).permute(2, 0, 1).reshape(shape)

        # small operand in the second slot when kept (it is y), in the first when swapped
        kept, swapped = (as_second, as_first) if small_is_y else (as_first, as_second)
        out = apply(kept)
        return out if swap is None else torch.where(swap, apply(swapped), out)
