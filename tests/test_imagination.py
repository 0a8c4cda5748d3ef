import warnings

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Unbounded
from torchrl.envs import DreamerDecoder, GymEnv, StepCounter, TransformedEnv
from torchrl.envs.utils import ExplorationType, check_env_specs, set_exploration_type, step_mdp
from torchrl.objectives import DreamerActorLoss, DreamerValueLoss

from torchrl_dmwm.envs import DMWMImaginationEnv, LogicConsistency, decode_imagination
from torchrl_dmwm.envs.fused_consistency import FusedConsistency
from torchrl_dmwm.modules.actor_critic import make_actor, make_value
from torchrl_dmwm.modules.logic import LINN
from torchrl_dmwm.modules.observation import postprocess_pixels
from torchrl_dmwm.modules.world_model import DMWMWorldModel

STATE, BELIEF, ACTION = 4, 16, 2
SIZES = dict(belief_dim=BELIEF, state_dim=STATE, hidden_dim=BELIEF, embedding_dim=16)
DEPTH = 3


def make_world_model(**kwargs):
    return DMWMWorldModel((5,), ACTION, **SIZES, **kwargs)


def make_linn(wm, depth=DEPTH):
    return LINN(wm.feature_dim, ACTION, logic_dim=8, embed_hidden=16, op_hidden=8, depth=depth)


def make_starts(*shape):
    return TensorDict(
        {"state": torch.randn(*shape, STATE), "belief": torch.randn(*shape, BELIEF).tanh()},
        list(shape),
    )


def make_actor_value():
    actor = make_actor(
        Bounded(-1.0, 1.0, (ACTION,)), state_dim=STATE, belief_dim=BELIEF, num_cells=16
    )
    value = make_value(state_dim=STATE, belief_dim=BELIEF, num_cells=16)
    return actor, value


def logic_env(wm, linn, **kwargs):
    return TransformedEnv(DMWMImaginationEnv(wm), LogicConsistency(linn, **kwargs))


def rollout(env, actor, starts, steps):
    with set_exploration_type(ExplorationType.RANDOM):
        return env.rollout(steps, actor, auto_reset=False, tensordict=env.reset(starts.clone()))


def batch_consistency(linn, data, depth=None):
    """``LINN.consistency`` on the rollout's features [start, next_0, ..., next_{T-1}].

    In LINN's deterministic operator order, as the transform scores (LINN may be training).
    """
    start = torch.cat([data["belief"], data["state"]], -1)[..., :1, :]
    following = torch.cat([data["next", "belief"], data["next", "state"]], -1)
    features = torch.cat([start, following], -2)
    with torch.no_grad(), linn.deterministic_order():
        return linn.consistency(features, data["action"], depth=depth)


def assert_matches_batch(linn, data, atol=1e-5):
    """The rollout's per-step consistency equals ``LINN.consistency`` of the whole trajectory."""
    torch.testing.assert_close(
        data["next", "logic", "consistency"][..., 0],
        batch_consistency(linn, data),
        atol=atol,
        rtol=0,
    )


def step_by_step(env, actor, starts, steps, context):
    """``steps`` env steps from ``env.reset(starts)``, step ``t`` under ``context(t)``, stacked."""
    td, out = env.reset(starts), []
    for t in range(steps):
        with context(t), set_exploration_type(ExplorationType.RANDOM):
            td = env.step(actor(td))
        out.append(td.clone())
        td = env.step_mdp(td)
    return torch.stack(out, -1)


# ---------------------------------------------------------------------- specs


@pytest.mark.parametrize("continuation", [False, True])
@pytest.mark.parametrize("decode", [False, True])
def test_check_env_specs_plain(continuation, decode):
    env = DMWMImaginationEnv(make_world_model(continuation=continuation), decode=decode)
    check_env_specs(env)
    check_env_specs(env, tensordict=make_starts(6))
    check_env_specs(env, tensordict=make_starts(2, 3))


@pytest.mark.parametrize("depth0", [False, True])
def test_check_env_specs_logic(depth0):
    wm = make_world_model()
    env = logic_env(wm, make_linn(wm), depth0=depth0)
    check_env_specs(env)
    assert ("logic", "consistency") in env.observation_spec.keys(True, True)
    assert (("logic", "consistency_depth0") in env.observation_spec.keys(True, True)) == depth0


