"""benchmarks/compare_code_trees.py replays the training script's update and acting per tree."""

import copy
from pathlib import Path

import pytest
import torch

from benchmarks.compare_code_trees import (
    acting_table,
    make_batches,
    run_acting,
    run_updates,
    update_table,
)

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def tiny_run(tiny_run_dir, tmp_path_factory):
    """The tiny run's checkpoint and two batches of its slices."""
    checkpoint = tiny_run_dir / "checkpoints" / "last.pt"
    batches = tmp_path_factory.mktemp("compare") / "batches.pt"
    make_batches(ROOT, checkpoint, tiny_run_dir, 2, batches)
    return checkpoint, batches


def test_batches_are_slices_of_one_episode_each(tiny_run):
    _, batches = tiny_run
    for batch in torch.load(batches, weights_only=False):
        assert batch.shape == (2, 8)  # TINY's batch_size, batch_length
        ids = batch["collector", "traj_ids"]
        assert (ids == ids[:, :1]).all()
        assert not batch["next", "done"][:, :-1].any()  # no episode ends inside a slice


def test_the_same_tree_twice_gives_the_same_updates_and_actions(tiny_run):
    checkpoint, batches = tiny_run
    first = run_updates(ROOT, checkpoint, batches, deterministic=False)
    second = run_updates(ROOT, checkpoint, batches, deterministic=False)
    assert len(first["records"]) == 2
    assert {"loss_model_reco", "loss_logic", "loss_actor", "grad_value"} <= set(first["records"][0])
    assert first == second
    table = update_table([Path("a"), Path("b")], [first, second])
    assert "largest relative difference over every logged term: 0.0e+00" in table
    acting = run_acting(ROOT, checkpoint, env_seed=3)
    assert acting == run_acting(ROOT, checkpoint, env_seed=3)
    assert "largest action difference 0, first step that differs: None" in acting_table(
        [Path("a"), Path("b")], [acting, acting]
    )


def test_differences_are_found_and_measured(tiny_run):
    checkpoint, batches = tiny_run
    swapped = run_updates(ROOT, checkpoint, batches, deterministic=False)
    kept = run_updates(ROOT, checkpoint, batches, deterministic=True)
    # the random AND / OR swap changes LINN's loss, and through its step the next update
    assert swapped["records"][0]["loss_logic"] != kept["records"][0]["loss_logic"]
    table = update_table([Path("a"), Path("b")], [swapped, kept])
    assert "largest relative difference over every logged term: 0.0e+00" not in table
    # one action moved by 0.25 at step 2: that step and size are reported
    acting = run_acting(ROOT, checkpoint, env_seed=3)
    moved = copy.deepcopy(acting)
    moved["deterministic"]["actions"][2][0] += 0.25
    lines = acting_table([Path("a"), Path("b")], [acting, moved]).splitlines()
    assert "first step that differs: None" in lines[0]
    assert "largest action difference 0.25, first step that differs: 2" in lines[1]


def test_the_inline_actor_critic_of_old_trees_matches_their_scripts_step(tiny_run, monkeypatch):
    from torchrl.objectives import ValueEstimators

    import benchmarks.compare_code_trees as compare

    monkeypatch.syspath_prepend(str(ROOT / "examples"))
    import dreamer_dmwm  # the module run_updates loads for the tree ROOT

    def before_the_time_dim_fix(cfg, agent, env):  # trees before it: TorchRL's default time dim
        actor_loss, value_loss = build(cfg, agent, env)
        ac = cfg.actor_critic
        actor_loss.make_value_estimator(ValueEstimators.TDLambda, gamma=ac.gamma, lmbda=ac.lmbda)
        return actor_loss, value_loss

    checkpoint, batches = tiny_run
    today = run_updates(ROOT, checkpoint, batches, deterministic=False)
    build = dreamer_dmwm.build_actor_critic
    monkeypatch.setattr(dreamer_dmwm, "build_actor_critic", before_the_time_dim_fix)
    old_script = run_updates(ROOT, checkpoint, batches, deterministic=False)
    monkeypatch.setattr(compare, "_script_actor_critic", compare._inline_actor_critic)
    inline = run_updates(ROOT, checkpoint, batches, deterministic=False)
    assert "consistency_imagined" in old_script["records"][0]
    for ours, theirs in zip(old_script["records"], inline["records"], strict=True):
        assert {"loss_actor", "loss_value", "grad_actor", "grad_value"} <= set(theirs)
        assert {k: ours[k] for k in theirs} == theirs
    assert old_script["params"] == inline["params"]
    assert today["records"][0]["loss_actor"] != inline["records"][0]["loss_actor"]
