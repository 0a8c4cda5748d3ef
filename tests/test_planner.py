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

    def test_gradient_ascent_improves_the_imagined_return(self):
        torch.manual_seed(0)
        planner, _ = make_planner(optim_steps=0, warm_start=False, step_sizes=(0.5,))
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

    @pytest.mark.parametrize("keep_best", [True, False])
    def test_keep_best_is_never_worse_than_the_first_draws(self, keep_best):
        # A concave return with its peak inside the bounds, and SGD steps far too large for it:
        # every step throws the candidates onto the bounds, where the return is lower.
        planner, _ = make_planner(warm_start=False, optimizer="sgd", step_sizes=(1e4,))
        planner.keep_best = keep_best
        planner.imagined_return = lambda state, belief, a: -((a - 0.1) ** 2).sum((-1, -2))
        td = starts(4)
        planner.optim_steps = 0
        torch.manual_seed(2)
        planner(td)
        first_draws = planner.imagined_return(None, None, planner._plan)
        planner.optim_steps = 4
        torch.manual_seed(2)
        planner(td)
        planned = planner.imagined_return(None, None, planner._plan)
        if keep_best:
            torch.testing.assert_close(planned, first_draws)  # the steps only made it worse
        else:
            assert (planned < first_draws).all() and planner._plan.abs().min() == 1

    def test_adam_moves_each_action_by_at_most_the_step_size(self):
        planner, _ = make_planner(
            num_candidates=1, optim_steps=1, step_sizes=(0.01,), init_std=0.0, warm_start=False
        )
        planner.keep_best = False  # the one stepped candidate, not the better of both
        planner(starts(3))
        moved = planner._plan.abs()  # from the all-zero start
        assert moved.max() <= 0.01 + 1e-6 and moved.max() > 0.009
        with pytest.raises(ValueError, match="optimizer must be one of"):
            make_planner(optimizer="newton")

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
        expected = torch.linspace(-0.8, 0.8, 5)[1:]
        torch.testing.assert_close(planner._plan[0, :4, 0], expected)
        torch.testing.assert_close(planner._plan[1, :, 0], torch.zeros(5))

    def test_missing_key_raises(self):
        planner, _ = make_planner()
        with pytest.raises(KeyError, match="belief"):
            planner.planning(starts().exclude("belief"))

    def test_runs_as_the_acting_policy_on_the_real_env(self):
        env = make_env("cartpole-swingup", max_episode_steps=4, seed=0)
        wm = DMWMWorldModel.from_env(env, **SIZES)
        planner = GradMPCPlanner(
            DMWMImaginationEnv(wm), num_candidates=8, planning_horizon=3, optim_steps=2
        )
        policy = make_policy(wm, planner, env.action_spec, exploration_noise=0.0)
        env.append_transform(policy.make_tensordict_primer())
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            rollout = env.rollout(4, policy)
        assert rollout["action"].shape == (4, 1)
        assert (rollout["belief"][1:].abs().sum(-1) > 0).all()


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
