"""DMWMAgent checkpoints round-trip from a dict and from files."""

import pytest
import torch

from torchrl_dmwm.agent import DMWMAgent, read_checkpoint

SIZES = {
    "world_model": {"belief_dim": 16, "state_dim": 4, "hidden_dim": 16, "embedding_dim": 16},
    "linn": {"logic_dim": 8, "depth": 2},
    "actor": {"num_cells": 8},
    "value": {"num_cells": 8},
}


def same_weights(a: DMWMAgent, b: DMWMAgent) -> bool:
    sa, sb = a.state_dict(), b.state_dict()
    return sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)


@pytest.fixture
def agent():
    return DMWMAgent((5,), [-2.0], [2.0], **SIZES)


def test_every_constructor_argument_survives_the_round_trip():
    # settings that change no tensor shape: weights alone would not show them lost
    agent = DMWMAgent(
        (5,),
        [-1.0, 0.5],
        [2.0, 1.5],
        world_model={**SIZES["world_model"], "min_std": 0.3, "continuation": True},
        linn={**SIZES["linn"], "kappa": 5.0, "negatives": 2, "input_swap": False},
        actor={**SIZES["actor"], "min_std": 0.2},
        value=SIZES["value"],
    )
    rebuilt = DMWMAgent.from_checkpoint(agent.checkpoint())
    assert rebuilt.init_kwargs == agent.init_kwargs and same_weights(rebuilt, agent)
    assert rebuilt.linn.kappa == 5.0 and rebuilt.linn.negatives == 2
    assert rebuilt.linn.and_op.deterministic  # input_swap=False
    for bound, expected in (("low", [-1.0, 0.5]), ("high", [2.0, 1.5])):
        assert torch.equal(getattr(rebuilt.action_spec.space, bound), torch.tensor(expected))


def test_round_trip_from_the_dict_and_both_file_layouts(agent, tmp_path):
    assert same_weights(DMWMAgent.from_checkpoint(agent.checkpoint()), agent)
    # the training script's last.pt, loaded by the user
    assert same_weights(DMWMAgent.from_checkpoint({"agent": agent.checkpoint()}), agent)
    torch.save(agent.checkpoint(), tmp_path / "agent.pt")
    torch.save({"agent": agent.checkpoint(), "step": 3}, tmp_path / "last.pt")
    for name in ("agent.pt", "last.pt"):
        rebuilt = DMWMAgent.from_checkpoint(tmp_path / name)
        assert same_weights(rebuilt, agent), name
        assert torch.equal(rebuilt.action_spec.space.high, torch.tensor([2.0]))


def test_a_file_without_an_agent_or_of_another_version_is_refused(agent, tmp_path):
    torch.save({"step": 3}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="holds no DMWMAgent checkpoint"):
        DMWMAgent.from_checkpoint(tmp_path / "other.pt")
    with pytest.raises(ValueError, match="the checkpoint dict holds no DMWMAgent checkpoint"):
        DMWMAgent.from_checkpoint({"step": 3})
    old = {**agent.checkpoint(), "version": 0}
    with pytest.raises(ValueError, match="version 0 is not supported"):
        DMWMAgent.from_checkpoint(old)


def test_files_that_are_no_checkpoint_are_named(tmp_path):
    with pytest.raises(FileNotFoundError, match="is a directory.*checkpoints/last.pt"):
        DMWMAgent.from_checkpoint(tmp_path)
    with pytest.raises(FileNotFoundError, match="no checkpoint file"):
        DMWMAgent.from_checkpoint(tmp_path / "missing.pt")
    (tmp_path / "config.yaml").write_text("seed: 0\n")
    with pytest.raises(ValueError, match="config.yaml is not a readable checkpoint"):
        DMWMAgent.from_checkpoint(tmp_path / "config.yaml")
    torch.save([1, 2], tmp_path / "list.pt")
    with pytest.raises(ValueError, match="list.pt holds a list, not a checkpoint dict"):
        read_checkpoint(tmp_path / "list.pt")
    torch.save({"agent": agent_checkpoint()}, tmp_path / "last.pt")
    (tmp_path / "truncated.pt").write_bytes((tmp_path / "last.pt").read_bytes()[:200])
    with pytest.raises(ValueError, match="truncated.pt is not a readable checkpoint"):
        read_checkpoint(tmp_path / "truncated.pt")


def agent_checkpoint() -> dict:
    return DMWMAgent((5,), [-2.0], [2.0], **SIZES).checkpoint()


@pytest.mark.parametrize(
    ("low", "high", "message"),
    [
        ([], [], "same length >= 1, got 0 and 0"),
        ([-1.0], [1.0, 1.0], "same length >= 1, got 1 and 2"),
        ([1.0], [-1.0], "finite with low < high"),
        ([float("nan")], [1.0], "finite with low < high"),
        ([-float("inf")], [1.0], "finite with low < high"),
    ],
)
def test_bad_action_bounds_are_refused(low, high, message):
    with pytest.raises(ValueError, match=message):
        DMWMAgent((5,), low, high, **SIZES)


def test_from_env_names_a_missing_observation_key():
    from torchrl_dmwm.envs import make_env

    env = make_env("cartpole-swingup", max_episode_steps=5)
    with pytest.raises(KeyError, match="the env has no observation 'pixels'; it has"):
        DMWMAgent.from_env(
            env,
            world_model={"obs_key": "pixels"},
            **{k: v for k, v in SIZES.items() if k != "world_model"},
        )
