"""Tests of LINN-S2 (torchrl_dmwm.modules.logic): operators, chain, regularisers, loss, learning."""

from __future__ import annotations

import math

import pytest
import torch

from benchmarks.bench_linn import synthetic_system  # the benchmark's system: one definition
from torchrl_dmwm.evaluation.metrics import auc
from torchrl_dmwm.modules.logic import LINN

F_DIM, A_DIM, D = 6, 2, 8
CROSSES = ("lowrank", "bilinear", "none")


@pytest.fixture(autouse=True)
def _one_thread():
    """Tiny sizes run faster on one thread, and do not spin against other processes' load."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def make_linn(**kwargs) -> LINN:
    sizes = dict(logic_dim=D, embed_hidden=16, op_hidden=8, depth=3)
    sizes.update(kwargs)
    return LINN(F_DIM, A_DIM, **sizes)


# --------------------------------------------------------------------------- references
def reference_chain(linn: LINN, c: torch.Tensor) -> torch.Tensor:
    """The authors' style: a loop over t and k (eval mode), [depth+1, ..., T, d]."""
    steps = c.shape[-2]
    out = torch.empty(linn.depth + 1, *c.shape)
    for t in range(steps):
        chain = c[..., t, :]
        out[0, ..., t, :] = chain
        for k in range(1, linn.depth + 1):
            if t - k >= 0:
                chain = linn.logic_and(c[..., t - k, :], chain)
            out[k, ..., t, :] = chain
    return out


def reference_implications(linn: LINN, features, actions) -> torch.Tensor:
    steps = features.shape[-2]
    c = torch.stack(
        [linn.compose(features[..., t, :], actions[..., t, :]) for t in range(steps - 1)], -2
    )
    chains = reference_chain(linn, c)
    phi = torch.empty_like(chains)
    for t in range(steps - 1):
        v_next = linn.embed_state(features[..., t + 1, :])
        for k in range(linn.depth + 1):
            phi[k, ..., t, :] = linn.logic_imply(chains[k, ..., t, :], v_next)
    return phi


# --------------------------------------------------------------------------- operators
@pytest.mark.parametrize("cross", CROSSES)
def test_operator_shapes_and_dtypes(cross):
    linn = make_linn(cross=cross)
    x, y = torch.randn(3, 5, D), torch.randn(3, 5, D)
    for out in (
        linn.logic_not(x),
        linn.logic_and(x, y),
        linn.logic_or(x, y),
        linn.logic_imply(x, y),
    ):
        assert out.shape == (3, 5, D) and out.dtype == torch.float32
    assert linn.logic_and(x, linn.true_vector).shape == (3, 5, D)  # broadcasting
    assert linn.sim(x, y).shape == (3, 5) and linn.sim(x, y).dtype == torch.float32
    assert linn.embed_state(torch.randn(4, 7, F_DIM)).shape == (4, 7, D)
    assert linn.embed_action(torch.randn(4, F_DIM), torch.randn(4, A_DIM)).shape == (4, D)
    assert linn.compose(torch.randn(2, 4, F_DIM), torch.randn(2, 4, A_DIM)).shape == (2, 4, D)
    with torch.autocast("cpu", torch.bfloat16):
        for out in (linn.logic_not(x), linn.logic_and(x, y), linn.logic_imply(x, y)):
            assert out.dtype == torch.bfloat16
        assert linn.sim(linn.logic_not(x), y).dtype == torch.float32
        assert linn.false_vector.dtype == torch.bfloat16


@pytest.mark.parametrize("cross", CROSSES)
def test_imply_is_or_of_not(cross):
    linn = make_linn(cross=cross).eval()
    x, y = torch.randn(10, D), torch.randn(10, D)
    torch.testing.assert_close(linn.logic_imply(x, y), linn.logic_or(linn.logic_not(x), y))


def test_random_swap_in_training_only():
    linn = make_linn(cross="bilinear").eval()
    x, y = torch.randn(200, D), torch.randn(200, D)
    xy, yx = linn.logic_and(x, y), linn.logic_and(y, x)
    linn.train()
    out = linn.logic_and(x, y)
    kept = torch.isclose(out, xy, atol=1e-6).all(-1)
    swapped = torch.isclose(out, yx, atol=1e-6).all(-1)
    assert bool((kept | swapped).all()) and 50 < int(swapped.sum()) < 150
    with linn.deterministic_order():
        torch.testing.assert_close(linn.logic_and(x, y), xy)
    assert not linn.and_op.deterministic