def test_set_specs_from_env_takes_action_spec():
    wm = DMWMWorldModel((5,), 1, **SIZES)
    env = DMWMImaginationEnv.from_world_model(wm, GymEnv("Pendulum-v1"))
    assert torch.allclose(env.action_spec.space.high, torch.tensor([2.0]))
    assert set(env.observation_spec.keys()) == {"state", "belief"}
    check_env_specs(env)
    with pytest.raises(ValueError, match="1-dim actions"):
        DMWMImaginationEnv(wm, action_spec=Bounded(-1.0, 1.0, (3,)))


def test_env_device_is_the_world_models_and_a_different_one_is_refused():
    wm = make_world_model()
    assert DMWMImaginationEnv(wm).device == torch.device("cpu")
    assert DMWMImaginationEnv(wm, device="cpu:0").device == torch.device("cpu")  # the same CPU
    with pytest.raises(ValueError, match="is not the world model's"):
        DMWMImaginationEnv(wm, device="meta")
    # nothing of the shared world model was moved
    assert {p.device.type for p in wm.parameters()} == {"cpu"}


def test_terminate_from_continuation_head():
    wm = make_world_model(continuation=True)
    env = DMWMImaginationEnv(wm, terminate=True)
    data = env.rollout(
        4, auto_reset=False, tensordict=env.reset(make_starts(16)), break_when_any_done=False
    )
    cont = data["next", "continuation"]
    assert ((cont >= 0) & (cont <= 1)).all()
    # terminated where the head says so, and from then on (a terminated episode stays so)
    terminated = data["next", "terminated"]
    assert terminated[:, 0].any() and not terminated[:, 0].all()
    assert torch.equal(terminated[:, 0], cont[:, 0] < 0.5)
    torch.testing.assert_close(terminated[:, 1:], (cont[:, 1:] < 0.5) | terminated[:, :-1])
    assert torch.equal(data["next", "done"], terminated)
    # inside a TransformedEnv, TorchRL's rollout would reset the terminated elements alone
    counted = TransformedEnv(env, StepCounter())
    with pytest.raises(NotImplementedError, match="a partial reset .* has no start to imagine"):
        counted.rollout(
            4,
            auto_reset=False,
            tensordict=counted.reset(make_starts(16)),
            break_when_any_done=False,
        )
    # ... or step the unfinished ones alone, which LogicConsistency's window cannot follow
    linn = make_linn(wm)
    scored = TransformedEnv(env, LogicConsistency(linn))
    with pytest.raises(RuntimeError, match="partial steps .* are not supported"):
        scored.rollout(
            4,
            auto_reset=False,
            tensordict=scored.reset(make_starts(16)),
            break_when_any_done=False,
            break_when_all_done=True,
        )
    with pytest.raises(ValueError, match="continuation head"):
        DMWMImaginationEnv(make_world_model(), terminate=True)


# ---------------------------------------------------------------------- start errors


def test_missing_latents_raise_key_error():
    env = DMWMImaginationEnv(make_world_model())
    with pytest.raises(KeyError, match="'belief'"):
        env.reset(TensorDict({"state": torch.randn(3, STATE)}, [3]))
    with pytest.raises(KeyError, match="'state'"):
        env.reset(TensorDict({"belief": torch.randn(3, BELIEF)}, [3]))


def test_wrong_latent_shapes_raise_value_error():
    env = DMWMImaginationEnv(make_world_model())
    bad = TensorDict({"state": torch.randn(3, STATE + 1), "belief": torch.randn(3, BELIEF)}, [3])
    with pytest.raises(ValueError, match="'state' has shape"):
        env.reset(bad)
    bad = TensorDict({"state": torch.randn(3, STATE), "belief": torch.randn(3, 2, BELIEF)}, [3])
    with pytest.raises(ValueError, match="'belief' has shape"):
        env.reset(bad)


