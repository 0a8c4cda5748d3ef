import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_dmwm import DMWMWorldModel, make_env, make_policy
from torchrl_dmwm.envs import DMWMImaginationEnv
from torchrl_dmwm.planners import GradMPCPlanner

SIZES = dict(belief_dim=16, state_dim=4, hidden_dim=16, embedding_dim=16)


def make_planner(**kwargs):
    wm = DMWMWorldModel((5,), 1, **SIZES)
    env = DMWMImaginationEnv(wm)
    kwargs.setdefault("num_candidates", 32)
    kwargs.setdefault("planning_horizon", 5)
    kwargs.setdefault("optim_steps", 8)
    return GradMPCPlanner(env, **kwargs), wm


def starts(n=3):
    return TensorDict({"state": torch.randn(n, 4), "belief": torch.randn(n, 16).tanh()}, [n])


class TestGradMPC:
    def test_action_shape_bounds_and_no_parameter_grads(self):
        planner, wm = make_planner()
        out = planner(starts())
        assert out["action"].shape == (3, 1)
        assert out["action"].abs().max() <= 1
        assert all(p.grad is None for p in wm.parameters())

    @pytest.mark.parametrize("optimizer", ["adam", "sgd"])
    def test_gradient_ascent_improves_the_imagined_return(self, optimizer):
        torch.manual_seed(0)
        planner, _ = make_planner(
            optim_steps=0, warm_start=False, step_sizes=(0.5,), optimizer=optimizer
        )
        td = starts(4)
        torch.manual_seed(1)
        planner(td)
        no_steps = planner.imagined_return(td["state"], td["belief"], planner._plan)
        planner.optim_steps = 30
        torch.manual_seed(1)
        planner(td)
        optimised = planner.imagined_return(td["state"], td["belief"], planner._plan)
        assert (optimised > no_steps).all(), (no_steps, optimised)

    def test_best_candidate_is_taken(self):
        planner, _ = make_planner(optim_steps=0, warm_start=False)
        td = starts(2)
        torch.manual_seed(4)
        action = planner(td)["action"]
        torch.testing.assert_close(action, planner._plan[..., 0, :])
        torch.manual_seed(4)  # the same draws the planner made
        candidates = (0.3 * torch.randn(2, 32, 5, 1)).clamp(-1, 1)
        returns = planner.imagined_return(
            td["state"].unsqueeze(1).expand(2, 32, 4),
            td["belief"].unsqueeze(1).expand(2, 32, 16),
            candidates,
        )
        best = returns.argmax(-1)
        torch.testing.assert_close(planner._plan, candidates[torch.arange(2), best])

    @staticmethod
    def concave_planner(**kwargs):
        """A planner whose return peaks at ``a = 0.1`` inside the bounds (SGD, no warm start)."""
        planner, _ = make_planner(warm_start=False, optimizer="sgd", **kwargs)
        planner.imagined_return = lambda state, belief, a: -((a - 0.1) ** 2).sum((-1, -2))
        return planner

    def plan(self, planner, td, optim_steps):
        planner.optim_steps = optim_steps
        torch.manual_seed(2)
        planner(td)
        return planner._plan

    @pytest.mark.parametrize(
        "step_sizes, best_iterate",
        [
            ((0.25, 0.25, 1e4, 1e4), 2),  # two steps towards the peak, then overshooting ones
            ((0.25,), 4),  # every step improves: the final iterate is the best
        ],
    )
    def test_keep_best_takes_each_candidates_best_iterate(self, step_sizes, best_iterate):
        planner, td = self.concave_planner(step_sizes=step_sizes, keep_best=True), starts(4)
        first_draws = self.plan(planner, td, optim_steps=0)
        planned = self.plan(planner, td, optim_steps=4)
        # a step of 0.25 halves the distance to the peak (gradient -2 (a - 0.1)); the best
        # candidate stays the one that started closest
        expected = 0.1 + 0.5**best_iterate * (first_draws - 0.1)
        torch.testing.assert_close(planned, expected)

    def test_without_keep_best_the_last_iterates_are_taken(self):
        planner, td = self.concave_planner(step_sizes=(1e4,), keep_best=False), starts(4)
        first_draws = planner.imagined_return(None, None, self.plan(planner, td, optim_steps=0))
        planned = self.plan(planner, td, optim_steps=4)
        assert planned.abs().min() == 1  # thrown onto the bounds
        assert (planner.imagined_return(None, None, planned) < first_draws).all()

    def test_adam_moves_each_action_by_about_the_step_size(self):
        planner, _ = make_planner(
            num_candidates=1,
            optim_steps=1,
            step_sizes=(0.01,),
            init_std=0.0,
            warm_start=False,
            keep_best=False,  # the one stepped candidate, not the better of both
        )
        planner(starts(3))
        moved = planner._plan.abs()  # from the all-zero start: Adam's first step is η sign(g)
        assert moved.max() <= 0.01 + 1e-6 and moved.min() > 0.009

    def test_unknown_optimizer_raises(self):
        with pytest.raises(ValueError, match="optimizer must be one of"):
            make_planner(optimizer="newton")

    @pytest.mark.parametrize(
        "bad",
        [dict(step_sizes=(0.1, -0.01)), dict(init_std=-1.0), dict(gamma=1.5), dict(gamma=0.0)],
    )
    def test_out_of_range_step_sizes_noise_and_discount_raise(self, bad):
        with pytest.raises(ValueError, match="need step_sizes > 0, init_std >= 0 and 0 < gamma"):
            make_planner(**bad)

    def test_step_size_schedule(self):
        planner, _ = make_planner(optim_steps=40)
        sizes = [planner.step_size(i) for i in range(40)]
        assert sizes[:10] == [0.1] * 10 and sizes[10:20] == [0.01] * 10
        assert sizes[20:30] == [0.005] * 10 and sizes[30:] == [0.0001] * 10

    def test_warm_start_shifts_and_resets_at_episode_start(self):
        planner, _ = make_planner(optim_steps=0, init_std=0.0)
        td = starts(2)
        planner._plan = torch.linspace(-0.8, 0.8, 5).reshape(1, 5, 1).expand(2, 5, 1).clone()
        td["is_init"] = torch.tensor([[False], [True]])
        planner(td)
        expected = torch.tensor([-0.4, 0.0, 0.4, 0.8, 0.0])  # shifted, the centre appended
        torch.testing.assert_close(planner._plan[0, :, 0], expected)
        torch.testing.assert_close(planner._plan[1, :, 0], torch.zeros(5))

    def test_missing_key_raises(self):
        planner, _ = make_planner()
        with pytest.raises(KeyError, match="belief"):
            planner.planning(starts().exclude("belief"))

    def test_runs_as_the_acting_policy_on_the_real_env(self):
        env = make_env("cartpole-swingup", max_episode_steps=4, seed=0)
        wm = DMWMWorldModel.from_env(env, **SIZES)
        planner = GradMPCPlanner(
            DMWMImaginationEnv.from_world_model(wm, env),
            num_candidates=8,
            planning_horizon=3,
            optim_steps=2,
        )
        policy = make_policy(wm, planner, env.action_spec, exploration_noise=0.0)
        env.append_transform(policy.make_tensordict_primer())
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            rollout = env.rollout(4, policy)
        assert rollout["action"].shape == (4, 1)
        assert (rollout["belief"][1:].abs().sum(-1) > 0).all()


