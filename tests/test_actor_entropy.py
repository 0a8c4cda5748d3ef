"""imagined_actor_entropy: the entropy bonus of the actor on imagined states."""

import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded

from torchrl_dmwm import make_actor
from torchrl_dmwm.objectives import imagined_actor_entropy


def imagined(n=64, horizon=5, state_dim=4, belief_dim=8, requires_grad=False):
    td = TensorDict(
        {
            "state": torch.randn(n, horizon, state_dim, requires_grad=requires_grad),
            "belief": torch.randn(n, horizon, belief_dim, requires_grad=requires_grad),
        },
        [n, horizon],
    )
    return td


def small_actor():
    torch.manual_seed(0)
    return make_actor(Bounded(-1.0, 1.0, (2,)), state_dim=4, belief_dim=8, num_cells=16)


def test_shape_and_matches_the_entropy_of_the_tanh_normal():
    actor = small_actor()
    td = imagined(n=4, horizon=3)
    assert imagined_actor_entropy(actor, td).shape == td.batch_size
    samples = 20_000
    estimates = imagined_actor_entropy(actor, td.expand(samples, *td.batch_size))
    # reference: -E log p(tanh u) = H(Normal) + E log(1 - tanh^2 u), in a stable form; with
    # the initial std 5 the Monte-Carlo error of each side is ~0.07
    with torch.no_grad():
        params = actor.module[0](td.clone())
        loc = 5.0 * torch.tanh(params["loc"] / 5.0)  # TanhNormal's tanh_loc, upscale 5
        normal = torch.distributions.Normal(loc, params["scale"])
        u = normal.sample((samples,))
        log_jacobian = 2 * (math.log(2.0) - u - torch.nn.functional.softplus(-2 * u))
        reference = (normal.entropy() + log_jacobian.mean(0)).sum(-1)
    torch.testing.assert_close(estimates.mean(0), reference, atol=0.3, rtol=0.02)


def test_truncated_normal_entropy_is_exact():
    torch.manual_seed(0)
    actor = make_actor(
        Bounded(-1.0, 1.0, (2,)),
        state_dim=4,
        belief_dim=8,
        num_cells=16,
        distribution="trunc_normal",
    )
    td = imagined(n=4, horizon=3)
    entropy = imagined_actor_entropy(actor, td)
    assert entropy.shape == td.batch_size
    # reference: numerical integral of -p log p of the truncated Normal on [-1, 1], per dim
    with torch.no_grad():
        params = actor.module[0](td.clone())
        x = torch.linspace(-1, 1, 20_001)
        normal = torch.distributions.Normal(params["loc"][..., None], params["scale"][..., None])
        mass = normal.cdf(torch.tensor(1.0)) - normal.cdf(torch.tensor(-1.0))
        density = normal.log_prob(x).exp() / mass
        integrand = -density * density.clamp_min(1e-30).log()
        reference = torch.trapezoid(integrand, x).sum(-1)
    torch.testing.assert_close(entropy.detach(), reference, atol=1e-3, rtol=1e-3)


def test_gradient_reaches_only_the_actor():
    actor = small_actor()
    td = imagined(requires_grad=True)
    imagined_actor_entropy(actor, td).mean().backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in actor.parameters())
    assert td["state"].grad is None and td["belief"].grad is None


def test_maximising_it_pulls_a_saturated_actor_off_the_bound():
    actor = small_actor()
    last = actor.module[0].module.backbone[-2]  # the Linear producing (loc, raw scale)
    with torch.no_grad():
        last.bias[:2] = 4.0  # loc near the upscale: tanh(loc) ~ 0.999
    td = imagined()
    optim = torch.optim.Adam(actor.parameters(), lr=1e-2)
    mean_action = lambda: actor.get_dist(td).deterministic_sample.mean().item()  # noqa: E731
    before = mean_action()
    for _ in range(50):
        optim.zero_grad()
        (-imagined_actor_entropy(actor, td).mean()).backward()
        optim.step()
    after = mean_action()
    assert before > 0.95 and after < 0.5, (before, after)


def test_missing_actor_input_is_named():
    actor = small_actor()
    with pytest.raises(KeyError, match="the rollout lacks the actor's inputs \\['belief'\\]"):
        imagined_actor_entropy(actor, imagined().exclude("belief"))
