import copy
import json
import math
import subprocess
import sys

import matplotlib.image
import numpy as np
import pytest
import torch
from omegaconf import OmegaConf
from tensordict import TensorDict

from torchrl_dmwm import GradMPCPlanner
from torchrl_dmwm.agent import DMWMAgent
from torchrl_dmwm.atomic_files import write_text_atomic
from torchrl_dmwm.envs import DMWMImaginationEnv, make_env
from torchrl_dmwm.evaluation import (
    EVALUATION_FILE,
    HEATMAP_FILE,
    collect_episodes,
    consistency_by_horizon,
    consistency_per_episode,
    episode_returns,
    evaluate_run,
    filter_posterior,
    find_runs,
    global_chain_diagnostic,
    imagination_video,
    logic_discrimination,
    logic_heatmap,
    observation_target,
    open_loop_error,
    posterior_transitions,
    regulariser_satisfaction,
    stack_episodes,
)
from torchrl_dmwm.evaluation.metrics import _posterior_starts, _spread, imagine
from torchrl_dmwm.evaluation.report import FIGURES, _return_curve, main
from torchrl_dmwm.evaluation.runs import checkpoint_planner, play_checkpoint
from torchrl_dmwm.modules.observation import postprocess_pixels, preprocess_pixels
from torchrl_dmwm.modules.policy import make_policy
from torchrl_dmwm.modules.world_model import DMWMWorldModel

WM = dict(belief_dim=16, hidden_dim=16, state_dim=4, embedding_dim=16)
WM_SMALL = dict(belief_dim=16, hidden_dim=16, state_dim=4)
DEPTH = 3
SIZES = dict(
    world_model=WM,
    linn=dict(logic_dim=8, depth=DEPTH, embed_hidden=16, op_hidden=16),
    actor=dict(num_cells=16, depth=2),
    value=dict(num_cells=16, depth=2),
)
STEPS = 25
ENV = dict(
    name="cartpole-swingup",
    from_pixels=False,
    action_repeat=8,
    image_size=64,
    max_episode_steps=STEPS,
)
LOW, HIGH = 1 / (1 + math.e), 1 / (1 + math.exp(-1))  # Sim range for kappa = 1


def _env(seed=0):
    return make_env(ENV["name"], seed=seed, action_repeat=8, max_episode_steps=STEPS)


@pytest.fixture(scope="module")
def trained():
    """A tiny (untrained) agent and 3 real deterministic episodes of it."""
    torch.manual_seed(0)
    env = _env(seed=1)
    agent = DMWMAgent.from_env(env, **SIZES)
    policy = make_policy(agent.world_model, agent.actor, agent.action_spec, exploration_noise=0)
    episodes = collect_episodes(env, policy, 3)
    return agent, episodes


class TestEpisodes:
    def test_collect_episodes(self, trained):
        agent, episodes = trained
        assert episodes.batch_size == (3, STEPS)
        assert episodes["mask"].all()
        assert episodes["is_init"][:, 0].all() and not episodes["is_init"][:, 1:].any()
        assert episodes["next", "truncated"][:, -1].all()
        rewards = episodes["next", "reward"].squeeze(-1).sum(-1)
        torch.testing.assert_close(episode_returns(episodes), rewards)
        # deterministic policy, same env seed: same episodes; the env itself is left unchanged
        env = _env(seed=1)
        policy = make_policy(agent.world_model, agent.actor, agent.action_spec, exploration_noise=0)
        again = collect_episodes(env, policy, 3)
        torch.testing.assert_close(again["action"], episodes["action"])
        assert "belief" not in env.full_state_spec.keys()

    def test_stack_episodes_pads_and_masks(self):
        short = TensorDict({"x": torch.ones(3, 2)}, [3])
        long = TensorDict({"x": torch.ones(5, 2)}, [5])
        stacked = stack_episodes([short, long])
        assert stacked.batch_size == (2, 5)
        assert stacked["mask"].sum(-1).tolist() == [3, 5]
        assert stacked["x"][0, 3:].abs().sum() == 0
        # padded steps do not count towards the return, whatever reward they hold
        padded = TensorDict(
            {
                ("next", "reward"): torch.tensor([[[1.0], [2.0], [100.0]], [[3.0], [4.0], [5.0]]]),
                "mask": torch.tensor([[True, True, False], [True, True, True]]),
            },
            [2, 3],
        )
        assert episode_returns(padded).tolist() == [3.0, 12.0]