def test_imagined_return_discounts_rewards_and_the_bootstrap_value():
    from torchrl_dmwm.modules.actor_critic import make_value

    wm = DMWMWorldModel((5,), 1, **SIZES)
    value = make_value(state_dim=4, belief_dim=16, num_cells=8)
    with torch.no_grad():  # constant heads: reward c = 2, value v = 5
        for head, constant in ((wm.reward_net[-1], 2.0), (value.module[-1], 5.0)):
            head.weight.zero_()
            head.bias.fill_(constant)
    gamma, horizon = 0.9, 5
    planner = GradMPCPlanner(
        DMWMImaginationEnv(wm), planning_horizon=horizon, num_candidates=4, gamma=gamma, value=value
    )
    td = starts(3)
    returns = planner.imagined_return(td["state"], td["belief"], torch.rand(3, horizon, 1))
    expected = 2.0 * (1 - gamma**horizon) / (1 - gamma) + gamma**horizon * 5.0
    torch.testing.assert_close(returns, torch.full((3,), expected))


def test_imagined_return_is_the_discounted_return_of_a_mean_rollout_of_the_env():
    from torchrl_dmwm.modules.actor_critic import make_value

    torch.manual_seed(3)
    wm = DMWMWorldModel((5,), 1, **SIZES)  # random heads: the reward depends on the latent
    value = make_value(state_dim=4, belief_dim=16, num_cells=8)
    gamma, horizon = 0.8, 4
    env = DMWMImaginationEnv(wm, sample=False)
    planner = GradMPCPlanner(env, planning_horizon=horizon, gamma=gamma, value=value)
    td, actions = starts(3), torch.rand(3, horizon, 1) * 2 - 1
    with torch.no_grad():
        returns = planner.imagined_return(td["state"], td["belief"], actions)
        step = env.reset(td.clone())
        expected = torch.zeros(3)
        for k in range(horizon):  # r(s_{k+1}) of the prior mean after action k
            step = env.step(step.set("action", actions[:, k]))
            expected += gamma**k * step["next", "reward"].squeeze(-1)
            step = step["next"]
        expected += gamma**horizon * value(step["state"], step["belief"]).squeeze(-1)
    torch.testing.assert_close(returns, expected)