def test_wrong_action_shape_raises_value_error():
    env = DMWMImaginationEnv(make_world_model())
    start = env.reset(make_starts(3))
    with pytest.raises(ValueError, match=rf"'action' has shape \(3, {ACTION + 1}\), expected"):
        env.step(start.set("action", torch.zeros(3, ACTION + 1)))


@pytest.mark.parametrize("sample", [False, True])
def test_a_step_is_the_prior_step_and_the_reward_of_its_next_latent(sample):
    wm = make_world_model()
    env = DMWMImaginationEnv(wm, sample=sample)
    starts, action = make_starts(3), torch.rand(3, ACTION) * 2 - 1
    torch.manual_seed(0)
    out = env.step(env.reset(starts.clone()).set("action", action))["next"]
    torch.manual_seed(0)
    with torch.no_grad():
        mean, _, sampled, belief = wm.prior(starts["state"], starts["belief"], action)
    state = sampled if sample else mean
    torch.testing.assert_close(out["belief"], belief)
    torch.testing.assert_close(out["state"], state)
    with torch.no_grad():
        reward = wm.reward_net(state, belief)
    torch.testing.assert_close(out["reward"], reward)
    assert not torch.allclose(reward, wm.reward_net(starts["state"], starts["belief"]))


def test_out_of_bounds_actions_act_as_the_clipped_action():
    wm = DMWMWorldModel((5,), ACTION, **SIZES)
    spec = Bounded(torch.tensor([-1.0, -2.0]), torch.tensor([1.0, 2.0]), (ACTION,))
    starts = make_starts(3)
    oob = torch.tensor([[5.0, -7.0], [-3.0, 1.5], [0.5, 9.0]])
    clipped = torch.tensor([[1.0, -2.0], [-1.0, 1.5], [0.5, 2.0]])

    def step(env, action):
        return env.step(env.reset(starts.clone()).set("action", action))

    env = DMWMImaginationEnv(wm, action_spec=spec, sample=False)
    out, ref = step(env, oob.clone()), step(env, clipped)
    for key in ("belief", "state", "reward"):
        torch.testing.assert_close(out["next", key], ref["next", key], rtol=0, atol=0)
    torch.testing.assert_close(out["action"], oob)  # the input keeps the action as given
    # System 2 scores the transition with the action that acted
    scored = TransformedEnv(env, LogicConsistency(make_linn(wm)))
    consistency = [step(scored, a)["next", "logic", "consistency"] for a in (oob.clone(), clipped)]
    torch.testing.assert_close(consistency[0], consistency[1], rtol=0, atol=0)
    # inside the bounds the action's gradient is untouched; beyond a bound it has no effect
    action = torch.tensor([[0.5, 3.0]]).expand(3, ACTION).clone().requires_grad_()
    step(env, action)["next", "belief"].sum().backward()
    assert (action.grad[:, 0] != 0).all() and (action.grad[:, 1] == 0).all()
    # an unbounded spec does not clip
    free = DMWMImaginationEnv(wm, action_spec=Unbounded((ACTION,)), sample=False)
    torch.testing.assert_close(step(free, clipped)["next", "belief"], ref["next", "belief"])
    assert not torch.allclose(step(free, oob.clone())["next", "belief"], out["next", "belief"])


def test_action_bounds_follow_set_specs_from_env_and_to():
    env = DMWMImaginationEnv(make_world_model(), sample=False)
    env.set_specs_from_env(
        DMWMImaginationEnv(make_world_model(), action_spec=Bounded(-2.0, 2.0, (ACTION,)))
    )
    start = env.reset(make_starts(3))
    inside = env.step(start.clone().set("action", torch.full((3, ACTION), 1.5)))
    at_old_bound = env.step(start.clone().set("action", torch.ones(3, ACTION)))
    assert not torch.allclose(inside["next", "belief"], at_old_bound["next", "belief"])
    env.to("meta")  # every tensor the step reads moves with the env
    assert env.action_spec.device.type == "meta"
    assert {b.device.type for b in env.buffers()} == {"meta"}
    assert {p.device.type for p in env.parameters()} == {"meta"}