class TestMetrics:
    @pytest.mark.parametrize("sample", [True, False])
    def test_imagine_rolls_the_prior_under_the_deterministic_actor(self, trained, sample):
        from torchrl.envs.utils import ExplorationType, set_exploration_type

        agent, _ = trained
        wm, actor = agent.world_model, agent.actor
        state = torch.randn(5, wm.state_dim)
        belief = torch.randn(5, wm.belief_dim).tanh()
        generator = torch.Generator().manual_seed(0)
        features, actions = imagine(wm, actor, state, belief, 3, sample=sample, generator=generator)
        assert features.shape == (5, 4, wm.feature_dim) and actions.shape == (5, 3, 1)
        assert wm.training and actor.training  # restored after the eval-mode rollout
        noise = torch.Generator().manual_seed(0)
        agent.eval()
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            torch.testing.assert_close(features[:, 0], torch.cat([belief, state], -1))
            for t in range(3):  # a_t from (z_t, h_t), then z_{t+1} ~ N(mean, std) of the prior
                action = actor(TensorDict({"state": state, "belief": belief}, [5]))["action"]
                mean, std, _, belief = wm.prior(state, belief, action)
                state = mean + torch.randn(mean.shape, generator=noise) * std if sample else mean
                torch.testing.assert_close(actions[:, t], action)
                torch.testing.assert_close(features[:, t + 1], torch.cat([belief, state], -1))
        agent.train()

    def test_consistency_by_horizon(self, trained):
        agent, episodes = trained
        out = consistency_by_horizon(agent, episodes, (2, 5, 40), starts_per_episode=4)
        assert sorted(out) == [2, 5, 40]
        for mean, std in out.values():
            assert LOW <= mean <= HIGH and math.isfinite(std) and std >= 0
        # one rollout serves every horizon: a prefix equals a shorter rollout (same seed)
        per_episode = consistency_per_episode(agent, episodes, (5, 40), starts_per_episode=4)
        alone = consistency_per_episode(agent, episodes, (5,), starts_per_episode=4)
        assert per_episode[5].shape == (3,)
        torch.testing.assert_close(per_episode[5], alone[5])
        # by horizon: mean and population std over the episodes' scores, each under its own H
        for horizon in (5, 40):
            scores = per_episode[horizon]
            assert out[horizon] == pytest.approx(
                (scores.mean().item(), scores.std(unbiased=False).item()), rel=1e-6
            )
        assert not torch.allclose(per_episode[5], per_episode[40])
        # the score of H = 5: C(phi^alpha) over the first 5 imagined steps from each start, in
        # LINN's deterministic order, averaged over an episode's 4 starts
        state, belief = _posterior_starts(agent.world_model, episodes, 4)
        generator = torch.Generator().manual_seed(0)
        with torch.no_grad():
            features, actions = imagine(
                agent.world_model, agent.actor, state, belief, 5, generator=generator
            )
            agent.linn.eval()
            chain = agent.linn.consistency(features, actions)
            agent.linn.train()
        torch.testing.assert_close(alone[5], chain.mean(-1).reshape(3, 4).mean(-1))
        # ... at the chain depth asked for
        shallow = consistency_per_episode(agent, episodes, (5,), starts_per_episode=4, depth=0)
        assert not torch.allclose(shallow[5], alone[5])
        # deterministic scores leave torch's global random stream (a training run's) alone
        rng = torch.get_rng_state()
        consistency_by_horizon(agent, episodes, (2, 5), starts_per_episode=4)
        filter_posterior(agent.world_model, episodes)
        assert torch.equal(torch.get_rng_state(), rng)
        # reproducible and restores the training flags
        agent.train()
        again = consistency_by_horizon(agent, episodes, (2, 5, 40), starts_per_episode=4)
        assert again == out and agent.linn.training and agent.world_model.training
        assert consistency_by_horizon(agent, episodes, 5, starts_per_episode=4) == {5: out[5]}
        for bad in ("25", (2.7,), (0, 5), (True,)):
            with pytest.raises(ValueError, match="horizons must be positive ints"):
                consistency_by_horizon(agent, episodes, bad)

    def test_open_loop_error_shapes(self, trained):
        agent, episodes = trained
        out = open_loop_error(agent.world_model, episodes, context=5, horizon=15)
        for key in ("obs_mse", "obs_mse_std", "reward_mse", "reward_mse_std"):
            assert out[key].shape == (15,) and torch.isfinite(out[key]).all()
        assert out["episodes"] == 3 and (out["obs_mse"] > 0).all()
        windows = open_loop_error(
            agent.world_model, episodes, context=5, horizon=10, windows_per_episode=3
        )
        assert windows["obs_mse"].shape == (10,)
        with pytest.raises(ValueError, match="at least context"):
            open_loop_error(agent.world_model, episodes, context=5, horizon=STEPS)

    def test_open_loop_error_exact_on_own_system_and_grows_with_perturbation(self):
        """Open-loop error is 0 on data generated by the model's own deterministic dynamics.

        The toy system is the world model's mean dynamics: after ``C`` arbitrary observations
        filtered by the posterior mean, observations and rewards are the decoder / reward head
        of the prior-mean rollout under fixed actions, generated here step by step from the
        modules (not through the code under test). A model reproducing the system exactly gives
        exactly 0 at every step (any off-by-one in actions or targets, or a sampled prior, would
        not); perturbing its transition model makes the error positive and larger with the
        perturbation.
        """
        torch.manual_seed(0)
        wm = DMWMWorldModel((5,), 2, **WM).eval()
        n, context, horizon = 4, 5, 30
        steps = context + horizon
        action = torch.rand(n, steps, 2) * 2 - 1
        obs = torch.zeros(n, steps, 5)
        reward = torch.zeros(n, steps, 1)
        obs[:, :context] = torch.randn(n, context, 5)
        is_init = torch.zeros(n, steps, 1, dtype=torch.bool)
        is_init[:, 0] = True
        with torch.no_grad():
            embedding, _ = wm.encoder(obs[:, :context])
            state, belief = torch.zeros(n, 4), torch.zeros(n, 16)
            for t in range(context):
                _, _, _, belief = wm.prior(state, belief, action[:, t])
                state, _, _ = wm.posterior(belief, embedding[:, t])
            for k in range(horizon):
                state, _, _, belief = wm.prior(state, belief, action[:, context + k])
                obs[:, context + k] = wm.decoder(state, belief)
                reward[:, context + k] = wm.reward_net(torch.cat([state, belief], -1))
        episodes = TensorDict(
            {
                "action": action,
                "is_init": is_init,
                ("next", "observation"): obs,
                ("next", "reward"): reward,
            },
            [n, steps],
        )
        wm.train()
        exact = open_loop_error(wm, episodes, context=context, horizon=horizon)
        assert exact["obs_mse"].shape == (horizon,)
        assert (exact["obs_mse"] == 0).all() and (exact["reward_mse"] == 0).all()
        assert wm.training  # flags restored
        errors = []
        for scale in (0.02, 0.1, 0.5):
            perturbed = copy.deepcopy(wm)
            generator = torch.Generator().manual_seed(1)
            with torch.no_grad():
                for p in perturbed.prior.parameters():
                    p.add_(scale * torch.randn(p.shape, generator=generator))
            out = open_loop_error(perturbed, episodes, context=context, horizon=horizon)
            assert (out["obs_mse"] > 0).all() and (out["reward_mse"] > 0).all()
            errors.append(float(out["obs_mse"].mean() + out["reward_mse"].mean()))
        assert errors[0] < errors[1] < errors[2]

    def test_open_loop_error_pixels_in_target_space(self):
        torch.manual_seed(0)
        wm = DMWMWorldModel(
            (3, 64, 64), 1, **{**WM, "embedding_dim": 128}, cnn_channels=4, bit_depth=5
        )
        n, steps = 2, 8
        pixels = torch.randint(0, 256, (n, steps, 3, 64, 64), dtype=torch.uint8)
        episodes = TensorDict(
            {
                "action": torch.rand(n, steps, 1) * 2 - 1,
                ("next", "pixels"): pixels,
                ("next", "reward"): torch.rand(n, steps, 1),
            },
            [n, steps],
        )
        out = open_loop_error(wm, episodes, context=2, horizon=4)
        # errors in the decoder's [-0.5, 0.5) space: against raw 0-255 pixels they would be ~1e4
        assert out["obs_mse"].shape == (4,) and (out["obs_mse"] > 0).all()
        assert (out["obs_mse"] < 1).all()
        target = observation_target(wm, pixels)
        assert target.dtype == torch.float32 and target.min() >= -0.5 and target.max() < 0.5
        # noise-free bit-depth targets: the decoder's training target without its noise
        torch.testing.assert_close(target, preprocess_pixels(pixels, 5, noise=False))
        assert torch.equal(target, observation_target(wm, pixels))

    def test_posterior_filter_mean_is_deterministic(self, trained):
        agent, episodes = trained
        a = filter_posterior(agent.world_model, episodes)["next", "features"]
        b = filter_posterior(agent.world_model, episodes)["next", "features"]
        assert a.shape == (3, STEPS, agent.world_model.feature_dim)
        torch.testing.assert_close(a, b)
        sampled = filter_posterior(agent.world_model, episodes, sample=True)
        assert sampled["next", "features"].shape == a.shape
        state_dim = agent.world_model.state_dim  # features = cat(belief, state): z is drawn
        assert not torch.allclose(
            sampled["next", "features"][..., -state_dim:], a[..., -state_dim:]
        )
        # [..., T] episodes: a [1, 3, T] batch filters as the [3, T] one
        grid = filter_posterior(agent.world_model, episodes.unsqueeze(0))["next", "features"]
        torch.testing.assert_close(grid[0], a)
        # episodes that do not fit the world model are named, not a torch error deep inside
        with pytest.raises(
            KeyError, match="the episodes have no entry \\('next', 'observation'\\)"
        ):
            consistency_by_horizon(agent, episodes.exclude(("next", "observation")), (3,))
        bad = episodes.clone()
        bad["action"] = torch.zeros(3, STEPS, 2)
        with pytest.raises(
            ValueError, match=r"'action' has shape \(2,\) per step, expected \(1,\)"
        ):
            filter_posterior(agent.world_model, bad)
        with pytest.raises(ValueError, match="open_loop_error: no episodes"):
            open_loop_error(agent.world_model, episodes[:0], context=2, horizon=3)

    def test_regularisers_and_global_chain(self, trained):
        agent, episodes = trained
        features, actions = posterior_transitions(agent.world_model, episodes)
        assert features.shape[:2] == (3, STEPS) and actions.shape[:2] == (3, STEPS - 1)
        # features_t -> features_{t+1} is made by action[t + 1] (as DMWMLoss pairs them)
        assert torch.equal(actions, episodes["action"][:, 1:])
        posterior = filter_posterior(agent.world_model, episodes)["next", "features"]
        torch.testing.assert_close(features, posterior)
        regs = regulariser_satisfaction(agent.linn, features, actions)
        assert sorted(regs) == sorted([f"r{i}" for i in range(1, 15)] + ["mean"])
        linn, training = agent.linn, agent.linn.training
        with torch.no_grad():  # W = every state, action and chain embedding (435 < 4096)
            linn.eval()
            v = linn.embed_state(features)
            m = linn.embed_action(features[:, :-1], actions)
            chains = linn.chain(linn.logic_and(v[:, :-1], m))[: DEPTH + 1]
            w = torch.cat([x.reshape(-1, linn.logic_dim) for x in (v, m, chains)])
            expected = {k: float(x) for k, x in linn.regularisers(w).items()}
            global_chain = linn.global_chain(features, actions)
            linn.train(training)
        assert w.shape[0] == 3 * STEPS + 3 * (STEPS - 1) * (DEPTH + 2)
        assert regs == pytest.approx({**expected, "mean": sum(expected.values()) / 14})
        assert linn.training == training
        small = regulariser_satisfaction(agent.linn, features, actions, max_vectors=16)
        assert small == regulariser_satisfaction(agent.linn, features, actions, max_vectors=16)
        assert small != regs and small != regulariser_satisfaction(
            agent.linn, features, actions, max_vectors=16, seed=1
        )
        chain = global_chain_diagnostic(agent.linn, features, actions)
        assert chain["mean"] == pytest.approx(global_chain.mean().item())
        assert chain["std"] == pytest.approx(global_chain.std(unbiased=False).item())

    def test_logic_discrimination(self, trained):
        class StepScorer(torch.nn.Module):
            """Scores a transition by how close it is to ``f_{t+1} = f_t + 1``."""

            kappa = 1.0

            def __init__(self, constant=None):
                super().__init__()
                self.constant = constant

            def consistency(self, features, actions):
                step = features[:, 1:] - features[:, :-1] - 1
                score = torch.sigmoid(-step.abs().sum(-1))
                return score if self.constant is None else torch.full_like(score, self.constant)

        features = torch.arange(6.0)[None, :, None] + 10 * torch.arange(8.0)[:, None, None]
        features = features.expand(8, 6, 3)
        actions = torch.zeros(8, 5, 1)
        # a true last transition scores 0.5, any other trajectory's final state far less
        exact = logic_discrimination(StepScorer(), features, actions, seed=3)
        assert exact["auc"] == 1.0 and exact["true"] == 0.5 and exact["mismatched"] < 1e-6
        assert exact["saturated"] == 0.0
        collapsed = logic_discrimination(StepScorer(HIGH), features, actions)
        assert collapsed["auc"] == 0.5 and collapsed["saturated"] == 1.0
        # every 3-step window of 2 trajectories: 2 x 4 samples, all told apart
        windows = logic_discrimination(StepScorer(), features[:2], actions[:2], window=3)
        assert windows["auc"] == 1.0 and windows["true"] == 0.5
        with pytest.raises(ValueError, match="window must be in"):
            logic_discrimination(StepScorer(), features, actions, window=7)
        # the same trajectory's earlier states (the current one included) also break f + 1
        own = logic_discrimination(StepScorer(), features, actions, mismatch="trajectory")
        assert own["auc"] == 1.0 and own["mismatched"] <= math.exp(-3) + 1e-6

        class SameTrajectoryScorer(StepScorer):
            """Only asks whether the next state lies near the current one (same trajectory)."""

            def consistency(self, features, actions):
                near = (features[:, 1:] - features[:, :-1]).abs().amax(-1) < 5
                return near.float()

        # it tells other trajectories apart but not the dynamics: only "trajectory" shows that
        near = SameTrajectoryScorer()
        assert logic_discrimination(near, features, actions)["auc"] == 1.0
        assert logic_discrimination(near, features, actions, mismatch="trajectory")["auc"] == 0.5
        with pytest.raises(ValueError, match="mismatch must be"):
            logic_discrimination(StepScorer(), features, actions, mismatch="episode")
        agent, episodes = trained
        real = logic_discrimination(agent.linn, *posterior_transitions(agent.world_model, episodes))
        features_real, actions_real = posterior_transitions(agent.world_model, episodes)
        training = agent.linn.training
        with torch.no_grad():
            true = agent.linn.eval().consistency(features_real, actions_real)[:, -1]
            agent.linn.train(training)
        assert real["true"] == pytest.approx(true.mean().item())
        with pytest.raises(ValueError, match="N >= 2 trajectories"):
            logic_discrimination(agent.linn, features[:1], actions[:1])

    @pytest.mark.parametrize("source", ["imagination", "posterior"])
    def test_logic_heatmap(self, trained, source):
        agent, episodes = trained
        heatmap = logic_heatmap(agent, episodes, source=source)
        assert heatmap.shape == (DEPTH, DEPTH) and heatmap.dtype == torch.float32
        assert ((heatmap >= LOW) & (heatmap <= HIGH)).all()
        features, actions = posterior_transitions(agent.world_model, episodes)
        training = agent.linn.training
        with torch.no_grad():
            posterior = agent.linn.eval().interpret(
                features[:, -(DEPTH + 1) :], actions[:, -DEPTH:]
            )
            agent.linn.train(training)
        if source == "posterior":  # the episodes' last α transitions
            torch.testing.assert_close(heatmap, posterior)
            return
        # α imagined steps from 4 posterior starts an episode, the prior noise seeded by seed
        assert not torch.allclose(heatmap, posterior)
        state, belief = _posterior_starts(agent.world_model, episodes, 4)
        with torch.no_grad():
            rollout = imagine(
                agent.world_model,
                agent.actor,
                state,
                belief,
                DEPTH,
                generator=torch.Generator().manual_seed(0),
            )
            imagined = agent.linn.eval().interpret(*rollout)
            agent.linn.train(training)
        torch.testing.assert_close(heatmap, imagined)
        other_seed = logic_heatmap(agent, episodes, source=source, seed=1)
        assert not torch.allclose(other_seed, heatmap)
        torch.testing.assert_close(logic_heatmap(agent, episodes, source=source), heatmap)