def test_input_swap_off_keeps_the_order_in_training():
    # input_swap=False: AND / OR in training mode compute what eval mode does, and the training
    # loss is the same on every call (with the swap it is not: test_random_swap_in_training_only).
    linn = make_linn(cross="lowrank", input_swap=False).eval()
    x, y = torch.randn(200, D), torch.randn(200, D)
    x_and_y, x_or_y = linn.logic_and(x, y), linn.logic_or(x, y)
    linn.train()
    torch.testing.assert_close(linn.logic_and(x, y), x_and_y)
    torch.testing.assert_close(linn.logic_or(x, y), x_or_y)
    features, actions = torch.randn(4, 6, F_DIM), torch.rand(4, 5, A_DIM)
    torch.testing.assert_close(
        linn.loss(features, actions)["loss_logic"], linn.loss(features, actions)["loss_logic"]
    )
    with linn.deterministic_order():
        pass
    assert linn.and_op.deterministic and linn.or_op.deterministic


@pytest.mark.parametrize("cross", CROSSES)
@pytest.mark.parametrize(
    ("x_shape", "y_shape", "index"),
    [
        ((5, 3, 4, D), (3, 4, D), None),  # chains of every depth against a shared next state
        ((3, 4, D), (5, 3, 4, D), None),
        ((2, 1, 3, D), (5, 3, D), None),  # general broadcasting
        ((3, 10, D), (3, 4, D), [0, 1, 2, 3, 1, 2, 3, 2, 3, 3]),  # gathered (packed chains)
        ((3, 10, D), (2, 3, 4, D), [3, 3, 0, 1, 2, 0, 0, 1, 2, 3]),
    ],
)
def test_operator_paths_agree(cross, x_shape, y_shape, index):
    # The split / gathered evaluation paths equal the plain concatenation on materialised inputs,
    # and in training every output is the kept or the swapped order.
    op = make_linn(cross=cross).and_op.eval()
    x, y = torch.randn(x_shape), torch.randn(y_shape)
    index = None if index is None else torch.tensor(index)
    target = y if index is None else y.index_select(-2, index)
    shape = torch.broadcast_shapes(x.shape, target.shape)
    kept = op._joint(x.expand(shape), target.expand(shape), None)
    swapped = op._joint(target.expand(shape), x.expand(shape), None)
    torch.testing.assert_close(op(x, y, index), kept, atol=1e-5, rtol=1e-5)
    out = op.train()(x, y, index)
    is_kept = torch.isclose(out, kept, atol=1e-5).all(-1)
    is_swapped = torch.isclose(out, swapped, atol=1e-5).all(-1)
    assert bool((is_kept | is_swapped).all()) and bool(is_swapped.any())


def test_true_vector_fixed():
    linn = make_linn(seed=3)
    t = linn.true_vector.clone()
    linn.loss(torch.randn(2, 5, F_DIM), torch.randn(2, 4, A_DIM))["loss_s2"].backward()
    torch.testing.assert_close(linn.true_vector, t)
    assert math.isclose(t.norm().item(), 1.0, rel_tol=1e-6)
    torch.testing.assert_close(make_linn(seed=3).true_vector, t)
    assert not torch.allclose(make_linn(seed=4).true_vector, t)
    torch.testing.assert_close(linn.to(torch.float64).true_vector, t.double())
    assert "true_vector" in linn.state_dict()
    torch.testing.assert_close(linn.false_vector, linn.logic_not(linn.true_vector))


@pytest.mark.parametrize("kappa", [1.0, 5.0])
def test_kappa_sets_sim_range(kappa):
    linn = make_linn(kappa=kappa)
    x = torch.randn(50, D)
    lo, hi = torch.sigmoid(torch.tensor(-kappa)), torch.sigmoid(torch.tensor(kappa))
    torch.testing.assert_close(linn.sim(x, x), hi.expand(50))
    torch.testing.assert_close(linn.sim(x, -x), lo.expand(50))
    s = linn.sim(x, torch.randn(50, D))
    assert bool(((s >= lo - 1e-6) & (s <= hi + 1e-6)).all())