def test_an_unbounded_action_spec_plans_around_zero_with_unit_width():
    from torchrl.data import Unbounded

    wm = DMWMWorldModel((5,), 1, **SIZES)
    env = DMWMImaginationEnv(wm, action_spec=Unbounded((1,)))  # bounds: finfo's extremes
    planner = GradMPCPlanner(env, planning_horizon=3, num_candidates=500, optim_steps=0)
    scored, imagined_return = [], planner.imagined_return
    planner.imagined_return = lambda s, b, a: scored.append(a.detach()) or imagined_return(s, b, a)
    torch.manual_seed(0)
    planner(starts(4))
    (draws,) = scored  # init_std 0.3 x half width 1 around 0
    assert torch.isfinite(draws).all() and torch.isfinite(planner._plan).all()
    assert draws.mean().item() == pytest.approx(0.0, abs=0.01)
    assert draws.std().item() == pytest.approx(0.3, rel=0.05)


def test_float64_action_bounds_plan_and_act_in_the_models_float32():
    from torchrl.data import Bounded

    wm = DMWMWorldModel((5,), 1, **SIZES)
    spec = Bounded(-0.3, 0.3, (1,), dtype=torch.float64)  # an env without DoubleToFloat
    env = DMWMImaginationEnv(wm, action_spec=spec)
    assert env.action_spec.dtype == torch.float32
    td = starts(2)
    stepped = env.step(env.reset(td.clone()).set("action", torch.full((2, 1), 0.5)))
    assert stepped["next", "state"].dtype == torch.float32
    planner = GradMPCPlanner(env, planning_horizon=3, num_candidates=4, optim_steps=2)
    action = planner(td.clone())["action"]
    assert action.dtype == torch.float32 and action.abs().max() <= 0.3
    make_policy(wm, planner, spec)  # the float64 bounds are the planner's float32 ones