def test_window_indices_stay_on_the_episodes_device():
    """The spread of window starts is built where the episode lengths live (no CPU tensors)."""
    assert _spread(torch.tensor([5, 9], device="meta"), 3).device.type == "meta"
    assert torch.equal(_spread(torch.tensor([5, 9]), 3), torch.tensor([[0, 2, 4], [0, 4, 8]]))


def test_imagination_video():
    torch.manual_seed(0)
    wm = DMWMWorldModel((3, 64, 64), 1, cnn_channels=4, embedding_dim=128, **WM_SMALL)
    steps = 7
    episode = TensorDict(
        {
            "action": torch.rand(steps, 1) * 2 - 1,
            "is_init": torch.arange(steps)[:, None] == 0,
            ("next", "pixels"): torch.randint(0, 256, (steps, 3, 64, 64), dtype=torch.uint8),
        },
        [steps],
    )
    video = imagination_video(wm, episode, context=3)
    assert video.shape == (steps, 3, 64, 128) and video.dtype == torch.uint8
    assert torch.equal(video[..., :64], episode["next", "pixels"])  # real frames on the left
    # right: reconstructions of the filtered steps, then the open-loop prior with real actions
    post = filter_posterior(wm, episode[:3].unsqueeze(0))
    state, belief = post["next", "state"][0], post["next", "belief"][0]
    with torch.no_grad():
        reco = postprocess_pixels(wm.decoder(state, belief), wm.bit_depth)
        state, belief, predicted = state[-1:], belief[-1:], []
        for t in range(3, steps):  # each step's own action, from the prior mean
            state, _, _, belief = wm.prior(state, belief, episode["action"][t : t + 1])
            predicted.append(postprocess_pixels(wm.decoder(state, belief), wm.bit_depth))
    assert torch.equal(video[:3, ..., 64:], reco)
    assert torch.equal(video[3:, ..., 64:], torch.cat(predicted))
    with pytest.raises(ValueError, match="context must be in"):
        imagination_video(wm, episode, context=0)
    with pytest.raises(ValueError, match="pixel world model"):
        imagination_video(DMWMWorldModel((5,), 1, **WM_SMALL), episode)


