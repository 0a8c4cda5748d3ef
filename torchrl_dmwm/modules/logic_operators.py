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
        # Small start (bound 1/d): the operator begins close to its MLP part.
        self.weight = nn.Parameter(torch.empty(dim, dim, dim).uniform_(-1 / dim, 1 / dim))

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
        nn.init.uniform_(self.out.weight, -1 / math.sqrt(rank * dim), 1 / math.sqrt(rank * dim))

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
        """Negates ``x`` ``[..., d]``; the result has the MLP's compute dtype."""
        h = self.mlp(x)
        return x.to(h.dtype) + h


class BinaryOperator(nn.Module):
    """AND or OR: ``MLP(cat(x, y)) + cross(x, y)`` (Eq. 4–5, DESIGN §2).

    In training mode the two inputs are swapped at random per sample (the paper's "randomly
    disrupted" inputs, which teach order independence); in eval mode, or while
    :attr:`deterministic` is set, the order is kept.

    Two evaluation paths compute the same function. Operands of equal shape are concatenated
    (``joint``). Operands that broadcast, such as the chains of every depth ``[K, ..., d]``
    against the shared next state ``[..., d]`` in IMPLY, take the ``split`` path: the first MLP
    layer and the cross term are linear in each operand, so each operand is projected on its own
    (un-broadcast) shape and only the projections are broadcast, with the random swap applied to
    the hidden pre-activation. For the bilinear cross this precomputes ``K·y`` once for the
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
        if swap is not None:
            x, y = torch.where(swap, y, x), torch.where(swap, x, y)
        z = torch.cat([x, y], dim=-1)
        if not isinstance(self.cross, LowRankCross):
            out = self.mlp(z)
            return out if self.cross is None else out + self.cross(x, y).to(out.dtype)
        # one GEMM for the first layer and the low-rank projections: [W1; U 0; 0 V] [x; y]
        first, cross, d = self.mlp[0], self.cross, self.dim
        u, v = cross.left.weight, cross.right.weight
        weight = torch.cat([first.weight, F.pad(u, (0, d)), F.pad(v, (d, 0))])
        bias = F.pad(first.bias, (0, u.shape[0] + v.shape[0]))
        pre, left, right = F.linear(z, weight, bias).split(
            [self.hidden, u.shape[0], v.shape[0]], -1
        )
        out = self.mlp[2](self.mlp[1](pre))
        return out + cross.out(left * right).to(out.dtype)

    def _split(self, x: Tensor, y: Tensor, shape: torch.Size, swap, index=None) -> Tensor:
        first, d = self.mlp[0], self.dim
        weights = [first.weight[:, :d], first.weight[:, d:]]
        lowrank = isinstance(self.cross, LowRankCross)
        if lowrank:
            weights += [self.cross.left.weight, self.cross.right.weight]
        stacked = torch.cat(weights)  # [2h (+2r), d]: W_a, W_b (, U, V)
        sizes = [w.shape[0] for w in weights]
        # split (not slicing): its backward is one cat, not a zero-filled buffer per slice
        py = F.linear(y, stacked)
        if index is not None:
            py = py.index_select(-2, index)
        px, py = F.linear(x, stacked).split(sizes, -1), py.split(sizes, -1)

        def pick(when_swapped: Tensor, when_kept: Tensor) -> Tensor:
            return when_kept if swap is None else torch.where(swap, when_swapped, when_kept)

        # kept order (x, y) -> W_a x + W_b y; swapped (y, x) -> W_a y + W_b x
        pre = pick(py[0] + px[1], px[0] + py[1])
        out = self.mlp[2](self.mlp[1](pre + first.bias.to(pre.dtype)))
        if lowrank:  # U a * V b with (a, b) = (x, y) kept, (y, x) swapped
            out = out + self.cross.out(pick(py[2], px[2]) * pick(px[3], py[3])).to(out.dtype)
        elif self.cross is not None and index is not None:
            out = out + self._bilinear_gathered(x, y, index, shape, swap).to(out.dtype)
        elif self.cross is not None:
            out = out + self._bilinear_split(x, y, shape, swap).to(out.dtype)
        return out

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