def test_value_bootstrap_accepts_the_value_operator_or_its_mlp():
    from tensordict.nn import TensorDictModule

    from torchrl_dmwm.modules.actor_critic import make_value

    value = make_value(state_dim=4, belief_dim=16, num_cells=8)
    with torch.no_grad():
        value.module[-1].bias.fill_(5.0)  # a value large enough to show in the return
    env = DMWMImaginationEnv(DMWMWorldModel((5,), 1, **SIZES))
    td, plan = starts(2), torch.zeros(2, 5, 1)
    returns = {}
    for name, v in (("operator", value), ("mlp", value.module), ("none", None)):
        planner = GradMPCPlanner(env, planning_horizon=5, num_candidates=8, value=v)
        returns[name] = planner.imagined_return(td["state"], td["belief"], plan)
    torch.testing.assert_close(returns["operator"], returns["mlp"])
    assert (returns["operator"] > returns["none"] + 1).all()  # gamma^H * ~5 added
    wrong = TensorDictModule(value.module, in_keys=["belief", "state"], out_keys=["v"])
    with pytest.raises(ValueError, match="must read \\['state', 'belief'\\]"):
        make_planner(value=wrong)
    # a value of another world model's sizes, or with several outputs, is named at once
    other = make_value(state_dim=8, belief_dim=16, num_cells=8)
    with pytest.raises(ValueError, match=r"does not take this world model's state \(4\) and"):
        make_planner(value=other)
    three = torch.nn.Bilinear(4, 16, 3)
    with pytest.raises(ValueError, match=r"must give \[N, 1\] values, got \(1, 3\)"):
        make_planner(value=three)


@pytest.mark.parametrize(
    ("entries", "message"),
    [
        ({"horizon": "3"}, "planning_horizon='3'"),
        ({"iterations": 1.5}, "optim_steps=1.5"),
        ({"keep_best": "false"}, "keep_best='false'"),
        ({"value_bootstrap": "false"}, "value_bootstrap='false': a bool"),
    ],
)
def test_from_config_refuses_entries_of_the_wrong_type(entries, message):
    wm = DMWMWorldModel((5,), 1, **SIZES)
    with pytest.raises(TypeError, match=message):
        GradMPCPlanner.from_config(entries, wm)


def test_an_imagination_env_with_a_batch_size_plans_within_its_bounds():
    env = DMWMImaginationEnv(DMWMWorldModel((5,), 1, **SIZES), batch_size=torch.Size([3]))
    planner = GradMPCPlanner(env, planning_horizon=4, num_candidates=8, optim_steps=2)
    action = planner(starts(3))["action"]
    assert action.shape == (3, 1) and action.abs().max() <= 1


def test_plans_under_inference_mode_as_under_no_grad():
    planner, _ = make_planner(warm_start=False)
    td = starts(2)
    torch.manual_seed(5)
    with torch.no_grad():
        expected = planner(td.clone())["action"]
    torch.manual_seed(5)
    with torch.inference_mode():
        action = planner(td.clone())["action"]
    torch.testing.assert_close(action, expected)


def test_a_planner_within_other_bounds_than_the_env_is_refused():
    from torchrl.data import Bounded

    wm = DMWMWorldModel((5,), 1, **SIZES)
    planner = GradMPCPlanner(DMWMImaginationEnv(wm), num_candidates=4, planning_horizon=2)
    pendulum = Bounded(-2.0, 2.0, shape=(1,))
    with pytest.raises(ValueError, match=r"plans within \[\[-1.0\], \[1.0\]\].*\[\[-2.0\]"):
        make_policy(wm, planner, pendulum, exploration_noise=0.0)
    bounded = GradMPCPlanner(DMWMImaginationEnv(wm, action_spec=pendulum), num_candidates=4)
    make_policy(wm, bounded, pendulum, exploration_noise=0.0)  # the same bounds: accepted