# ------------------------------------------------------------------------------ run dirs, report
def make_run(
    root, algo, seed, *, horizon=15, depth=DEPTH, checkpoint=True, bonus=0.0, extra_config=None
):
    """A fake run directory with the training script's layout."""
    run = root / f"{algo}_H{horizon}_a{depth}_s{seed}"
    (run / "checkpoints").mkdir(parents=True)
    config = {
        "algo": algo,
        "env": ENV["name"],
        "obs": "state",
        "seed": seed,
        "imagination_horizon": horizon,
        "linn": {"depth": depth, "logic_dim": 8},
        **(extra_config or {}),
    }
    OmegaConf.save(OmegaConf.create(config), run / "config.yaml")
    history = [
        {
            "env_steps": 1000 * (i + 1),
            "episodes": 5 * (i + 1),
            "return_mean": 10.0 * i + seed + bonus,
            "return_std": 1.0,
        }
        for i in range(4)
    ]
    summary = {
        **{k: config[k] for k in ("algo", "env", "obs", "seed", "imagination_horizon")},
        "linn_depth": depth,
        "final_return": history[-1]["return_mean"],
        "best_return": history[-1]["return_mean"],
        "env_steps": 4000,
        "episodes": 20,
        "wall_time_s": 1.0,
        "consistency_by_horizon": {"10": 0.6 + 0.01 * seed, "30": 0.5},
        "eval_history": history,
    }
    (run / "summary.json").write_text(json.dumps(summary))
    if checkpoint:
        torch.manual_seed(seed)
        sizes = copy.deepcopy(SIZES)
        sizes["linn"]["depth"] = depth
        agent = DMWMAgent((5,), [-1.0], [1.0], **sizes)
        state = {"agent": agent.checkpoint(), "env": dict(ENV), "config": config, "step": 0}
        torch.save(state, run / "last.tmp")
        (run / "last.tmp").rename(run / "checkpoints" / "last.pt")
    return run


