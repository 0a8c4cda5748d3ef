"""benchmarks/cartpole_reward_terms.py: DMC's cartpole reward factors of a run's episodes."""

import math
import shutil

import numpy as np
import pytest
import torch

from benchmarks.cartpole_reward_terms import (
    FACTORS,
    _factor_means,
    analyse,
    analyse_collected,
    main,
    reward_factors,
)


def logged_returns(run_dir):
    lines = (run_dir / "logs" / "scalars" / "train" / "episode_return.csv").read_text().split()
    return [float(line.split(",")[-1]) for line in lines]


def test_collected_episodes_are_the_ones_the_run_logged(tiny_run_dir):
    returns = logged_returns(tiny_run_dir)
    assert len(returns) >= 2
    for first in (0, 1):
        row = analyse_collected(str(tiny_run_dir), first)
        kept = returns[first:]
        assert row["return"] == pytest.approx(sum(kept) / len(kept), rel=1e-5)
        assert all(0.0 <= row[name] <= 1.0 for name in (*FACTORS, "|u| > 0.9", "upright > 0.95"))
        assert row["falls / ep."] >= 0


@pytest.mark.parametrize("task", ["swingup", "balance"])
def test_reward_factors_multiply_to_dmc_reward(task):
    suite = pytest.importorskip("dm_control.suite")
    env = suite.load("cartpole", task, task_kwargs={"random": 0})
    env.reset()
    generator = np.random.default_rng(0)
    for _ in range(20):
        action = generator.uniform(-1, 1, size=1)
        step = env.step(action)
        observation = np.concatenate([step.observation["position"], step.observation["velocity"]])
        factors = reward_factors(torch.tensor(observation)[None], torch.tensor(action)[None])
        assert math.prod(value.item() for value in factors.values()) == pytest.approx(
            step.reward, rel=1e-6
        )


def test_each_factor_reads_its_own_quantity():
    # cart at x = 2 (the margin), pole upright, at rest, pole turning at 5 rad/s (the margin),
    # full control: DMC's tolerances give 0.1 at their margins, 0 for the quadratic control one
    factors = reward_factors(torch.tensor([[2.0, 1.0, 0.0, 0.0, 5.0]]), torch.tensor([[1.0]]))
    values = {name: value.item() for name, value in factors.items()}
    expected = {"upright": 1.0, "centered": 0.55, "small_control": 0.8, "small_velocity": 0.55}
    assert values == pytest.approx(expected, rel=1e-5)


def test_falls_count_the_pole_passing_below_horizontal_within_an_episode():
    # episode 1 falls once and is swung back up; episode 2 starts hanging (no fall at its start,
    # though the step before it was upright) and swings up; a masked-out step falls but is padding
    cos = torch.tensor([[1.0, 0.5, -0.5, -1.0, 0.5, 1.0], [-1.0, -0.5, 0.5, 1.0, 1.0, -1.0]])
    observation = torch.zeros(2, 6, 5)
    observation[..., 1] = cos
    mask = torch.tensor([[True] * 6, [True] * 5 + [False]])
    first = torch.zeros(2, 6, dtype=torch.bool)
    first[:, 0] = True
    row = _factor_means(observation, torch.zeros(2, 6, 1), mask, first)
    assert row["falls / ep."] == 0.5
    assert row["upright"] == pytest.approx(((cos[mask] + 1) / 2).mean().item())


def test_collected_from_past_the_last_episode_is_refused(tiny_run_dir):
    with pytest.raises(ValueError, match="no stored episode from episode 99 on"):
        analyse_collected(str(tiny_run_dir), 99)


def test_exploration_noise_plays_the_seeded_exploration_policy(tiny_run_dir):
    deterministic = analyse(str(tiny_run_dir), 1)
    sampled = analyse(str(tiny_run_dir), 1, exploration_noise=0.0)
    assert sampled == analyse(str(tiny_run_dir), 1, exploration_noise=0.0)  # seeded
    assert sampled["return"] != deterministic["return"]
    assert analyse(str(tiny_run_dir), 1, exploration_noise=10.0)["|u| > 0.9"] > 0.8


def test_posterior_mean_plays_the_exploration_policy_from_the_posterior_mean(tiny_run_dir):
    sampled = analyse(str(tiny_run_dir), 1, exploration_noise=0.0)
    from_mean = analyse(str(tiny_run_dir), 1, exploration_noise=0.0, sample_posterior=False)
    assert from_mean == analyse(str(tiny_run_dir), 1, exploration_noise=0.0, sample_posterior=False)
    assert from_mean["return"] != sampled["return"]
    assert from_mean["return"] != analyse(str(tiny_run_dir), 1)["return"]  # the actor samples


def refused(argv, capsys) -> str:
    """The command-line error ``main(argv)`` exits with (argparse's exit status 2)."""
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    assert exit_info.value.code == 2
    return capsys.readouterr().err


def test_posterior_mean_needs_exploration_noise(tiny_run_dir, capsys):
    error = refused([str(tiny_run_dir), "--posterior-mean"], capsys)
    assert "--posterior-mean needs --exploration-noise" in error


@pytest.mark.parametrize(
    "flags", [["--episodes", "0"], ["--collected", "-1"], ["--exploration-noise", "-0.3"]]
)
def test_counts_and_noise_out_of_range_are_refused(tiny_run_dir, capsys, flags):
    error = refused([str(tiny_run_dir), *flags], capsys)
    assert "--episodes must be >= 1, --collected and --exploration-noise >= 0" in error


def test_collected_and_exploration_noise_are_exclusive(tiny_run_dir, capsys):
    error = refused([str(tiny_run_dir), "--collected", "1", "--exploration-noise", "0.3"], capsys)
    assert "not allowed with argument --collected" in error


def test_best_checkpoint_plays_the_agent_of_best_pt(tiny_run_dir, tmp_path):
    run_dir = tmp_path / "run"
    shutil.copytree(tiny_run_dir / "checkpoints", run_dir / "checkpoints")
    best = torch.load(run_dir / "checkpoints" / "best.pt", weights_only=False)
    last = analyse(str(run_dir), 1)
    row = analyse(str(run_dir), 1, which="best")
    assert row["env_steps"] == best["counters"]["env_steps"]
    # another agent in best.pt, the last checkpoint's otherwise: its episodes, not last.pt's
    agent = best["agent"]["state_dict"]
    for name, tensor in agent.items():
        if name.startswith("actor.") and tensor.is_floating_point():
            agent[name] = torch.zeros_like(tensor)
    best["counters"] = {**best["counters"], "env_steps": 7}
    torch.save(best, run_dir / "checkpoints" / "best.pt")
    zeroed = analyse(str(run_dir), 1, which="best")
    assert zeroed["env_steps"] == 7 and zeroed["return"] != last["return"]
    assert analyse(str(run_dir), 1) == last


def test_best_checkpoint_missing_is_named(tiny_run_dir, tmp_path):
    run_dir = tmp_path / "run"
    shutil.copytree(tiny_run_dir / "checkpoints", run_dir / "checkpoints")
    (run_dir / "checkpoints" / "best.pt").unlink()
    with pytest.raises(FileNotFoundError, match="no checkpoints/best.pt"):
        analyse(str(run_dir), 1, which="best")


def test_collected_reads_no_checkpoint_agent(tiny_run_dir, capsys):
    error = refused([str(tiny_run_dir), "--collected", "1", "--checkpoint", "best"], capsys)
    assert "--collected reads the run's replay, not a checkpoint's agent" in error
