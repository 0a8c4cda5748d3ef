"""benchmarks/learning.py decides which runs to start, resume or skip (no training here)."""

import json

import pytest

from benchmarks import learning


@pytest.fixture
def launched(monkeypatch):
    """The argument lists ``run_one`` would launch the training script with."""
    calls = []
    monkeypatch.setattr(learning.subprocess, "run", lambda command, **_: calls.append(command))
    return calls


def make_run(root, *, finished_at=None):
    """A run dir with a checkpoint, and a summary if ``finished_at`` env steps are given."""
    run = root / "cartpole-swingup_dmwm_ac_s0"
    (run / "checkpoints").mkdir(parents=True)
    (run / "checkpoints" / "last.pt").write_bytes(b"")
    if finished_at is not None:
        summary = {"env_steps": finished_at, "updates": 4600}
        (run / "summary.json").write_text(json.dumps(summary))
    return run


def run_one(root, extra):
    return learning.run_one(root, "cartpole-swingup", "dmwm_ac", 0, extra)


def test_finished_run_is_skipped_unless_a_larger_budget_is_given(tmp_path, launched):
    run = make_run(tmp_path, finished_at=50_000)
    assert run_one(tmp_path, ["collect_interval=100"]) == run
    assert run_one(tmp_path, ["total_env_steps=50000"]) == run
    assert launched == []
    run_one(tmp_path, ["collect_interval=100", "total_env_steps=100000"])
    (command,) = launched
    assert command[2:] == ["progress=false", f"resume={run}", "total_env_steps=100000"]


def test_interrupted_run_resumes_with_the_budgets_only(tmp_path, launched):
    run = make_run(tmp_path)
    run_one(tmp_path, ["collect_interval=100", "max_updates=9000", "total_env_steps=100000"])
    (command,) = launched
    assert command[3:] == [f"resume={run}", "max_updates=9000", "total_env_steps=100000"]


def test_fresh_run_gets_every_extra_argument(tmp_path, launched):
    run_one(tmp_path, ["collect_interval=100", "total_env_steps=100000"])
    (command,) = launched
    run_dir = tmp_path / "cartpole-swingup_dmwm_ac_s0"  # where table() reads it back
    assert command[2:] == [
        "progress=false",
        "env=cartpole-swingup",
        "algo=dmwm_ac",
        "seed=0",
        f"hydra.run.dir={run_dir}",
        "collect_interval=100",
        "total_env_steps=100000",
    ]


def test_wants_more():
    summary = {"env_steps": 50_000, "updates": 4600}
    assert learning.wants_more(summary, ["max_updates=5000"])
    assert not learning.wants_more(summary, ["max_updates=4600", "total_env_steps=null"])
    assert learning.budget_overrides(["a=1", "total_env_steps=2"]) == ["total_env_steps=2"]


def test_one_seed_gets_no_spread():
    assert learning._mean_std([723.46]) == "723.5"
    assert learning._mean_std([846.0, 724.0]) == "785.0 ± 61.0"
    assert learning._mean_std([]) == "-"


def test_table_only_without_a_finished_run_says_so(tmp_path, monkeypatch):
    argv = ["learning.py", "--root", str(tmp_path / "missing"), "--table-only"]
    monkeypatch.setattr(learning.sys, "argv", argv)
    with pytest.raises(SystemExit, match="no finished run of this grid .* under .*missing"):
        learning.main()


def test_the_table_gives_each_seeds_budget_and_no_return_where_a_run_stopped_short(tmp_path):
    runs = [(100_000, 700.0, 0.6, 600.0), (50_000, 500.0, 0.8, 1200.0)]
    for seed, (steps, final, consistency, wall) in enumerate(runs):
        run = tmp_path / f"cartpole-swingup_dmwm_ac_s{seed}"
        run.mkdir()
        history = [{"env_steps": s, "return_mean": final - 100_000 + s} for s in (50_000, steps)]
        summary = {"env_steps": steps, "final_return": final, "eval_history": history}
        summary |= {"consistency_by_horizon": {"10": consistency, "30": 0.1}, "wall_time_s": wall}
        (run / "summary.json").write_text(json.dumps(summary))
    table = learning.table(tmp_path, ["cartpole-swingup"], ["dmwm_ac"], [0, 1], 100_000)
    header, _, line = table.splitlines()
    row = line.split(" | ")
    assert len(row) == len(header.split(" | "))
    assert row[3:6] == ["600.0 ± 100.0", "700.0 at 100k, 500.0 at 50k", "700.0"]
    assert row[6:] == ["0.700", "15 |"]  # H 10's consistency, minutes of wall time