def _assert_png(path):
    image = matplotlib.image.imread(path)
    assert image.ndim == 3 and image.shape[0] > 50 and image.shape[1] > 50
    assert float(np.std(image)) > 0


class TestRuns:
    def test_evaluate_run_and_cache(self, tmp_path):
        run = make_run(tmp_path, "dmwm_ac", 0)
        kwargs = dict(n_episodes=2, horizons=(2, 5), starts_per_episode=2)
        result = evaluate_run(run, **kwargs)
        assert (run / EVALUATION_FILE).is_file() and (run / HEATMAP_FILE).is_file()
        assert result["heatmap"].shape == (DEPTH, DEPTH)
        assert set(result["consistency_by_horizon"]) == {"2", "5"}
        assert len(result["consistency_by_horizon"]["5"]["per_episode"]) == 2
        assert len(result["open_loop"]["obs_mse"]) == STEPS - 5  # clipped to the episodes
        assert result["params"]["seed"] == 10_000 and result["algo"] == "dmwm_ac"
        discrimination = result["logic_discrimination"]
        assert set(discrimination) == {"auc", "true", "mismatched", "saturated"}
        mtime = (run / EVALUATION_FILE).stat().st_mtime_ns
        cached = evaluate_run(run, **kwargs)
        assert (run / EVALUATION_FILE).stat().st_mtime_ns == mtime
        assert cached["wall_time_s"] == result["wall_time_s"]
        np.testing.assert_array_equal(cached["heatmap"], result["heatmap"])
        evaluate_run(run, **kwargs, force=True)
        assert (run / EVALUATION_FILE).stat().st_mtime_ns != mtime
        # a damaged heatmap is a cache miss, recomputed without force=True
        (run / HEATMAP_FILE).write_bytes((run / HEATMAP_FILE).read_bytes()[:100])
        with pytest.warns(UserWarning, match="is unreadable"):
            again = evaluate_run(run, **kwargs)
        np.testing.assert_array_equal(again["heatmap"], result["heatmap"])
        np.testing.assert_array_equal(np.load(run / HEATMAP_FILE), result["heatmap"])
        assert sorted(p.name for p in run.glob(".*.tmp")) == []

    def test_evaluate_run_refuses_a_damaged_checkpoint_and_keeps_the_gpu_seeds(
        self, tmp_path, monkeypatch
    ):
        run = make_run(tmp_path, "dmwm_ac", 0)
        seeded = []
        monkeypatch.setattr(torch.cuda, "manual_seed_all", lambda seed: seeded.append(seed))
        evaluate_run(run, n_episodes=1, horizons=(2,), starts_per_episode=1)
        assert seeded == []  # the CPU generator only, restored afterwards
        last = run / "checkpoints" / "last.pt"
        data = bytearray(last.read_bytes())
        data[len(data) // 2] ^= 0xFF  # one flipped byte inside the weights
        last.write_bytes(bytes(data))
        with pytest.raises(ValueError, match=f"{last} is not a readable checkpoint .*CRC-32"):
            evaluate_run(run, n_episodes=1, horizons=(2,), starts_per_episode=1, force=True)
        with pytest.raises(ValueError, match="CRC-32"):
            DMWMAgent.from_checkpoint(last)

    def test_one_step_episodes_are_evaluated_without_posterior_transitions(self, tmp_path):
        run = make_run(tmp_path, "dmwm_ac", 0)
        last = run / "checkpoints" / "last.pt"
        state = torch.load(last, weights_only=False)
        state["env"]["max_episode_steps"] = 1
        torch.save(state, last)
        result = evaluate_run(run, n_episodes=2, horizons=(2,), starts_per_episode=1)
        assert result["episode_length"] == {"min": 1, "max": 1}
        assert result["regularisers"] is None and result["global_chain"] is None
        assert "logic_discrimination" not in result
        assert math.isfinite(result["consistency_by_horizon"]["2"]["mean"])
        out = tmp_path / "report"
        assert main([str(run), "--out", str(out), "--episodes", "2"]) == 0

    def test_play_checkpoint_acts_with_the_given_module(self, tmp_path):
        run = make_run(tmp_path, "dmwm_ac", 0)
        checkpoint = torch.load(run / "checkpoints" / "last.pt", weights_only=False)
        _, by_actor = play_checkpoint(checkpoint, 1, seed=3)

        def planner(agent, env):
            imagination = DMWMImaginationEnv.from_world_model(agent.world_model, env)
            return GradMPCPlanner(
                imagination, planning_horizon=2, num_candidates=4, optim_steps=1, value=agent.value
            )

        torch.manual_seed(0)
        _, by_planner = play_checkpoint(checkpoint, 1, seed=3, acting=planner)
        assert by_planner["mask"].sum() == by_actor["mask"].sum() == STEPS
        actions = by_planner["action"][by_planner["mask"]]
        assert actions.abs().max() <= 1 and not torch.allclose(actions, by_actor["action"][0])
        # the same env seed: the first observation is shared, the actions are the planner's
        assert torch.equal(by_planner["observation"][0, 0], by_actor["observation"][0, 0])

    def test_play_checkpoint_with_exploration_noise_plays_the_exploration_policy(self, tmp_path):
        run = make_run(tmp_path, "dmwm_ac", 0)
        checkpoint = torch.load(run / "checkpoints" / "last.pt", weights_only=False)

        def actions(noise):
            torch.manual_seed(7)
            _, episodes = play_checkpoint(checkpoint, 1, seed=3, exploration_noise=noise)
            return episodes["action"][0]

        deterministic = play_checkpoint(checkpoint, 1, seed=3)[1]["action"][0]
        sampled, noisy = actions(0.0), actions(10.0)
        assert torch.equal(sampled, actions(0.0))  # samples from torch's global generator
        assert not torch.allclose(sampled, deterministic)
        assert noisy.abs().max() <= 1  # projected onto the action spec
        assert (noisy.abs() > 0.9).float().mean() > 0.8  # std 10: nearly always at a bound
        assert (sampled.abs() > 0.9).float().mean() < (noisy.abs() > 0.9).float().mean()
        # the run's own sample_posterior by default; False acts from the posterior mean
        torch.manual_seed(7)
        from_mean = play_checkpoint(
            checkpoint, 1, seed=3, exploration_noise=0.0, sample_posterior=False
        )[1]["action"][0]
        assert not torch.allclose(from_mean, sampled)
        checkpoint["config"]["sample_posterior"] = False
        assert torch.equal(actions(0.0), from_mean)

    def test_a_dmwm_gd_run_is_evaluated_with_its_planner(self, tmp_path):
        tiny = {"horizon": 2, "candidates": 4, "iterations": 1, "value_bootstrap": False}
        config = {"planner": tiny, "actor_critic": {"gamma": 0.9}}
        run = make_run(tmp_path, "dmwm_gd", 0, extra_config=config)
        checkpoint = torch.load(run / "checkpoints" / "last.pt", weights_only=False)
        assert checkpoint_planner(checkpoint) is not None
        agent = DMWMAgent.from_checkpoint(checkpoint)
        planner = checkpoint_planner(checkpoint)(agent, _env())
        assert (planner.planning_horizon, planner.num_candidates, planner.optim_steps) == (2, 4, 1)
        assert planner.gamma == 0.9 and planner.value is None
        torch.manual_seed(123)
        before = torch.get_rng_state()
        result = evaluate_run(run, n_episodes=1, horizons=(2,), starts_per_episode=2)
        assert torch.equal(torch.get_rng_state(), before)  # the global generator is untouched
        assert result["acting"] == "planner"
        torch.manual_seed(10_000)  # evaluate_run seeds the candidates' draws with the env seed
        _, by_planner = play_checkpoint(
            checkpoint, 1, 10_000, acting=checkpoint_planner(checkpoint)
        )
        _, by_actor = play_checkpoint(checkpoint, 1, 10_000)
        by = {"planner": by_planner, "actor": by_actor}
        returns = {k: float(episode_returns(v)[0]) for k, v in by.items()}
        assert result["returns"]["per_episode"] == pytest.approx([returns["planner"]])
        assert returns["planner"] != returns["actor"]
        ac_run = make_run(tmp_path, "dmwm_ac", 1)
        ac = torch.load(ac_run / "checkpoints" / "last.pt", weights_only=False)
        assert checkpoint_planner(ac) is None

    def test_find_runs_searches_sweep_dirs(self, tmp_path):
        a = make_run(
            tmp_path / "multirun" / "2025-01-01" / "12-00-00", "dreamer", 0, checkpoint=False
        )
        b = make_run(
            tmp_path / "multirun" / "2025-01-01" / "12-00-00", "dreamer", 1, checkpoint=False
        )
        (tmp_path / "multirun" / "2025-01-01" / "12-00-00" / "multirun.yaml").write_text("{}")
        with pytest.warns(UserWarning, match="x.yaml does not exist; skipped"):
            found = find_runs(
                [tmp_path / "multirun" / "2025-01-01", a, tmp_path / "multirun" / "x.yaml"]
            )
        assert found == [a, b]
        assert find_runs(str(a)) == [a]  # one path alone, not its characters
        # a run killed before its summary: found by its checkpoint
        killed = make_run(tmp_path / "sweep", "dmwm_ac", 2)
        (killed / "summary.json").unlink()
        assert find_runs([tmp_path / "sweep"]) == [killed]

    def test_report_cli_two_runs(self, tmp_path):
        runs = [make_run(tmp_path, "dmwm_ac", 0, bonus=5.0), make_run(tmp_path, "dreamer", 0)]
        out = tmp_path / "report"
        args = [*map(str, runs), "--out", str(out), "--episodes", "2", "--horizons", "2", "5"]
        assert main(args) == 0
        text = (out / "report.md").read_text()
        for run in runs:
            assert str(run) in text
        assert "H=2" in text and "H=5" in text
        # each run's row holds its own final and best return (dmwm_ac's 5 higher)
        for algo, final in (("dmwm_ac", "35.0"), ("dreamer", "30.0")):
            lines = text.splitlines()
            (row,) = [line for line in lines if line.startswith("| `") and algo in line]
            cells = [c.strip() for c in row.strip("|").split("|")]
            assert cells[1] == algo and cells[7:11] == [final, final, "4000", "20"], row
        assert "discrimination AUC" in text
        for name in (
            "returns_env_steps",
            "returns_episodes",
            "consistency",
            "open_loop",
            "heatmap",
        ):
            _assert_png(out / FIGURES[name])
            assert f"]({FIGURES[name]})" in text
        # the module entry point, from the cached evaluations
        out2 = tmp_path / "report2"
        done = subprocess.run(
            [sys.executable, "-m", "torchrl_dmwm.evaluation.report", *args[:2], "--out", str(out2)]
            + ["--no-eval"],
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert done.returncode == 0, done.stderr
        assert (out2 / "report.md").read_text().count("dmwm_ac") >= 1
        _assert_png(out2 / FIGURES["heatmap"])

    def test_report_notes_config_differences_but_not_bookkeeping(self, tmp_path):
        resumed = {"resume": "runs/x", "progress": False, "batch_size": 16}
        runs = [
            make_run(tmp_path / "a", "dmwm_ac", 0, checkpoint=False, extra_config=resumed),
            make_run(
                tmp_path / "a", "dreamer", 0, checkpoint=False, extra_config={"batch_size": 16}
            ),
        ]
        out = tmp_path / "report"
        assert main([*map(str, runs), "--out", str(out), "--no-eval"]) == 0
        assert "configs also differ" not in (out / "report.md").read_text()
        other = make_run(
            tmp_path / "b", "dreamer", 1, checkpoint=False, extra_config={"batch_size": 50}
        )
        assert main([*map(str, runs), str(other), "--out", str(out), "--no-eval"]) == 0
        assert "the configs also differ in `batch_size`." in (out / "report.md").read_text()

    def test_report_sweeps_from_summaries(self, tmp_path):
        runs = [
            make_run(tmp_path, "dmwm_ac", seed, horizon=h, depth=d, checkpoint=False)
            for seed in (0, 1)
            for h, d in ((15, 3), (30, 3), (30, 10))
        ]
        out = tmp_path / "report"
        assert main([str(tmp_path), "--out", str(out), "--no-eval"]) == 0
        text = (out / "report.md").read_text()
        assert all(str(run) in text for run in runs)
        for name in ("returns_env_steps", "consistency", "sweep_horizon", "sweep_depth"):
            _assert_png(out / FIGURES[name])
        assert not (out / FIGURES["heatmap"]).exists()  # nothing evaluated
        assert "0.605 ± 0.005" in text  # H=10 consistency from summary.json, over 2 seeds

    def test_one_value_gets_no_spread(self, tmp_path):
        # one seed per H: the sweep row is the bare mean, not "± 0.0"
        for h in (15, 30):
            make_run(tmp_path / "runs", "dmwm_ac", 0, horizon=h, checkpoint=False)
        out = tmp_path / "report"
        assert main([str(tmp_path / "runs"), "--out", str(out), "--no-eval"]) == 0
        text = (out / "report.md").read_text()
        assert "H=15: 30.0, H=30: 30.0" in text and "± 0.0" not in text

    def test_return_curve_spread_only_where_two_seeds_reach(self):
        def run(steps):
            history = [{"env_steps": s, "return_mean": float(s), "return_std": 1.0} for s in steps]
            return {"summary": {"eval_history": history}}

        curve = _return_curve([run([1, 2, 3]), run([1, 2])], "env_steps")
        np.testing.assert_array_equal(curve["mean"], [1, 2, 3])
        np.testing.assert_array_equal(curve["std"][:2], [0, 0])
        assert math.isnan(curve["std"][2])  # only the first seed reaches step 3


def test_write_text_atomic_leaves_the_previous_file_whole_on_a_failed_write(tmp_path):
    path = tmp_path / "summary.json"
    write_text_atomic(path, '{"final_return": 1.0}')
    assert json.loads(path.read_text()) == {"final_return": 1.0}
    with pytest.raises(UnicodeEncodeError):
        write_text_atomic(path, '{"final_return": "\ud800"}')  # cannot be encoded: the write fails
    assert json.loads(path.read_text()) == {"final_return": 1.0}
    assert [p.name for p in tmp_path.iterdir()] == ["summary.json"]  # no temporary file left
