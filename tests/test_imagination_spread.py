"""benchmarks/imagination_spread.py: a run's sampled and mean imagination of one real episode."""

import pytest
import torch

from benchmarks.imagination_spread import main
from torchrl_dmwm.evaluation.runs import CHECKPOINT_FILE, HELD_OUT_SEED_OFFSET, play_checkpoint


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


def test_policy_and_a_constant_action_are_exclusive(tiny_run_dir):
    with pytest.raises(SystemExit):
        main([str(tiny_run_dir), "--policy", "--action", "0.5"])
