"""replay_value_loss: the value regressed on replayed posterior states (DreamerV3's replay loss)."""

import pytest
import torch
from tensordict import TensorDict

from torchrl_dmwm.modules.actor_critic import make_value
from torchrl_dmwm.objectives import make_slow_value, replay_value_loss


def replay_batch(batch=3, length=6, terminated_at=None, truncated_at=None, generator=None):
    gen = generator or torch.Generator().manual_seed(0)
    done = torch.zeros(batch, length, 1, dtype=torch.bool)
    terminated = done.clone()
    if terminated_at is not None:
        done[:, terminated_at] = terminated[:, terminated_at] = True
    if truncated_at is not None:  # a time limit: the episode ends, its last state has a value
        done[:, truncated_at] = True
    return TensorDict(
        {
            "next": {
                "state": torch.randn(batch, length, 4, generator=gen),
                "belief": torch.randn(batch, length, 16, generator=gen),
                "reward": torch.rand(batch, length, 1, generator=gen),
                "done": done,
                "terminated": terminated,
            }
        },
        [batch, length],
    )


def reference_loss(value, batch, gamma, lmbda, bootstrap=None):
    """Per-t loop: R_t = r_{t+1} + γ (1 - term_{t+1}) ((1 - λ) v_{t+1} + λ R_{t+1}).

    ``R_{t+1}`` is ``v_{t+1}`` where the episode ends at ``t + 1`` (``done``): the returns stay in
    their episode, and a truncated one bootstraps from its last state's value.
    """
    nxt = batch["next"]
    with torch.no_grad():
        v = (bootstrap or value)(nxt.select("state", "belief").clone())["state_value"]
    reward, term, done = nxt["reward"], nxt["terminated"].float(), nxt["done"].float()
    length = batch.shape[-1]
    targets = [None] * (length - 1)
    following = v[:, -1]  # R_{L-1} := v_{L-1}
    for t in range(length - 2, -1, -1):
        following = done[:, t + 1] * v[:, t + 1] + (1 - done[:, t + 1]) * following
        targets[t] = reward[:, t + 1] + gamma * (1 - term[:, t + 1]) * (
            (1 - lmbda) * v[:, t + 1] + lmbda * following
        )
        following = targets[t]
    target = torch.stack(targets, 1)
    values = value(nxt.select("state", "belief").clone())["state_value"]
    kept = ~nxt["done"][:, :-1]  # an episode's last state: its return is not in the slice
    return (values[:, :-1] - target)[kept].square().mean()


@pytest.mark.parametrize("ends", [{}, {"terminated_at": 3}, {"truncated_at": 3}])
@pytest.mark.parametrize("lmbda", [0.0, 0.95, 1.0])
def test_matches_a_per_step_reference_in_value_and_gradient(ends, lmbda):
    torch.manual_seed(0)
    value = make_value(state_dim=4, belief_dim=16, num_cells=16)
    batch = replay_batch(**ends)
    got = replay_value_loss(value, batch, gamma=0.9, lmbda=lmbda)
    expected = reference_loss(value, batch, gamma=0.9, lmbda=lmbda)
    torch.testing.assert_close(got, expected, rtol=1e-5, atol=1e-6)
    # a semi-gradient: the returns, bootstrapped from v itself, are held out of it
    params = list(value.parameters())
    grads = torch.autograd.grad(got, params), torch.autograd.grad(expected, params)
    for a, b in zip(*grads, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-6)


def test_a_truncated_episode_bootstraps_where_a_terminated_one_stops():
    torch.manual_seed(0)
    value = make_value(state_dim=4, belief_dim=16, num_cells=16)
    losses = [
        replay_value_loss(value, replay_batch(**end), gamma=0.9, lmbda=0.95)
        for end in ({"terminated_at": 3}, {"truncated_at": 3})
    ]
    assert not torch.allclose(*losses)  # v(s_3) enters the truncated returns only


