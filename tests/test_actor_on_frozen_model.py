"""benchmarks/actor_on_frozen_model.py trains a run's actor and value on its frozen model."""

import hashlib
import json

import pytest
import torch

from benchmarks.actor_on_frozen_model import (
    actor_critic_optimizers,
    main,
    run_config,
    train_on_frozen_model,
)
from torchrl_dmwm import DMWMAgent


def digest(run_dir):
    """A hash of every file of the run (its checkpoint, replay and logs)."""
    files = sorted(p for p in run_dir.rglob("*") if p.is_file())
    return {str(p.relative_to(run_dir)): hashlib.sha256(p.read_bytes()).hexdigest() for p in files}


def checkpoint_of(run_dir):
    return torch.load(run_dir / "checkpoints" / "last.pt", map_location="cpu", weights_only=False)


def test_only_the_actor_and_value_train_and_the_run_is_left_alone(tiny_run_dir):
    before = digest(tiny_run_dir)
    saved = DMWMAgent.from_checkpoint(checkpoint_of(tiny_run_dir)["agent"])
    agent, curve = train_on_frozen_model(tiny_run_dir, updates=3, eval_every=2, episodes=1)
    assert [point["updates"] for point in curve] == [0, 2, 3]
    assert all(torch.isfinite(torch.tensor(point["return"])) for point in curve)
    assert all("train/loss_actor" in point for point in curve[1:])
    for part in ("world_model", "linn"):
        trained, loaded = getattr(agent, part), getattr(saved, part)
        for (name, p), q in zip(trained.named_parameters(), loaded.parameters(), strict=True):
            assert torch.equal(p, q), f"{part}.{name} changed"
    for part in ("actor", "value"):
        moved = [
            not torch.equal(p, q)
            for p, q in zip(
                getattr(agent, part).parameters(), getattr(saved, part).parameters(), strict=True
            )
        ]
        assert any(moved), f"{part} did not train"
    assert digest(tiny_run_dir) == before


def test_a_runs_slow_value_goes_on_from_its_checkpoint(tiny_run_dir, tmp_path, monkeypatch):
    import shutil

    import benchmarks.actor_on_frozen_model as frozen
    from torchrl_dmwm.objectives import make_slow_value

    run_dir = tmp_path / "run"
    shutil.copytree(tiny_run_dir, run_dir)
    checkpoint = checkpoint_of(run_dir)
    checkpoint["config"]["actor_critic"]["slow_value_decay"] = 0.9
    slow = make_slow_value(DMWMAgent.from_checkpoint(checkpoint["agent"]).value, decay=0.9)
    for _ in range(2):
        slow.update_parameters(slow.module)
    with torch.no_grad():  # a slow value apart from the value, as a run's trails it
        for param in slow.module.parameters():
            param.add_(0.5)
    checkpoint["slow_value"] = slow.state_dict()
    torch.save(checkpoint, run_dir / "checkpoints" / "last.pt")
    used, slow_value_of = [], frozen.slow_value_of
    monkeypatch.setattr(
        frozen, "slow_value_of", lambda losses: used.append(slow_value_of(losses)) or used[-1]
    )
    agent, _ = train_on_frozen_model(run_dir, updates=1, eval_every=1, episodes=1)
    (trained,) = used
    assert int(trained.n_averaged) == 3  # the run's 2 averages, then this update's
    for after, before, value in zip(
        trained.module.parameters(), slow.module.parameters(), agent.value.parameters(), strict=True
    ):
        torch.testing.assert_close(after, 0.9 * before + 0.1 * value)


def test_set_changes_the_learning_rate_of_the_loaded_optimizer(tiny_run_dir):
    checkpoint = checkpoint_of(tiny_run_dir)
    cfg = run_config(checkpoint, ["actor_critic.actor_lr=0.5", "imagination_horizon=3"])
    assert cfg.imagination_horizon == 3
    agent = DMWMAgent.from_checkpoint(checkpoint["agent"])
    optimizers = actor_critic_optimizers(checkpoint, cfg, agent, fresh=False)
    assert optimizers["actor"].param_groups[0]["lr"] == 0.5
    assert optimizers["value"].param_groups[0]["lr"] == cfg.actor_critic.value_lr
    saved = checkpoint["optimizers"]["actor"]["state"]
    assert saved and optimizers["actor"].state_dict()["state"].keys() == saved.keys()
    fresh = actor_critic_optimizers(checkpoint, cfg, agent, fresh=True)
    assert not fresh["actor"].state_dict()["state"]


@pytest.mark.parametrize("override", ["world_model.lr=1.0", "linn.depth=2", "actor_critic.gamma"])
def test_set_refuses_what_the_frozen_model_ignores(tiny_run_dir, override):
    with pytest.raises(ValueError, match="frozen"):
        run_config(checkpoint_of(tiny_run_dir), [override])


def test_main_writes_the_curve(tiny_run_dir, tmp_path, capsys):
    out = tmp_path / "curve.json"
    main([str(tiny_run_dir), "--updates", "1", "--episodes", "1", "--out", str(out)])
    record = json.loads(out.read_text())
    assert [point["updates"] for point in record["curve"]] == [0, 1]
    assert "held-out return" in capsys.readouterr().out