# --------------------------------------------------------------------------- chain
@pytest.mark.parametrize("depth", [0, 1, 3, 6])
@pytest.mark.parametrize("steps", [1, 2, 4, 9])
@pytest.mark.parametrize("batch", [(), (3,), (2, 3)])
def test_chain_matches_loop(depth, steps, batch):
    linn = make_linn(depth=depth).eval()
    c = torch.randn(*batch, steps, D)
    chains = linn.chain(c)
    assert chains.shape == (depth + 1, *batch, steps, D)
    torch.testing.assert_close(chains, reference_chain(linn, c), atol=1e-5, rtol=1e-5)
    for t in range(steps):  # rolling windows of at most depth + 1 compositions
        window = c[..., max(0, t - depth) : t + 1, :]
        torch.testing.assert_close(
            linn.chain_last(window), chains[:, ..., t, :], atol=1e-5, rtol=1e-5
        )
    # a longer window is cut to its newest depth + 1 compositions
    torch.testing.assert_close(linn.chain_last(c), chains[:, ..., -1, :], atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("depth", [0, 2, 5])
@pytest.mark.parametrize("steps", [2, 4, 8])
@pytest.mark.parametrize("batch", [(), (3,), (2, 2)])
@pytest.mark.parametrize("full_actions", [True, False])
def test_implications_and_consistency_match_loop(depth, steps, batch, full_actions):
    linn = make_linn(depth=depth).eval()
    features = torch.randn(*batch, steps, F_DIM)
    actions = torch.randn(*batch, steps if full_actions else steps - 1, A_DIM)
    phi = linn.implications(features, actions)
    assert phi.shape == (depth + 1, *batch, steps - 1, D)
    reference = reference_implications(linn, features, actions)
    torch.testing.assert_close(phi, reference, atol=1e-5, rtol=1e-5)
    consistency = linn.consistency(features, actions)
    torch.testing.assert_close(
        consistency, linn.sim(reference[-1], linn.true_vector), atol=1e-5, rtol=1e-5
    )
    shallow = linn.consistency(features, actions, depth=0)
    torch.testing.assert_close(
        shallow, linn.sim(reference[0], linn.true_vector), atol=1e-5, rtol=1e-5
    )
    assert linn.global_chain(features, actions).shape == batch


@pytest.mark.parametrize("sum_depths", [True, False])
@pytest.mark.parametrize(("depth", "steps"), [(4, 6), (6, 4), (2, 9), (0, 3)])
@pytest.mark.parametrize("cross", CROSSES)
def test_loss_terms_match_reference(sum_depths, depth, steps, cross):
    linn = make_linn(depth=depth, sum_depths=sum_depths, cross=cross).eval()
    features, actions = torch.randn(3, steps, F_DIM), torch.randn(3, steps - 1, A_DIM)
    out = linn.loss(features, actions)
    expected = {"loss_logic", "loss_logic_reg", "loss_s2", "l2", "consistency"}
    expected |= {f"r{i}" for i in range(1, 15)} | {f"logic_depth_{k}" for k in range(depth + 1)}
    assert set(out) == expected
    assert all(v.shape == () and v.dtype == torch.float32 for v in out.values())
    phi = reference_implications(linn, features, actions)
    ell = 1 - linn.sim(phi, linn.true_vector) + linn.sim(phi, linn.false_vector)
    per_depth = ell.mean((1, 2))
    for k in range(depth + 1):
        torch.testing.assert_close(out[f"logic_depth_{k}"], per_depth[k], atol=1e-5, rtol=1e-5)
    total = per_depth.sum() if sum_depths else per_depth[-1]
    torch.testing.assert_close(out["loss_logic"], total, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(out["loss_s2"], out["loss_logic"] + out["loss_logic_reg"])
    reg = torch.stack([out[f"r{i}"] for i in range(1, 15)]).mean() + 1e-5 * out["l2"]
    torch.testing.assert_close(out["loss_logic_reg"], reg)
    mean_sim = linn.sim(phi[-1], linn.true_vector).mean()
    torch.testing.assert_close(out["consistency"], mean_sim, atol=1e-5, rtol=1e-5)


def test_the_regulariser_term_weighs_the_laws_and_the_vector_norms():
    # Eq. 13 with weights large enough to see: beta_reg * mean r_i + beta_l2 * mean ||v||^2
    # over every state and action embedding
    linn = make_linn(beta_reg=0.5, beta_l2=2.0).eval()
    features, actions = torch.randn(3, 5, F_DIM), torch.randn(3, 4, A_DIM)
    out = linn.loss(features, actions)
    with torch.no_grad():
        v = linn.embed_state(features)  # [3, 5, D]
        m = linn.embed_action(features[:, :-1], actions)  # [3, 4, D]
    vectors = torch.cat([v.reshape(-1, D), m.reshape(-1, D)])
    l2 = vectors.square().sum(-1).mean()
    torch.testing.assert_close(out["l2"], l2)
    laws = torch.stack([out[f"r{i}"] for i in range(1, 15)]).mean()
    torch.testing.assert_close(out["loss_logic_reg"], 0.5 * laws + 2.0 * l2)


@pytest.mark.parametrize("sum_depths", [True, False])
@pytest.mark.parametrize("negatives", [0, 2])
def test_logic_loss_is_the_loss_without_regularisers(sum_depths, negatives):
    linn = make_linn(depth=3, sum_depths=sum_depths, negatives=negatives).eval()
    features = torch.randn(3, 6, F_DIM, requires_grad=True)
    actions = torch.randn(3, 5, A_DIM)
    torch.manual_seed(1)  # same derangement of the negatives in both calls
    full = linn.loss(features, actions)
    torch.manual_seed(1)
    logic = linn.logic_loss(features, actions)
    expected = {"loss_logic", "consistency"} | ({"logic_negatives"} if negatives else set())
    assert set(logic) == expected
    for key in expected:
        torch.testing.assert_close(logic[key], full[key])
    torch.testing.assert_close(logic["consistency"], linn.consistency(features, actions).mean())
    (grad,) = torch.autograd.grad(logic["loss_logic"], features)
    assert torch.isfinite(grad).all() and grad.abs().sum() > 0
    # negatives=0 overrides the module's setting: Eq. 12 alone, the sum of the depth terms
    plain = linn.logic_loss(features, actions, negatives=0)
    assert set(plain) == {"loss_logic", "consistency"}
    depths = range(4) if sum_depths else [3]
    torch.testing.assert_close(plain["loss_logic"], sum(full[f"logic_depth_{k}"] for k in depths))


def test_implication_and_conjoin_give_consistency_and_global_chain():
    linn = make_linn(depth=2).eval()
    features, actions = torch.randn(4, 7, F_DIM), torch.randn(4, 6, A_DIM)
    phi = linn.implication(features, actions)
    assert phi.shape == (4, 6, D)
    torch.testing.assert_close(linn.sim(phi, linn.true_vector), linn.consistency(features, actions))
    chain = linn.conjoin(phi)
    assert chain.shape == (4, D)
    # the balanced fold of 6 = ((0 ∧ 1) ∧ (2 ∧ 3)) ∧ (4 ∧ 5)
    a = linn.logic_and
    pairs = [a(phi[:, i], phi[:, i + 1]) for i in (0, 2, 4)]
    torch.testing.assert_close(chain, a(a(pairs[0], pairs[1]), pairs[2]))
    unit = phi / phi.norm(dim=-1, keepdim=True)
    pairs = [a(unit[:, i], unit[:, i + 1]) for i in (0, 2, 4)]
    pairs = [p / p.norm(dim=-1, keepdim=True) for p in pairs]
    first = a(pairs[0], pairs[1])
    normalized = a(first / first.norm(dim=-1, keepdim=True), pairs[2])
    torch.testing.assert_close(linn.conjoin(phi, normalize=True), normalized)
    torch.testing.assert_close(
        linn.global_chain(features, actions), linn.sim(normalized, linn.true_vector)
    )
    # the cross term squares norms level by level: only the normalised fold stays finite
    large = torch.randn(2, 64, D) * 1e3
    assert not torch.isfinite(linn.conjoin(large)).all()
    assert torch.isfinite(linn.conjoin(large, normalize=True)).all()
    with pytest.raises(ValueError, match="depth must be >= 0"):
        linn.implication(features, actions, depth=-1)
    with pytest.raises(ValueError, match="x must have last dim"):
        linn.conjoin(torch.randn(3, D + 1))


@pytest.mark.parametrize("sum_depths", [True, False])
def test_negatives_are_folded_into_the_logic_loss(sum_depths):
    linn = make_linn(depth=2, negatives=3, sum_depths=sum_depths).eval()
    features, actions = torch.randn(4, 5, F_DIM), torch.randn(4, 5, A_DIM)
    out = linn.loss(features, actions)
    assert out["logic_negatives"] > 0
    depths = range(3) if sum_depths else [2]
    per_depth = sum(out[f"logic_depth_{k}"] for k in depths)
    torch.testing.assert_close(
        out["loss_logic"], per_depth + out["logic_negatives"], atol=1e-5, rtol=1e-5
    )
    out["loss_s2"].backward()


def test_the_regularisers_see_every_state_action_and_chain_embedding(monkeypatch):
    # W (DESIGN §2): the v_t (next states included), the m_t and the distinct conjunctions
    # chain^k_t, t >= k; a stratified subsample of reg_samples in thirds when larger
    linn = make_linn(depth=2, reg_samples=4096).eval()
    features, actions = torch.randn(3, 5, F_DIM), torch.randn(3, 4, A_DIM)
    seen, regularisers = [], linn.regularisers
    monkeypatch.setattr(linn, "regularisers", lambda w: seen.append(w) or regularisers(w))
    with torch.no_grad():
        v = linn.embed_state(features).reshape(-1, D)  # 15
        m = linn.embed_action(features[:, :-1], actions).reshape(-1, D)  # 12
        c = torch.stack([linn.compose(features[:, t], actions[:, t]) for t in range(4)], -2)
        chains = reference_chain(linn, c)
        distinct = torch.cat([chains[k, :, k:].reshape(-1, D) for k in range(3)])  # 12 + 9 + 6
        linn.loss(features, actions)
        groups = {"states": v, "actions": m, "chains": distinct}
        (w,) = seen
        assert w.shape == (15 + 12 + 27, D)

        def dist(rows, group):  # of each row to its nearest vector of the group
            return (rows[:, None] - group[None]).norm(dim=-1).min(-1).values

        def members(rows, group):  # each row of W is a vector of the group
            return dist(rows, group).max() < 1e-5

        assert members(w, torch.cat(list(groups.values())))
        assert all(dist(g, w).max() < 1e-5 for g in groups.values())
        linn.reg_samples, seen[:] = 9, []
        linn.loss(features, actions)
        (w,) = seen
        assert w.shape == (9, D)
        for third, group in zip(w.split(3), groups.values(), strict=True):
            assert members(third, group)


@pytest.mark.parametrize("sum_depths", [True, False])
def test_negatives_term_matches_a_reference_bce(sum_depths, monkeypatch):
    # -log Sim(phi, T) - mean_n log(1 - Sim(phi_n, T)), phi_n implying a mismatched next state,
    # averaged over the steps and summed over the depths (or the deepest only)
    linn = make_linn(depth=2, negatives=3, sum_depths=sum_depths).eval()
    features, actions = torch.randn(4, 5, F_DIM), torch.randn(4, 4, A_DIM)
    drawn, mismatched = [], linn._mismatched
    monkeypatch.setattr(linn, "_mismatched", lambda *a: drawn.append(mismatched(*a)) or drawn[-1])
    out = linn.loss(features, actions)
    (wrong,) = drawn  # [3, 4, 4, D]: the negatives the loss drew
    with torch.no_grad():
        c = torch.stack([linn.compose(features[:, t], actions[:, t]) for t in range(4)], -2)
        chains = reference_chain(linn, c)  # [3 depths, 4, 4, D]
        phi = reference_implications(linn, features, actions)
        phi_neg = linn.logic_imply(chains.unsqueeze(1), wrong.unsqueeze(0))  # [depth, n, ...]
        sim, sim_neg = linn.sim(phi, linn.true_vector), linn.sim(phi_neg, linn.true_vector)
        bce = -sim.log() - (1 - sim_neg).log().mean(1)  # [depth, 4, 4]
        per_depth = bce.mean((1, 2))
    expected = per_depth.sum() if sum_depths else per_depth[-1]
    torch.testing.assert_close(out["logic_negatives"], expected, atol=1e-5, rtol=1e-5)


def test_trajectory_negatives_come_from_the_own_trajectory_at_another_step():
    linn = make_linn(negatives=5, negatives_from="trajectory")
    # v_next[b, t] = (b, t, ...): every entry names its own position
    batch, steps = 3, 6
    b, t = torch.meshgrid(torch.arange(batch), torch.arange(steps), indexing="ij")
    v_next = torch.stack([b, t], -1).float().repeat(1, 1, D // 2)
    torch.manual_seed(0)
    wrong = linn._mismatched(v_next, 5)
    assert wrong.shape == (5, batch, steps, D)
    assert (wrong[..., 0] == b).all()  # the own trajectory
    assert (wrong[..., 1] != t).all()  # never the own next state
    # every other step is drawn: over 5 negatives x 3 trajectories all offsets appear
    offsets = (wrong[..., 1] - t) % steps
    assert set(offsets.unique().tolist()) == set(range(1, steps))
    with pytest.raises(ValueError, match="negatives_from must be"):
        make_linn(negatives_from="episode")


@pytest.mark.parametrize("kappa", [0.0, -1.0, float("nan"), float("inf")])
def test_kappa_must_be_positive_and_finite(kappa):
    with pytest.raises(ValueError, match="kappa must be a finite number > 0"):
        make_linn(kappa=kappa)


@pytest.mark.parametrize("negatives_from", ["batch", "trajectory"])
def test_negatives_from_either_source_train_the_logic_loss(negatives_from):
    linn = make_linn(negatives=2, negatives_from=negatives_from)
    features = torch.randn(2, 5, F_DIM, requires_grad=True)
    out = linn.loss(features, torch.randn(2, 5, A_DIM))
    assert out["logic_negatives"] > 0 and torch.isfinite(out["loss_s2"])
    out["loss_s2"].backward()
    assert features.grad.abs().sum() > 0
    # a single trajectory has no other trajectory, but it has other steps
    single = linn.loss(torch.randn(1, 5, F_DIM), torch.randn(1, 5, A_DIM))
    assert "logic_negatives" in single
    # one transition: no other step and no other position
    one = make_linn(negatives=2, negatives_from=negatives_from)
    assert "logic_negatives" not in one.loss(torch.randn(1, 2, F_DIM), torch.randn(1, 2, A_DIM))


@pytest.mark.parametrize("cross", CROSSES)
def test_autocast_bfloat16(cross):
    linn = make_linn(cross=cross, negatives=1)
    features = torch.randn(2, 7, F_DIM, requires_grad=True)
    actions = torch.randn(2, 7, A_DIM)
    with torch.autocast("cpu", torch.bfloat16):
        out = linn.loss(features, actions)
        assert linn.implications(features, actions).dtype == torch.bfloat16
        assert linn.consistency(features, actions).dtype == torch.float32
        assert linn.chain_last(linn.compose(features, actions)).dtype == torch.bfloat16
        assert linn.interpret(features, actions).dtype == torch.float32
    assert all(v.dtype == torch.float32 and torch.isfinite(v) for v in out.values())
    out["loss_s2"].backward()
    assert torch.isfinite(features.grad).all() and features.grad.abs().sum() > 0


def _exact_boolean_ops(linn, monkeypatch, *, swap_and_or=False):
    """NOT / AND / OR of Boolean logic on {T, F = -T} (AND and OR exchanged if asked)."""
    t = linn.true_vector.detach()

    def true(x):
        return (x @ t > 0)[..., None]

    def both(x, y):
        return torch.where(true(x) & true(y), t, -t)

    def either(x, y):
        return torch.where(true(x) | true(y), t, -t)

    monkeypatch.setattr(linn, "logic_not", lambda x: -x)
    monkeypatch.setattr(linn, "logic_and", either if swap_and_or else both)
    monkeypatch.setattr(linn, "logic_or", both if swap_and_or else either)
    return torch.stack([t, -t])  # W = {T, F}


def test_each_regulariser_checks_its_own_law(monkeypatch):
    # Sim is sigmoid(kappa cos): on W = {T, F} a law that holds scores the floor a = sigmoid(-1),
    # one that fails on both vectors b = sigmoid(1), on one of them (a + b) / 2 = 0.5
    linn = make_linn(logic_dim=8)
    a, b = torch.sigmoid(torch.tensor(-1.0)).item(), torch.sigmoid(torch.tensor(1.0)).item()
    w = _exact_boolean_ops(linn, monkeypatch)
    with torch.no_grad():
        exact = linn.regularisers(w)
    assert sorted(exact, key=lambda k: int(k[1:])) == [f"r{i}" for i in range(1, 15)]
    for k, value in exact.items():
        assert value.item() == pytest.approx(a, abs=1e-5), k
    # with AND and OR exchanged, derived by hand from each law of DESIGN §3 (r3 AND(w, T) = w:
    # OR(w, T) = T, wrong for w = F; r6 AND(w, NOT w) = F: OR gives T for both; ...)
    _exact_boolean_ops(linn, monkeypatch, swap_and_or=True)
    half = (a + b) / 2
    expected = {"r1": a, "r2": a, "r3": half, "r4": half, "r5": a, "r6": b, "r7": half}
    expected |= {"r8": half, "r9": a, "r10": b, "r11": half, "r12": half, "r13": b, "r14": a}
    with torch.no_grad():
        swapped = linn.regularisers(w)
    for k, value in expected.items():
        assert swapped[k].item() == pytest.approx(value, abs=1e-5), k
    # r1 holds NOT T != T as well as NOT w != w: a NOT that fails on T alone (W = {F}) raises it
    monkeypatch.setattr(
        linn,
        "logic_not",
        lambda x: torch.where((x @ linn.true_vector.detach() > 0)[..., None], x, -x),
    )
    with torch.no_grad():
        assert linn.regularisers(w[1:])["r1"].item() == pytest.approx((a + b) / 2, abs=1e-5)


# --------------------------------------------------------------------------- training
def test_regularisers_decrease_under_sgd():
    # Train the operators alone on random logic vectors W (64 fresh N(0, I) vectors per step; SGD
    # lr 1, momentum 0.9, 400 steps; d 8, op_hidden 32) and evaluate r1..r14 on 256 held-out random
    # vectors. For kappa = 1 every r_i lies in [sigmoid(-1), sigmoid(1)], so we compare the excess
    # over that floor, r_i - sigmoid(-1). Measured excess before -> after (this test, seed 0):
    #   r1 .454->.261  r2 .030->.016  r3 .248->.004  r4 .130->.001  r5 .254->.003  r6 .170->.001
    #   r7 .232->.005  r8 .270->.016  r9 .224->.016  r10 .275->.002 r11 .266->.000 r12 .198->.002
    #   r13 .273->.002 r14 .195->.001   (seeds 1 and 2 of the same setup: r1 ~.45->.23-.25,
    #   r2 ~.03->.012, every other excess cut by at least 10x)
    # r1 stalls near cos(NOT w, w) = 0 and r2 starts close to its floor (the residual NOT begins
    # near the identity, so NOT(NOT(w)) ~ w), hence the looser factors for those two.
    linn = make_linn(logic_dim=8, op_hidden=32)
    held_out = torch.randn(256, 8)
    floor = torch.sigmoid(torch.tensor(-1.0)).item()
    with torch.no_grad():
        before = {k: v.item() - floor for k, v in linn.regularisers(held_out).items()}
    optimiser = torch.optim.SGD(linn.parameters(), lr=1.0, momentum=0.9)
    for _ in range(400):
        loss = torch.stack(list(linn.regularisers(torch.randn(64, 8)).values())).mean()
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    with torch.no_grad():
        after = {k: v.item() - floor for k, v in linn.eval().regularisers(held_out).items()}
    factors = {"r1": 0.7, "r2": 0.8}
    for k in before:
        assert after[k] < factors.get(k, 0.25) * before[k], (k, before[k], after[k])


def train_on_system(negatives: int, cross: str, steps: int = 300, seed: int = 0) -> float:
    """Adam 1e-3, batch 32 x T 8, depth 3; last-step AUC of true vs mismatched next states."""
    torch.manual_seed(seed)
    linn = make_linn(logic_dim=32, embed_hidden=64, op_hidden=32, cross=cross, negatives=negatives)
    optimiser = torch.optim.Adam(linn.parameters(), lr=1e-3)
    data = torch.Generator().manual_seed(100 + seed)
    for _ in range(steps):
        features, actions = synthetic_system(32, 8, data)
        loss = linn.loss(features, actions)["loss_s2"]
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    features, actions = synthetic_system(512, 8, torch.Generator().manual_seed(7))
    mismatched = features.clone()
    mismatched[:, -1] = features.roll(1, 0)[:, -1]  # another trajectory's final state
    linn.eval()
    with torch.no_grad():
        pos = linn.consistency(features, actions)[:, -1]
        neg = linn.consistency(mismatched, actions)[:, -1]
    return auc(pos, neg)


def test_synthetic_system_negatives_separate_true_transitions():
    # Measured AUC (this setup, 300 Adam steps, seeds 0-4): lowrank .916 .868 .853 .846 .885;
    # bilinear .935 .928 .961 .951 .932; none .897 .900 .866 .889 .889. Seed 0 runs here.
    assert train_on_system(negatives=2, cross="lowrank") > 0.8


def test_synthetic_system_without_negatives_collapses_to_chance():
    # Paper default (no negatives): only the regularisers resist the IMPLY ≡ T collapse, and they
    # do not (why the cpu presets train with negatives). Measured after 300 steps, seeds 0-4:
    # lowrank .500-.512, bilinear .499-.503, none .497-.504; after this run's 100 steps .501.
    value = train_on_system(negatives=0, cross="lowrank", steps=100)
    assert abs(value - 0.5) < 0.05, f"AUC without negatives: {value:.3f}"


@pytest.mark.slow
@pytest.mark.parametrize("cross", CROSSES)
def test_synthetic_system_every_cross_variant(cross):
    # lowest of seeds 0-4 (see above): lowrank .846, bilinear .928, none .866
    assert train_on_system(negatives=2, cross=cross) > 0.75


# --------------------------------------------------------------------------- gradients, errors
def test_frozen_linn_passes_gradient_to_features():
    linn = make_linn(negatives=1).requires_grad_(False)
    features = torch.randn(2, 6, F_DIM, requires_grad=True)
    actions = torch.randn(2, 5, A_DIM, requires_grad=True)
    linn.loss(features, actions)["loss_s2"].backward()
    assert features.grad.abs().sum() > 0 and torch.isfinite(features.grad).all()
    assert all(p.grad is None for p in linn.parameters())
    features.grad = None
    (-torch.log(linn.consistency(features, actions)).mean()).backward()
    assert features.grad.abs().sum() > 0


def test_interpret():
    linn = make_linn(depth=4)
    features, actions = torch.randn(3, 9, F_DIM), torch.randn(3, 9, A_DIM)
    heat = linn.interpret(features, actions)
    assert heat.shape == (4, 4) and torch.isfinite(heat).all() and not heat.requires_grad
    lo, hi = torch.sigmoid(torch.tensor(-1.0)), torch.sigmoid(torch.tensor(1.0))
    assert bool(((heat >= lo) & (heat <= hi)).all())
    # The diagonal holds the actual compositions: check one entry against the definition.
    linn.eval()
    t = 9 - 1 - 4 + 2  # third position of the window
    c = linn.compose(features[:, t], actions[:, t])
    strength = linn.sim(linn.logic_imply(c, linn.embed_state(features[:, -1])), linn.true_vector)
    heat = linn.interpret(features, actions)
    torch.testing.assert_close(heat[2, 2], strength.mean())
    # Off the diagonal, row j indexes the action (and its state), column i the state alone.
    p = 9 - 1 - 4
    pair = linn.logic_and(
        linn.embed_state(features[:, p + 2]), linn.embed_action(features[:, p], actions[:, p])
    )
    strength = linn.sim(linn.logic_imply(pair, linn.embed_state(features[:, -1])), linn.true_vector)
    torch.testing.assert_close(heat[0, 2], strength.mean())
    assert not torch.allclose(heat[0, 2], heat[2, 0])
    with pytest.raises(ValueError, match="T >= depth"):
        linn.interpret(features[:, :4], actions[:, :4])


def test_bad_inputs_raise_clear_errors():
    linn = make_linn()
    features, actions = torch.randn(2, 5, F_DIM), torch.randn(2, 4, A_DIM)
    with pytest.raises(ValueError, match="features must have last dim 6"):
        linn.loss(torch.randn(2, 5, F_DIM + 1), actions)
    with pytest.raises(ValueError, match="actions must have last dim 2"):
        linn.consistency(features, torch.randn(2, 4, 3))
    with pytest.raises(ValueError, match="mismatched T"):
        linn.implications(features, torch.randn(2, 2, A_DIM))
    with pytest.raises(ValueError, match="batch shapes differ"):
        linn.loss(features, torch.randn(3, 4, A_DIM))
    with pytest.raises(ValueError, match="T >= 2"):
        linn.loss(features[:, :1], actions[:, :1])
    bad = features.clone()
    bad[0, 2, 1] = float("nan")
    with pytest.raises(ValueError, match="non-finite"):
        linn.loss(bad, actions)
    with pytest.raises(ValueError, match="cross must be one of"):
        make_linn(cross="conv")
    with pytest.raises(ValueError, match="depth must be >= 0"):
        linn.consistency(features, actions, depth=-1)
    with pytest.raises(ValueError, match="logic_dim=0: LINN's sizes must be >= 1"):
        make_linn(logic_dim=0)
    with pytest.raises(ValueError, match="embed_hidden=-1, cross_rank=0"):
        make_linn(embed_hidden=-1, cross_rank=0)
    make_linn(cross="none", cross_rank=0)  # the rank is only read by the low-rank cross term
