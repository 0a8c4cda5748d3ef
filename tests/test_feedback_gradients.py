"""benchmarks/feedback_gradients.py measures the feedback terms' pull on System 1."""

import pytest
import torch
from omegaconf import OmegaConf

from benchmarks.feedback_gradients import feedback_loss, gradient_norms
from benchmarks.linn_on_replay import SETTINGS, train_linn
from tests.test_loss import make_batch
from torchrl_dmwm import DMWMAgent

CONFIG = OmegaConf.create(
    {
        "world_model": {"free_nats": 0.3, "dyn_weight": 1.0, "rep_weight": 1.0},
        "feedback": {"posterior_depth": None},
        "imagination_horizon": 3,
    }
)


@pytest.fixture
def agent():
    torch.manual_seed(0)
    sizes = dict(belief_dim=16, state_dim=4, hidden_dim=16, embedding_dim=16)
    linn = dict(logic_dim=8, embed_hidden=16, op_hidden=8, depth=2, kappa=5.0)
    return DMWMAgent((5,), [-1.0, -1.0], [1.0, 1.0], world_model=sizes, linn=linn)


def manual_gradient(agent, batch, terms):
    """The world model's gradient of the sum of ``terms``, one flat vector (zeros where unused)."""
    loss = feedback_loss(agent, CONFIG, starts=None)
    agent.world_model.zero_grad(set_to_none=True)
    torch.manual_seed(1)
    losses = loss(batch.clone())
    sum(losses[k] for k in terms).backward()
    grads = [
        torch.zeros_like(p) if p.grad is None else p.grad for p in agent.world_model.parameters()
    ]
    agent.world_model.zero_grad(set_to_none=True)
    return torch.cat([g.flatten() for g in grads]), losses


def test_norms_are_those_of_each_terms_own_backward(agent):
    batch = make_batch(batch=4, steps=6)
    loss = feedback_loss(agent, CONFIG, starts=None)
    assert loss.feedback_posterior_weight == loss.feedback_imagination_weight == 1.0
    torch.manual_seed(1)
    stats = gradient_norms(loss, batch.clone())
    # System 1's own terms (Eq. 3): the KL pair, reconstruction and reward
    s1_terms = ("loss_model_dyn", "loss_model_rep", "loss_model_reco", "loss_model_reward")
    s1, losses = manual_gradient(agent, batch, s1_terms)
    assert stats["s1_norm"] == pytest.approx(s1.norm().item(), rel=1e-5)
    for term in ("loss_feedback_posterior", "loss_feedback_imagination"):
        grad, _ = manual_gradient(agent, batch, (term,))
        assert stats[f"{term}_norm"] == pytest.approx(grad.norm().item(), rel=1e-5)
        assert stats[f"{term}_ratio"] == pytest.approx(stats[f"{term}_norm"] / stats["s1_norm"])
        cosine = torch.nn.functional.cosine_similarity(grad, s1, dim=0).item()
        assert stats[f"{term}_cosine"] == pytest.approx(cosine, abs=1e-5)
        assert stats[f"{term}_loss"] == pytest.approx(losses[term].item(), rel=1e-6)
    ceiling = torch.sigmoid(torch.tensor(5.0)).item()  # sigmoid(kappa): LINN's own kappa
    assert stats["ceiling"] == pytest.approx(ceiling)
    for name in ("consistency_posterior", "consistency_imagination"):
        assert stats[name] == pytest.approx(losses[name].item(), rel=1e-6), name


def test_no_gradient_is_kept_on_the_parameters(agent):
    gradient_norms(feedback_loss(agent, CONFIG, starts=2), make_batch(batch=4, steps=6))
    assert all(p.grad is None for p in agent.parameters())


def test_a_retrained_linn_has_the_settings_and_learns(agent):
    # --retrain-linn: a fresh LINN of the run's sizes, with the setting's κ and negatives
    torch.manual_seed(0)
    features = torch.randn(8, 5, agent.world_model.feature_dim)
    actions = torch.rand(8, 4, 2) * 2 - 1
    setting = {**SETTINGS["adam 1e-3, neg 4 traj"], "kappa": 5.0}

    def logic_loss(linn):
        torch.manual_seed(2)
        with torch.no_grad():
            return linn.eval().loss(features, actions)["loss_logic"].item()

    fresh = train_linn(agent, features, actions, setting, steps=0, batch=4, seed=0)
    trained = train_linn(agent, features, actions, setting, steps=30, batch=4, seed=0)
    assert (trained.kappa, trained.negatives, trained.negatives_from) == (5.0, 4, "trajectory")
    assert (trained.logic_dim, trained.depth) == (agent.linn.logic_dim, agent.linn.depth)
    assert logic_loss(trained) < logic_loss(fresh)


def test_empty_batches_are_refused(capsys):
    from benchmarks.feedback_gradients import main

    with pytest.raises(SystemExit) as exit_info:
        main(["no_run", "--slices", "0"])
    assert exit_info.value.code == 2
    assert "--slices, --threads, --retrain-slices must be >= 1" in capsys.readouterr().err