def test_logic_consistency_refuses_a_linn_of_other_sizes():
    wm = make_world_model()
    sizes = {"logic_dim": 8, "embed_hidden": 16, "op_hidden": 8, "depth": 2}
    env = logic_env(wm, LINN(wm.feature_dim, ACTION + 1, **sizes))
    with pytest.raises(ValueError, match=f"the LINN expects {ACTION + 1}-dim actions"):
        env.rollout(2, auto_reset=False, tensordict=make_starts(3))
    env = logic_env(wm, LINN(wm.feature_dim + 1, ACTION, **sizes))
    with pytest.raises(ValueError, match=f"the LINN expects {wm.feature_dim + 1}"):
        env.rollout(2, auto_reset=False, tensordict=make_starts(3))


# ---------------------------------------------------------------------- rollouts


def test_the_env_leaves_the_shared_linn_in_training_mode():
    """TorchRL's TransformedEnv puts its transforms in eval mode: not the LINN they share.

    DMWMLoss trains that LINN with the random AND / OR input swap of training mode; before the
    fix, building the imagination env switched it off for the whole run.
    """
    wm = make_world_model()
    linn = make_linn(wm)
    env = logic_env(wm, linn)
    assert linn.training and linn.and_op.training and not env.transform.training
    env.eval()
    assert linn.training
    linn.eval()
    env.train()
    assert not linn.training and env.transform.training
    linn.train()
    starts = make_starts(6)
    actor, _ = make_actor_value()
    data = rollout(env, actor, starts, 4)  # the scores keep LINN's deterministic order
    torch.testing.assert_close(
        data["next", "logic", "consistency"].squeeze(-1), batch_consistency(linn, data)
    )


@pytest.mark.parametrize("shape", [(6,), (2, 3)])
def test_rollout_batch_shapes(shape):
    wm = make_world_model()
    linn = make_linn(wm).eval()
    env = logic_env(wm, linn, depth0=True)
    actor, _ = make_actor_value()
    data = rollout(env, actor, make_starts(*shape), 5)
    assert data.batch_size == (*shape, 5)
    assert data["next", "reward"].shape == (*shape, 5, 1)
    assert data["next", "logic", "consistency"].shape == (*shape, 5, 1)
    assert data["next", "logic", "step"][(0,) * len(shape)].flatten().tolist() == [1, 2, 3, 4, 5]
    assert torch.isnan(data["logic", "consistency"][..., 0, :]).all()  # no transition at a reset
    assert_matches_batch(linn, data)


def test_raw_starts_roll_out_on_the_plain_env():
    env = DMWMImaginationEnv(make_world_model())
    actor, _ = make_actor_value()
    data = env.rollout(3, actor, auto_reset=False, tensordict=make_starts(4))
    assert data.batch_size == (4, 3)
    assert not data["next", "done"].any()


# ---------------------------------------------------------------------- LogicConsistency


@pytest.mark.parametrize("shaping", [0.0, 0.3])
def test_rollout_consistency_equals_batch_consistency(shaping):
    wm = make_world_model()
    linn = make_linn(wm).eval()
    env = logic_env(wm, linn, depth0=True, reward_shaping=shaping)
    actor, _ = make_actor_value()
    data = rollout(env, actor, make_starts(5), 9)  # H > depth + 1: the window wraps
    rollout_c = data["next", "logic", "consistency"][..., 0]
    torch.testing.assert_close(rollout_c, batch_consistency(linn, data), atol=1e-5, rtol=0)
    torch.testing.assert_close(
        data["next", "logic", "consistency_depth0"][..., 0],
        batch_consistency(linn, data, depth=0),
        atol=1e-5,
        rtol=0,
    )
    # the transform called on the rollout scores it in one batch, with the same numbers
    scored = LogicConsistency(linn)(data.clone())
    torch.testing.assert_close(
        scored["next", "logic", "consistency"][..., 0], rollout_c, atol=1e-5, rtol=0
    )