def test_a_bootstrap_network_gives_the_returns_their_values_and_gets_no_gradient():
    torch.manual_seed(0)
    value = make_value(state_dim=4, belief_dim=16, num_cells=16)
    slow = make_slow_value(make_value(state_dim=4, belief_dim=16, num_cells=16), decay=0.9)
    batch = replay_batch(terminated_at=3)
    got = replay_value_loss(value, batch, gamma=0.9, lmbda=0.95, bootstrap=slow)
    expected = reference_loss(value, batch, gamma=0.9, lmbda=0.95, bootstrap=slow)
    torch.testing.assert_close(got, expected, rtol=1e-5, atol=1e-6)
    own = replay_value_loss(value, batch, gamma=0.9, lmbda=0.95)
    assert not torch.allclose(got, own)  # the two networks' values differ
    got.backward()
    assert all(p.grad is not None for p in value.parameters())
    assert all(p.grad is None for p in slow.parameters())


def test_returns_stay_inside_their_episode_when_a_slice_crosses_one():
    # episode 1 ends at step 1 (o_2 is its last observation), episode 2 starts at step 2 and
    # earns 100 at step 3: no state of episode 1 may be regressed towards it
    value = make_value(state_dim=4, belief_dim=16, num_cells=16)
    for p in value.parameters():
        torch.nn.init.zeros_(p)  # v = 0 everywhere
    batch = replay_batch(batch=1, length=4)
    batch["next", "reward"] = torch.tensor([0.0, 0.0, 0.0, 100.0]).view(1, 4, 1)
    for truncated in (False, True):
        batch["next", "done"][0, 1] = True
        batch["next", "terminated"][0, 1] = not truncated
        loss = replay_value_loss(value, batch, gamma=0.9, lmbda=0.95)
        # kept: v(s_0) -> r_1 + 0.9 v(s_1) = 0 and v(s_2) -> r_3 = 100; s_1 is left out
        torch.testing.assert_close(loss, torch.tensor(100.0**2 / 2))


def test_gradient_reaches_the_value_only_and_fits_the_returns():
    torch.manual_seed(0)
    value = make_value(state_dim=4, belief_dim=16, num_cells=32)
    batch = replay_batch(batch=8, length=10)
    batch["next", "state"].requires_grad_(True)
    loss = replay_value_loss(value, batch, gamma=0.9, lmbda=0.95)
    loss.backward()
    assert batch["next", "state"].grad is None  # the states are held out
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in value.parameters())
    optim = torch.optim.Adam(value.parameters(), lr=3e-3)
    before = loss.item()
    for _ in range(200):
        optim.zero_grad()
        loss = replay_value_loss(value, batch, gamma=0.9, lmbda=0.95)
        loss.backward()
        optim.step()
    assert loss.item() < 0.1 * before, (before, loss.item())


def test_bad_batches_are_named():
    value = make_value(state_dim=4, belief_dim=16, num_cells=16)
    for key, hint in (
        ("reward", "store the env's"),
        ("done", "store the env's"),
        ("state", "run the"),
    ):
        with pytest.raises(KeyError, match=f"no \\('next', '{key}'\\) entry; {hint}"):
            replay_value_loss(value, replay_batch().exclude(("next", key)), gamma=0.9, lmbda=0.9)
    with pytest.raises(ValueError, match="L >= 2"):
        replay_value_loss(value, replay_batch(length=1), gamma=0.9, lmbda=0.9)
    for key in ("done", "terminated"):
        batch = replay_batch(terminated_at=3)
        batch["next", key] = batch["next", key].to(torch.uint8)
        with pytest.raises(
            TypeError, match=f"\\('next', '{key}'\\) is torch.uint8, not torch.bool"
        ):
            replay_value_loss(value, batch, gamma=0.9, lmbda=0.9)


def test_a_renamed_reward_is_read_from_its_key():
    value = make_value(state_dim=4, belief_dim=16, num_cells=16)
    batch = replay_batch()
    renamed = batch.clone().rename_key_(("next", "reward"), ("next", "env_reward"))
    expected = replay_value_loss(value, batch, gamma=0.9, lmbda=0.9)
    got = replay_value_loss(value, renamed, gamma=0.9, lmbda=0.9, reward_key="env_reward")
    torch.testing.assert_close(got, expected)
    with pytest.raises(KeyError, match="no \\('next', 'reward'\\) entry"):
        replay_value_loss(value, renamed, gamma=0.9, lmbda=0.9)
