"""make_slow_value: the EMA copy of the value that the λ-returns bootstrap from."""

import pytest
import torch
from tensordict import TensorDict

from torchrl_dmwm.modules.actor_critic import make_value
from torchrl_dmwm.objectives import make_slow_value


def states(batch=5):
    return TensorDict({"state": torch.randn(batch, 4), "belief": torch.randn(batch, 16)}, [batch])


def test_the_copy_trails_the_value_by_its_decay():
    torch.manual_seed(0)
    value = make_value(state_dim=4, belief_dim=16, num_cells=16)
    slow = make_slow_value(value, decay=0.9)
    first = [p.detach().clone() for p in value.parameters()]
    slow.update_parameters(value)  # the first update copies
    with torch.no_grad():
        for p in value.parameters():
            p.add_(1.0)
    slow.update_parameters(value)
    for averaged, old in zip(slow.module.parameters(), first, strict=True):
        torch.testing.assert_close(averaged, 0.9 * old + 0.1 * (old + 1.0))
    assert int(slow.n_averaged) == 2


def test_the_copy_runs_as_the_value_module_and_takes_no_gradient():
    torch.manual_seed(0)
    value = make_value(state_dim=4, belief_dim=16, num_cells=16)
    slow = make_slow_value(value, decay=0.98)
    data = states()
    data["state"].requires_grad_(True)
    out = slow(data.clone())["state_value"]
    torch.testing.assert_close(out, value(data.clone())["state_value"])
    assert not any(p.requires_grad for p in slow.parameters())
    out.sum().backward()  # the gradient still reaches the states (the actor's path)
    assert data["state"].grad is not None and data["state"].grad.abs().sum() > 0


@pytest.mark.parametrize("decay", [0.0, 1.0, -0.5, 1.5])
def test_a_decay_outside_the_open_unit_interval_is_refused(decay):
    value = make_value(state_dim=4, belief_dim=16, num_cells=16)
    with pytest.raises(ValueError, match=f"decay={decay} must be in \\(0, 1\\)"):
        make_slow_value(value, decay)