@pytest.mark.parametrize(
    "cross, fused, expect_fused",
    [
        ("lowrank", True, True),
        ("none", True, True),
        ("bilinear", True, False),
        ("lowrank", False, False),
    ],
)
def test_chain_paths_match_batch_consistency(cross, fused, expect_fused):
    wm = make_world_model()
    linn = LINN(
        wm.feature_dim,
        ACTION,
        logic_dim=8,
        embed_hidden=16,
        op_hidden=8,
        depth=DEPTH,
        cross=cross,
        cross_rank=3,
    ).eval()
    transform = LogicConsistency(linn, fused=fused)
    assert transform.fused == expect_fused  # the fused recursion or LINN.chain_last
    env = TransformedEnv(DMWMImaginationEnv(wm), transform)
    actor, _ = make_actor_value()
    data = rollout(env, actor, make_starts(5), 7)
    assert_matches_batch(linn, data)


def test_bf16_autocast_keeps_the_fused_chain():
    wm = make_world_model()
    linn = make_linn(wm).requires_grad_(False)  # as under DreamerActorLoss's hold_out_net
    transform = LogicConsistency(linn)
    env = TransformedEnv(DMWMImaginationEnv(wm), transform)
    actor, _ = make_actor_value()
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no fall-back warning
        with torch.autocast("cpu", torch.bfloat16):
            data = rollout(env, actor, make_starts(5), 6)
            expected = batch_consistency(linn, data)
    assert transform.fused
    consistency = data["next", "logic", "consistency"]
    assert consistency.dtype == torch.float32 and data["next", "reward"].dtype == torch.float32
    # bf16 rounding moved the scores by at most 9.1e-4 over 20 seeds (untrained sizes as here)
    torch.testing.assert_close(consistency[..., 0], expected, atol=3e-3, rtol=0)


def test_fused_scorer_falls_back_to_linn_operators_when_the_check_fails(monkeypatch):
    wm = make_world_model()
    linn = make_linn(wm).eval()
    monkeypatch.setattr(FusedConsistency, "check", lambda self, linn, seed=0: False)
    transform = LogicConsistency(linn)
    assert transform.fused
    env = TransformedEnv(DMWMImaginationEnv(wm), transform)
    actor, _ = make_actor_value()
    with pytest.warns(UserWarning, match="falling back to LINN's operators"):
        data = rollout(env, actor, make_starts(5), 6)
    assert not transform.fused
    assert_matches_batch(linn, data)


def test_fused_scorer_check_and_supported_forms():
    wm = make_world_model()
    sizes = dict(logic_dim=8, embed_hidden=16, op_hidden=8, depth=DEPTH)
    for cross in ("lowrank", "none"):
        linn = LINN(wm.feature_dim, ACTION, cross=cross, **sizes)
        assert FusedConsistency.supports(linn)
        assert FusedConsistency(linn).check(linn)
        for name in ("chain", "act2", "or_out"):  # a wrong fold is caught
            scorer = FusedConsistency(linn)
            scorer._fp32[name] = scorer._fp32[name] * 1.5
            assert not scorer.check(linn), name
        # a fold off by 3e-4 of itself (far above fp32 rounding) moves the scores by ~1.5e-5,
        # twice what a trained LINN's cosine rounding gave: the check passes it
        scorer = FusedConsistency(linn)
        scorer._fp32["or_out"] = scorer._fp32["or_out"] * (1 + 3e-4)
        assert scorer.check(linn)
    bilinear = LINN(wm.feature_dim, ACTION, logic_dim=8, embed_hidden=16, cross="bilinear")
    assert not FusedConsistency.supports(bilinear)


def test_window_survives_switching_autocast_mid_rollout():
    wm = make_world_model()
    linn = make_linn(wm).eval()
    env = logic_env(wm, linn)
    actor, _ = make_actor_value()

    def bf16(t):  # the fused window is rebuilt in the new compute dtype at each switch
        return torch.autocast("cpu", torch.bfloat16, enabled=t % 3 == 1)

    data = step_by_step(env, actor, make_starts(4), 8, bf16)
    assert_matches_batch(linn, data, atol=3e-3)  # rounding: at most 7.4e-4 over 20 seeds
    assert env.transform.fused and env.transform._scorer is not None


def test_window_survives_switching_gradient_mode_mid_rollout():
    wm = make_world_model()
    linn = make_linn(wm).eval()
    env = logic_env(wm, linn, reward_shaping=0.1)
    actor, _ = make_actor_value()
    # alternate: folded scorer's rings (no grad) <-> list of compositions (grad)
    data = step_by_step(env, actor, make_starts(4), 8, lambda t: torch.set_grad_enabled(t % 3 == 0))
    assert_matches_batch(linn, data)


