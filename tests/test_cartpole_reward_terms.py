"""benchmarks/cartpole_reward_terms.py: DMC's cartpole reward factors of a run's episodes."""

import subprocess
import sys

import pytest

from benchmarks.cartpole_reward_terms import FACTORS, analyse_collected
from tests.test_example import SCRIPT, TINY


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    """A finished tiny state cartpole-swingup run of the training script."""
    tmp = tmp_path_factory.mktemp("reward_terms")
    run_dir = tmp / "run"
    args = [sys.executable, str(SCRIPT), f"hydra.run.dir={run_dir}", *TINY]
    subprocess.run(args, cwd=tmp, check=True, capture_output=True, timeout=240)
    return run_dir


def logged_returns(run_dir):
    lines = (run_dir / "logs" / "scalars" / "train" / "episode_return.csv").read_text().split()
    return [float(line.split(",")[-1]) for line in lines]


def test_collected_episodes_are_the_ones_the_run_logged(tiny_run):
    returns = logged_returns(tiny_run)
    assert len(returns) >= 2
    for first in (0, 1):
        row = analyse_collected(str(tiny_run), first)
        kept = returns[first:]
        assert row["return"] == pytest.approx(sum(kept) / len(kept), rel=1e-5)
        assert all(0.0 <= row[name] <= 1.0 for name in (*FACTORS, "|u| > 0.9", "upright > 0.95"))


def test_collected_from_past_the_last_episode_is_refused(tiny_run):
    with pytest.raises(ValueError, match="no stored episode from episode 99 on"):
        analyse_collected(str(tiny_run), 99)
