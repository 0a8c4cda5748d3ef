import pytest
import torch
from tensordict.nn import TensorDictSequential
from torchrl.collectors import Collector
from torchrl.envs import DoubleToFloat, GymEnv, InitTracker, StepCounter, TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_dmwm.modules.actor_critic import make_actor
from torchrl_dmwm.modules.policy import make_policy
from torchrl_dmwm.modules.world_model import DMWMWorldModel

SIZES = dict(belief_dim=16, state_dim=4, hidden_dim=16, embedding_dim=16)


def make_setup(max_steps=5, exploration_noise=0.3):
    env = TransformedEnv(GymEnv("Pendulum-v1"), DoubleToFloat())
    env.append_transform(InitTracker())
    env.append_transform(StepCounter(max_steps))
    wm = DMWMWorldModel.from_env(env, **SIZES)
    actor = make_actor(env.action_spec, state_dim=4, belief_dim=16, num_cells=16)
    policy = make_policy(wm, actor, env.action_spec, exploration_noise=exploration_noise)
    env.append_transform(policy.make_tensordict_primer())
    return env, wm, policy


class TestPolicy:
    def test_collector_two_episodes_resets_recurrent_state(self):
        env, wm, policy = make_setup(max_steps=5)
        collector = Collector(env, policy, frames_per_batch=10, total_frames=10)
        data = next(iter(collector))
        collector.shutdown()
        is_init = data["is_init"].squeeze(-1)
        assert is_init.tolist() == [True, False, False, False, False] * 2
        belief = data["belief"]
        # zero belief at each episode start, non-zero inside an episode
        assert (belief[is_init] == 0).all()
        assert (belief[~is_init].abs().sum(-1) > 0).all()
        # the carried belief is the policy's next belief inside an episode
        torch.testing.assert_close(data["next", "belief"][:4], belief[1:5])
        # the next belief is computed from the action actually executed (noise included), from
        # z = 0 at an episode's first step
        carried = data["state"] * (~data["is_init"]).float()
        with torch.no_grad():
            expected = wm.prior(carried, data["belief"], data["action"])[3]
        torch.testing.assert_close(data["next", "belief"], expected)
        # ... so the world model's training rollout computes the same belief after a_0
        episode = data[:5].clone()
        episode["next", "reward"] = episode["next", "reward"].float()
        with torch.no_grad():
            trained = wm(episode.unsqueeze(0))
        torch.testing.assert_close(trained["next", "belief"][0, 0], data["next", "belief"][0])
        # nothing heavy is stored
        assert "encoded_latents" not in data.keys()
        assert data["action"].abs().max() <= 2.0  # Pendulum bounds

    def test_the_posterior_reads_the_observation(self):
        env, wm, policy = make_setup()
        td = env.reset()
        td["belief"] = torch.randn_like(td["belief"]).tanh()
        other = td.clone()
        other["observation"] = td["observation"] + 1.0
        with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
            states = [policy(t.clone())["state"] for t in (td, other)]
            wm.encoder.eval()
            embedding = wm.encoder(td["observation"])[0]
            mean = wm.posterior(td["belief"], embedding)[0]
        torch.testing.assert_close(states[0], mean)
        assert (states[0] - states[1]).abs().max() > 1e-3

    def test_pixels_are_encoded_without_the_training_noise(self):
        from tensordict import TensorDict
        from torchrl.data import Bounded

        spec = Bounded(-1.0, 1.0, shape=(1,))
        wm = DMWMWorldModel((3, 64, 64), 1, cnn_channels=4, **{**SIZES, "embedding_dim": 128})
        actor = make_actor(spec, state_dim=4, belief_dim=16, num_cells=16)
        policy = make_policy(wm, actor, spec, exploration_noise=0.0)
        td = TensorDict(
            {
                "pixels": torch.randint(0, 256, (2, 3, 64, 64), dtype=torch.uint8),
                "state": torch.zeros(2, 4),
                "belief": torch.randn(2, 16).tanh(),
                "is_init": torch.zeros(2, 1, dtype=torch.bool),
            },
            [2],
        )
        wm.train()  # as during training: the encoder's dequantisation noise is on
        with torch.no_grad():
            assert not torch.equal(wm.encoder(td["pixels"])[0], wm.encoder(td["pixels"])[0])
            with set_exploration_type(ExplorationType.DETERMINISTIC):
                states = [policy(td.clone())["state"] for _ in range(2)]
            wm.encoder.eval()
            mean = wm.posterior(td["belief"], wm.encoder(td["pixels"])[0])[0]
            wm.encoder.train()
        torch.testing.assert_close(states[0], states[1], rtol=0, atol=0)
        torch.testing.assert_close(states[0], mean)
        assert wm.encoder.training  # left in the mode it had

    def test_noise_only_when_exploring_and_actions_clipped(self):
        env, _, policy = make_setup(exploration_noise=10.0)
        td = env.reset()
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            a1 = policy(td.clone())["action"]
            a2 = policy(td.clone())["action"]
        torch.testing.assert_close(a1, a2)
        # the posterior filter (encoder, posterior) takes the mean under the other types too
        filter_posterior = TensorDictSequential(*policy.module[:2])
        for other in (ExplorationType.MODE, ExplorationType.MEAN, ExplorationType.MEDIAN):
            with set_exploration_type(other):
                s1, s2 = (
                    filter_posterior(td.clone())["state"],
                    filter_posterior(td.clone())["state"],
                )
            torch.testing.assert_close(s1, s2)
        with set_exploration_type(ExplorationType.RANDOM):
            noisy = torch.stack([policy(td.clone())["action"] for _ in range(20)])
        assert noisy.std() > 0.5
        assert noisy.abs().max() <= 2.0  # projected onto the action spec
        assert (noisy.abs() == 2.0).any()

    def test_sample_posterior_off_explores_from_the_posterior_mean(self):
        env, wm, policy = make_setup()
        td = env.reset()
        policy_mean = make_policy(
            wm, policy.module[2], env.action_spec, exploration_noise=0.3, sample_posterior=False
        )
        filter_sample = TensorDictSequential(*policy.module[:2])
        filter_mean = TensorDictSequential(*policy_mean.module[:2])
        with set_exploration_type(ExplorationType.RANDOM):
            sampled = torch.stack([filter_sample(td.clone())["state"] for _ in range(10)])
            means = torch.stack([filter_mean(td.clone())["state"] for _ in range(10)])
            # the actor and the noise still draw
            actions = torch.stack([policy_mean(td.clone())["action"] for _ in range(10)])
        assert sampled.std(0).min() > 0
        assert (means == means[0]).all()
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            torch.testing.assert_close(means[0], filter_sample(td.clone())["state"])
        assert actions.std(0).min() > 0

    def test_action_spec_mismatch_raises(self):
        env, wm, _ = make_setup()
        actor = make_actor(env.action_spec, state_dim=4, belief_dim=16, num_cells=16)
        from torchrl.data import Bounded

        with pytest.raises(ValueError, match="action spec has 3 dims"):
            make_policy(wm, actor, Bounded(-1.0, 1.0, (3,)))
        # an actor built on other bounds than the env's would never reach the env's range
        with pytest.raises(
            ValueError, match=r"the actor acts within \[\[-2.0\], \[2.0\]\].*\[\[-1.0\], \[1.0\]\]"
        ):
            make_policy(wm, actor, Bounded(-1.0, 1.0, (1,)))
        policy = make_policy(wm, actor, env.action_spec)
        env.append_transform(policy.make_tensordict_primer())
        td = env.reset()
        td["observation"] = torch.zeros(5)  # Pendulum's are 3-dim
        with pytest.raises(ValueError, match=r"observation has shape \(5,\).*built for \(3,\)"):
            policy(td)
