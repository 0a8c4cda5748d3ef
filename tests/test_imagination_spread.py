"""benchmarks/imagination_spread.py: a run's sampled and mean imagination of one real episode."""

import pytest
import torch

from benchmarks.imagination_spread import main, spread
from torchrl_dmwm import DMWMAgent
from torchrl_dmwm.evaluation.metrics import filter_posterior, observation_target
from torchrl_dmwm.evaluation.runs import (
    CHECKPOINT_FILE,
    HELD_OUT_SEED_OFFSET,
    checkpoint_env,
    play_checkpoint,
)


def table(output: str) -> list[list[str]]:
    rows = [line.split("|")[1:-1] for line in output.splitlines() if line.startswith("| ")]
    return [[cell.strip() for cell in row] for row in rows[1:]]  # without the header


def test_policy_episode_is_the_runs_deterministic_evaluation(tiny_run_dir, capsys):
    main([str(tiny_run_dir), "--policy", "--context", "3", "--horizon", "5", "--samples", "4"])
    output = capsys.readouterr().out
    assert "the run's deterministic policy, 4 samples" in output
    rows = table(output)
    assert [row[0] for row in rows] == ["1", "2", "3", "4", "5"]
    checkpoint = torch.load(tiny_run_dir / CHECKPOINT_FILE, weights_only=False)
    seed = int(checkpoint["config"]["seed"]) + HELD_OUT_SEED_OFFSET
    played = play_checkpoint(checkpoint, 1, seed)[1]
    real = played["next", "reward"][0, 3:8, 0]
    assert [float(row[1]) for row in rows] == pytest.approx(real.tolist(), abs=0.006)
    main([str(tiny_run_dir), "--action", "1.0", "--context", "3", "--horizon", "5"])
    constant = table(capsys.readouterr().out)
    assert [row[1] for row in constant] != [row[1] for row in rows]


def test_spread_rolls_the_prior_mean_and_its_samples(tiny_run_dir):
    checkpoint = torch.load(tiny_run_dir / CHECKPOINT_FILE, weights_only=False)
    agent = DMWMAgent.from_checkpoint(checkpoint["agent"]).eval()
    episode = checkpoint_env(checkpoint, 0).rollout(8)
    torch.manual_seed(0)
    rows = spread(agent, episode, 3, 5, 16)
    assert all(value.shape == (5,) for value in rows.values())
    # step 1 by hand: one prior step from the posterior after 3 real steps, with action[3]
    wm = agent.world_model
    with torch.no_grad():
        post = filter_posterior(wm, episode[None, :3])
        mean, _, _, belief = wm.prior(
            post["next", "state"][:, -1], post["next", "belief"][:, -1], episode["action"][3:4]
        )
        reward = wm.reward_net(torch.cat([mean, belief], -1))[0, 0]
        target = observation_target(wm, episode["next", wm.obs_key][3])
        error = (wm.decoder(mean, belief)[0] - target).pow(2).mean()
    assert rows["mean_reward"][0] == pytest.approx(reward.item(), rel=1e-5)
    assert rows["mean_obs_mse"][0] == pytest.approx(error.item(), rel=1e-5)
    torch.testing.assert_close(rows["real_reward"], episode["next", "reward"][3:8, 0])
    # the samples spread around it: other rewards, a positive spread
    assert (rows["sample_reward_std"] > 0).all() and (rows["sample_obs_std"] > 0).all()
    assert not torch.allclose(rows["sample_reward"], rows["mean_reward"])
    with pytest.raises(ValueError, match="context \\+ horizon needs 9"):
        spread(agent, episode, 4, 5, 2)


def test_policy_and_a_constant_action_are_exclusive(tiny_run_dir, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main([str(tiny_run_dir), "--policy", "--action", "0.5"])
    assert exit_info.value.code == 2
    assert "not allowed with argument --policy" in capsys.readouterr().err


@pytest.mark.parametrize("flags", [["--horizon", "0"], ["--context", "0"], ["--samples", "1"]])
def test_empty_rollouts_and_a_single_sample_are_refused(tiny_run_dir, capsys, flags):
    with pytest.raises(SystemExit) as exit_info:
        main([str(tiny_run_dir), *flags])
    assert exit_info.value.code == 2
    assert "--context and --horizon must be >= 1, --samples >= 2" in capsys.readouterr().err