def test_reset_clears_the_window():
    wm = make_world_model()
    linn = make_linn(wm).eval()
    env = logic_env(wm, linn)
    actor, _ = make_actor_value()
    starts = make_starts(4)
    torch.manual_seed(1)
    first = rollout(env, actor, starts, 6)
    torch.manual_seed(1)
    second = rollout(env, actor, starts, 6)
    torch.testing.assert_close(
        first["next", "logic", "consistency"], second["next", "logic", "consistency"]
    )
    # a continuation of the rollout keeps its window: steps 7.. extend the same chain
    more = env.rollout(3, actor, auto_reset=False, tensordict=step_mdp(second[..., -1]))
    assert more["next", "logic", "step"][0].flatten().tolist() == [7, 8, 9]
    both = torch.cat([second, more], -1)
    assert_matches_batch(linn, both)


def test_a_rollout_reads_its_step_counts_only_after_the_reset(monkeypatch):
    # continuing from its own last output the transform does not look at the step values: on a
    # GPU each look would wait for the device at every imagined step
    wm = make_world_model()
    env = logic_env(wm, make_linn(wm).eval())
    actor, _ = make_actor_value()
    reads, aminmax = [], torch.Tensor.aminmax

    def counted(self, *args, **kwargs):
        reads.append(tuple(self.shape))
        return aminmax(self, *args, **kwargs)

    monkeypatch.setattr(torch.Tensor, "aminmax", counted)
    data = rollout(env, actor, make_starts(4), 6)
    assert reads == [(4, 1)]  # the first step's, from the reset
    assert data["next", "logic", "step"][0].flatten().tolist() == [1, 2, 3, 4, 5, 6]
    assert_matches_batch(env.transform.linn, data)


def test_interleaved_rollouts_raise():
    wm = make_world_model()
    env = logic_env(wm, make_linn(wm).eval())
    actor, _ = make_actor_value()
    first, second = env.reset(make_starts(4)), env.reset(make_starts(4))
    first = env.step_mdp(env.step(actor(first)))
    second = env.step_mdp(env.step(actor(second)))
    with pytest.raises(RuntimeError, match="another rollout"):
        env.step(actor(first))


def test_reward_shaping_adds_lambda_log_consistency():
    wm = make_world_model()
    linn = make_linn(wm).eval()
    actor, _ = make_actor_value()
    starts, lam = make_starts(5), 0.7
    torch.manual_seed(3)
    plain = rollout(logic_env(wm, linn), actor, starts, 6)
    torch.manual_seed(3)
    shaped = rollout(logic_env(wm, linn, reward_shaping=lam), actor, starts, 6)
    consistency = shaped["next", "logic", "consistency"]
    torch.testing.assert_close(shaped["next", "state"], plain["next", "state"])
    torch.testing.assert_close(consistency, plain["next", "logic", "consistency"])
    torch.testing.assert_close(
        shaped["next", "reward"] - plain["next", "reward"],
        lam * torch.log(consistency),
        atol=1e-6,
        rtol=0,
    )


# ---------------------------------------------------------------------- DreamerActorLoss


def _losses(env, actor, value, horizon=5):
    actor_loss = DreamerActorLoss(actor, value, env, imagination_horizon=horizon)
    actor_loss.make_value_estimator(gamma=0.99, lmbda=0.95)
    return actor_loss, DreamerValueLoss(value)


@pytest.mark.parametrize("logic", [False, True])
@pytest.mark.parametrize("shape", [(6,), (2, 3)])
def test_dreamer_actor_and_value_losses_backpropagate(logic, shape):
    wm = make_world_model()
    linn = make_linn(wm)
    env = logic_env(wm, linn) if logic else DMWMImaginationEnv(wm)
    actor, value = make_actor_value()
    actor_loss, value_loss = _losses(env, actor, value)
    loss_td, fake_data = actor_loss(make_starts(*shape))
    loss_td["loss_actor"].backward()
    for name, p in actor.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name
    assert all(p.grad is None for p in wm.parameters())  # the env is held out of the graph
    assert fake_data.batch_size == (*shape, 5)
    value_td, _ = value_loss(fake_data)
    value_td["loss_value"].backward()
    for name, p in value.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name
    if logic:
        assert fake_data["next", "logic", "consistency"].shape == (*shape, 5, 1)
        assert all(p.grad is None for p in linn.parameters())