def test_actions_are_projected_on_the_bounds_the_env_has_now():
    from torchrl.data import Bounded

    wm = DMWMWorldModel((5,), 1, **SIZES)
    imagination = DMWMImaginationEnv(wm)
    planner = GradMPCPlanner(imagination, num_candidates=64, planning_horizon=2, optim_steps=0)
    imagination.set_specs_from_env(DMWMImaginationEnv(wm, action_spec=Bounded(-2.0, 2.0, (1,))))
    planner.init_std = 3.0  # draws beyond ±1 reach the ±2 bounds
    torch.manual_seed(8)
    action = planner(starts(64))["action"]
    torch.testing.assert_close(action, planner._plan[..., 0, :])  # not clipped to ±1
    assert action.abs().max() > 1 and action.abs().max() <= 2
    with pytest.raises(AttributeError, match="set the env's action spec"):
        planner.action_spec = Bounded(-1.0, 1.0, (1,))


def test_an_episode_start_plans_from_z_zero_as_the_policy_steps():
    # with is_init the first imagined transition is f(0, h, a), whatever the posterior state
    planner, _ = make_planner(warm_start=False)
    td = starts(2)
    td["is_init"] = torch.tensor([[True], [False]])
    zeroed = td.clone()
    zeroed["state"] = torch.zeros(2, 4)
    plans = []
    for batch in (td, zeroed):
        torch.manual_seed(6)
        planner(batch.clone())
        plans.append(planner._plan)
    torch.testing.assert_close(plans[0][0], plans[1][0])  # the episode start: the same plan
    assert not torch.allclose(plans[0][1], plans[1][1])  # mid-episode: the state counts
    assert "is_init" in planner.in_keys  # read without warm start too: declared


def test_candidates_centre_on_bounds_that_are_not_centred_on_zero():
    from torchrl.data import Bounded

    spec = Bounded(0.5, 1.0, shape=(1,))
    env = DMWMImaginationEnv(DMWMWorldModel((5,), 1, **SIZES), action_spec=spec)
    planner = GradMPCPlanner(env, planning_horizon=3, num_candidates=2000, optim_steps=0)
    scored, imagined_return = [], planner.imagined_return
    planner.imagined_return = lambda s, b, a: scored.append(a.detach()) or imagined_return(s, b, a)
    torch.manual_seed(7)
    planner(starts(1))
    # init_std 0.3 of the half width 0.25 around 0.75: within the bounds, not piled on 0.5
    (draws,) = scored
    assert draws.shape == (1, 2000, 3, 1)
    assert draws.min() >= 0.5 and draws.max() <= 1.0
    assert draws.mean().item() == pytest.approx(0.75, abs=0.01)
    assert draws.std().item() == pytest.approx(0.3 * 0.25, rel=0.05)
    del planner.imagined_return
    planner.init_std, planner.num_candidates = 0.0, 1
    planner.reset_plan()
    torch.testing.assert_close(planner(starts(1))["action"], torch.full((1, 1), 0.75))


def test_from_config_maps_the_scripts_planner_entries():
    from torchrl_dmwm.modules.actor_critic import make_value

    wm, value = DMWMWorldModel((5,), 1, **SIZES), make_value(state_dim=4, belief_dim=16)
    entries = {"horizon": 3, "candidates": 7, "iterations": 2, "init_std": 0.5}
    entries |= {"optimizer": "sgd", "keep_best": False}
    planner = GradMPCPlanner.from_config(entries, wm, value=value, gamma=0.9)
    got = (planner.planning_horizon, planner.num_candidates, planner.optim_steps)
    assert got + (planner.init_std, planner.optimizer, planner.keep_best) == (
        3,
        7,
        2,
        0.5,
        "sgd",
        False,
    )
    assert planner.gamma == 0.9 and planner.value is value.module
    assert planner.env.prior is wm.prior
    unbootstrapped = GradMPCPlanner.from_config({"value_bootstrap": False}, wm, value=value)
    assert unbootstrapped.value is None and unbootstrapped.num_candidates == 1000  # defaults
    with pytest.raises(ValueError, match="unknown planner entries \\['horizn'\\]"):
        GradMPCPlanner.from_config({"horizn": 3}, wm)