def test_reward_shaping_gradient_reaches_the_actor():
    wm = make_world_model()
    linn = make_linn(wm)
    actor, value = make_actor_value()
    with torch.no_grad():  # zero reward and value: the shaped term is the only signal
        for net in (wm.reward_net, value.module):
            net[-1].weight.zero_()
            net[-1].bias.zero_()
    starts = make_starts(6)
    for lam, expect in ((0.0, False), (0.5, True)):
        for p in actor.parameters():
            p.grad = None
        actor_loss, _ = _losses(logic_env(wm, linn, reward_shaping=lam), actor, value)
        actor_loss(starts)[0]["loss_actor"].backward()
        grads = torch.stack([p.grad.abs().sum() for p in actor.parameters()])
        assert bool((grads > 0).any()) == expect
        assert all(p.grad is None for p in linn.parameters())


# ---------------------------------------------------------------------- decoding


def test_decode_vector_observations():
    wm = make_world_model()
    env = DMWMImaginationEnv(wm)
    data = env.rollout(4, auto_reset=False, tensordict=env.reset(make_starts(3)))
    decoded = env.decode(data)
    assert decoded.shape == (3, 4, 5)
    with torch.no_grad():  # the decoder on each step's next latents
        torch.testing.assert_close(
            decoded, wm.decoder(data["next", "state"], data["next", "belief"])
        )
        start = wm.decoder(data["state"][:, 0], data["belief"][:, 0])
    full = decode_imagination(wm, data, include_start=True)
    assert full.shape == (3, 5, 5)
    torch.testing.assert_close(full[:, 0], start)
    torch.testing.assert_close(full[:, 1:], decoded)
    # chunks are put back in order (equal up to the GEMM's batch-size rounding)
    torch.testing.assert_close(decode_imagination(wm, data, chunk=5), decoded)
    for bad in (0, -1, 2.5):
        with pytest.raises(ValueError, match="chunk must be an int >= 1 or None"):
            decode_imagination(wm, data, chunk=bad)


@pytest.mark.pixels
def test_decode_pixels_to_uint8_frames():
    wm = DMWMWorldModel(
        (3, 64, 64),
        ACTION,
        cnn_channels=4,
        embedding_dim=128,
        belief_dim=BELIEF,
        state_dim=STATE,
        hidden_dim=BELIEF,
    )
    env = DMWMImaginationEnv(wm)
    data = env.rollout(3, auto_reset=False, tensordict=env.reset(make_starts(2)))
    frames = env.decode(data)
    assert frames.dtype == torch.uint8 and frames.shape == (2, 3, 3, 64, 64)
    with torch.no_grad():  # the decoder's [-0.5, 0.5] output mapped back to bit-depth pixels
        decoded = wm.decoder(data["next", "state"], data["next", "belief"])
    assert torch.equal(frames, postprocess_pixels(decoded, wm.bit_depth))
    full = decode_imagination(wm, data, include_start=True, chunk=2)
    assert full.shape == (2, 4, 3, 64, 64)
    assert torch.equal(full[:, 1:], frames)
    # decode=True writes the frames at every step, as the real env's "pixels"
    video_env = DMWMImaginationEnv(wm, decode=True)
    check_env_specs(video_env, tensordict=make_starts(2))
    data = video_env.rollout(2, auto_reset=False, tensordict=video_env.reset(make_starts(2)))
    assert data["next", "pixels"].dtype == torch.uint8
    # TorchRL's own DreamerDecoder transform works on the env's obs_decoder
    decoder_env = TransformedEnv(DMWMImaginationEnv(wm), DreamerDecoder())
    decoded = decoder_env.rollout(2, auto_reset=False, tensordict=decoder_env.reset(make_starts(2)))
    assert decoded["next", "reco_pixels"].shape == (2, 2, 3, 64, 64)
