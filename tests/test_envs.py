"""Tests of the env factory: DMC with in-env action repeat, gymnasium, transforms."""

import math

import numpy as np
import pytest
import torch
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import check_env_specs

from torchrl_dmwm.envs import (
    DMC_ACTION_REPEAT,
    DMC_TASKS,
    ActionRepeat,
    DMCEnv,
    default_action_repeat,
    make_env,
)

suite = pytest.importorskip("dm_control.suite")

PAPER_TASKS = [
    "acrobot-swingup",
    "cartpole-balance",
    "cartpole-balance_sparse",
    "cartpole-swingup",
    "cartpole-swingup_sparse",
    "cheetah-run",
    "cup-catch",
    "finger-spin",
    "finger-turn_easy",
    "finger-turn_hard",
    "hopper-hop",
    "hopper-stand",
    "pendulum-swingup",
    "quadruped-run",
    "quadruped-walk",
    "reacher-easy",
    "reacher-hard",
    "walker-run",
    "walker-stand",
    "walker-walk",
]


def _actions(env, n, seed=0):
    g = torch.Generator().manual_seed(seed)
    low, high = env.action_spec.space.low, env.action_spec.space.high
    return [low + (high - low) * torch.rand(low.shape, generator=g) for _ in range(n)]


def _run(env, actions):
    """Resets then steps ``env`` with ``actions``; returns (first obs td, list of next tds)."""
    td = env.reset()
    first = td.clone()
    outs = []
    for a in actions:
        td["action"] = a.to(env.action_spec.dtype)
        td = env.step(td)
        outs.append(td["next"].clone())
        td = td["next"]
    return first, outs


def _raw(domain, task, seed, **task_kwargs):
    return suite.load(domain, task, task_kwargs={"random": seed, **task_kwargs})


def _flat(obs):
    return np.concatenate([np.asarray(v, dtype=np.float64).reshape(-1) for v in obs.values()])


# ---------------------------------------------------------------------------------- specs


@pytest.mark.parametrize("name", ["cartpole-swingup", "cheetah-run", "cup-catch", "walker-walk"])
def test_check_env_specs_dmc_state(name):
    env = make_env(name, seed=0)
    assert isinstance(env, TransformedEnv)
    check_env_specs(env)
    td = env.reset()
    assert td["observation"].dtype == torch.float32
    assert env.action_spec.dtype == torch.float32
    domain, task = DMC_TASKS[name]
    dims = sum(int(np.prod(s.shape)) for s in suite.load(domain, task).observation_spec().values())
    assert td["observation"].shape == (dims,)
    assert set(env.observation_spec.keys()) >= {"observation", "step_count", "episode_reward"}
    assert "position" not in env.observation_spec.keys()


@pytest.mark.pixels
@pytest.mark.parametrize("name", ["cartpole-swingup", "finger-spin"])
def test_check_env_specs_dmc_pixels(name):
    env = make_env(name, from_pixels=True, seed=0)
    check_env_specs(env)


@pytest.mark.parametrize("name", ["gym:Pendulum-v1", "gym:HalfCheetah-v5"])
def test_check_env_specs_gym(name):
    pytest.importorskip("gymnasium")
    if "HalfCheetah" in name:
        pytest.importorskip("mujoco")
    env = make_env(name, seed=0)
    check_env_specs(env)
    td = env.reset()
    assert td["observation"].dtype == torch.float32
    assert default_action_repeat(name) == 1


# ------------------------------------------------------------------------------ all tasks


@pytest.mark.parametrize("name", PAPER_TASKS)
def test_every_paper_task_builds(name):
    assert name in DMC_TASKS
    domain, task = DMC_TASKS[name]
    env = make_env(name)
    td = env.reset()
    assert td["observation"].dtype == torch.float32
    assert td["observation"].ndim == 1
    k = DMC_ACTION_REPEAT[domain]
    assert env.base_env.action_repeat == k == default_action_repeat(name)
    assert env.transform[-3].max_steps == math.ceil(1000 / k)


def test_task_table_matches_paper():
    assert sorted(DMC_TASKS) == sorted(PAPER_TASKS)
    assert DMC_TASKS["cup-catch"] == ("ball_in_cup", "catch")
    assert DMC_ACTION_REPEAT == {
        "cartpole": 8,
        "pendulum": 6,
        "reacher": 4,
        "finger": 2,
        "cheetah": 4,
        "ball_in_cup": 6,
        "walker": 2,
        "quadruped": 2,
        "hopper": 2,
        "acrobot": 4,
    }


# ------------------------------------------------------------------------- action repeat


@pytest.mark.parametrize(
    ("domain", "task", "k"), [("cartpole", "swingup", 8), ("walker", "walk", 2)]
)
def test_action_repeat_sums_inner_rewards(domain, task, k):
    env = DMCEnv(domain, task, action_repeat=k, random=7)
    raw = _raw(domain, task, 7)
    actions = _actions(env, 5)
    first, outs = _run(env, actions)
    ts = raw.reset()
    np.testing.assert_allclose(
        _flat({key: first[key] for key in ts.observation}), _flat(ts.observation)
    )
    for a, out in zip(actions, outs, strict=True):
        reward = 0.0
        for _ in range(k):
            ts = raw.step(a.numpy())
            reward += ts.reward
        assert reward > 0  # dense rewards: a sum of zeros would prove nothing
        assert out["reward"].item() == pytest.approx(reward, rel=1e-12)
        for key, val in ts.observation.items():
            np.testing.assert_allclose(out[key].numpy().reshape(-1), np.reshape(val, -1))
    assert env._env.physics.data.time == pytest.approx(5 * k * raw.control_timestep())


def test_action_repeat_stops_at_time_limit():
    # 10 env steps per episode, action repeat 8: the second agent step runs 2 inner steps.
    env = DMCEnv("cartpole", "swingup", action_repeat=8, random=3, time_limit=0.1)
    raw = _raw("cartpole", "swingup", 3, time_limit=0.1)
    actions = _actions(env, 2)
    _, outs = _run(env, actions)
    raw.reset()
    rewards, n_inner = [], 0
    for a in actions:
        r = 0.0
        for _ in range(8):
            ts = raw.step(a.numpy())
            n_inner += 1
            r += ts.reward
            if ts.last():
                break
        rewards.append(r)
    assert n_inner == 10
    assert [o["reward"].item() for o in outs] == pytest.approx(rewards, rel=1e-12)
    assert not outs[0]["done"].item()
    assert outs[1]["done"].item() and outs[1]["truncated"].item()
    assert not outs[1]["terminated"].item()
    assert env._env.physics.data.time == pytest.approx(10 * 0.01)


def test_action_repeat_stops_at_termination():
    # Patch the task to terminate (discount 0) once 11 env steps have run: mid agent step 2.
    def patch(task):
        task.get_termination = lambda physics: 0.0 if physics.data.time > 0.105 else None

    env = DMCEnv("cartpole", "swingup", action_repeat=8, random=5)
    raw = _raw("cartpole", "swingup", 5)
    patch(env._env.task)
    patch(raw.task)
    actions = _actions(env, 2)
    _, outs = _run(env, actions)
    raw.reset()
    rewards = []
    for a in actions:
        r = 0.0
        for _ in range(8):
            ts = raw.step(a.numpy())
            r += ts.reward
            if ts.last():
                break
        rewards.append(r)
    assert [o["reward"].item() for o in outs] == pytest.approx(rewards, rel=1e-12)
    assert outs[1]["done"].item() and outs[1]["terminated"].item()
    assert env._env.physics.data.time == pytest.approx(11 * 0.01)


def test_make_env_observation_is_concatenated_in_spec_order():
    env = make_env("finger-turn_easy", seed=1)
    td = env.reset()
    dm_env = env.base_env._env
    obs = dm_env.task.get_observation(dm_env.physics)
    np.testing.assert_allclose(td["observation"].numpy(), _flat(obs), rtol=1e-6, atol=1e-6)


def test_max_episode_steps_in_agent_steps():
    env = make_env("cartpole-swingup", max_episode_steps=3, seed=0)
    td = env.rollout(10)
    assert td.shape == (3,)
    assert td["next", "truncated"][-1].item() and td["next", "done"][-1].item()
    assert td["next", "step_count"][-1].item() == 3
    # dm_control's own limit is lifted: a long episode is cut by StepCounter only.
    env = make_env("cartpole-swingup", max_episode_steps=200, seed=0)
    assert env.rollout(200, break_when_any_done=True).shape == (200,)


@pytest.mark.parametrize(
    "bad",
    [{"max_episode_steps": 2.5}, {"max_episode_steps": True}, {"max_episode_steps": 0}]
    + [{"action_repeat": 2.0}, {"from_pixels": True, "image_size": 63.5}],
)
def test_counts_must_be_positive_ints(bad):
    name = next(iter(k for k in bad if k != "from_pixels"))
    with pytest.raises(ValueError, match=f"{name} must be a positive int, got {bad[name]!r}"):
        make_env("cartpole-swingup", **bad)


def test_action_repeat_override_and_validation():
    env = make_env("cartpole-swingup", action_repeat=2)
    assert env.base_env.action_repeat == 2
    assert env.transform[-3].max_steps == 500
    with pytest.raises(ValueError, match="action_repeat"):
        make_env("cartpole-swingup", action_repeat=0)
    with pytest.raises(ValueError, match="action_repeat"):
        ActionRepeat(suite.load("cartpole", "swingup"), 0)
    with pytest.raises(ValueError, match="frame_skip"):
        DMCEnv("cartpole", "swingup", frame_skip=2)


# -------------------------------------------------------------------------------- pixels


@pytest.mark.pixels
@pytest.mark.parametrize("size", [64, 32])
def test_pixels_dtype_shape_pixels_only(size):
    env = make_env("cartpole-swingup", from_pixels=True, image_size=size, seed=0)
    td = env.rollout(2)
    assert td["pixels"].dtype == torch.uint8
    assert td["pixels"].shape == (2, 3, size, size)
    assert td["next", "pixels"].shape == (2, 3, size, size)
    assert env.observation_spec["pixels"].shape == (3, size, size)
    assert "observation" not in td.keys() and "position" not in td.keys()
    assert td["pixels"].float().std() > 0  # not a blank frame


@pytest.mark.pixels
def test_pixels_one_render_per_agent_step():
    env = make_env("cartpole-swingup", from_pixels=True, seed=0)
    physics = env.base_env._env.physics
    calls = []
    render = physics.render

    def counting_render(*args, **kwargs):
        calls.append(kwargs)
        return render(*args, **kwargs)

    physics.render = counting_render
    env.reset()
    calls.clear()
    env.rollout(3, auto_reset=False, tensordict=env.reset())
    # 3 agent steps (24 physics steps at action repeat 8) plus the reset: 4 renders.
    assert len(calls) == 4
    assert calls[0]["height"] == calls[0]["width"] == 64
    assert physics.data.time == pytest.approx(3 * 8 * 0.01)


@pytest.mark.pixels
def test_pixels_match_direct_render():
    env = make_env("cartpole-swingup", from_pixels=True, seed=0)
    td = env.rollout(2)
    physics = env.base_env._env.physics
    frame = torch.from_numpy(physics.render(height=64, width=64, camera_id=0).copy())
    assert torch.equal(td["next", "pixels"][-1], frame.permute(2, 0, 1))


# ------------------------------------------------------------------------------- seeding


@pytest.mark.parametrize("name", ["cartpole-swingup", "walker-walk", "gym:Pendulum-v1"])
def test_seeding_is_reproducible(name):
    envs = [make_env(name, seed=11), make_env(name, seed=11), make_env(name, seed=12)]
    actions = _actions(envs[0], 4)
    (f0, o0), (f1, o1), (f2, _) = (_run(e, actions) for e in envs)
    assert torch.equal(f0["observation"], f1["observation"])
    for a, b in zip(o0, o1, strict=True):
        assert torch.equal(a["observation"], b["observation"])
        assert torch.equal(a["reward"], b["reward"])
    assert not torch.equal(f0["observation"], f2["observation"])


@pytest.mark.pixels
def test_seeding_is_reproducible_pixels():
    a = make_env("reacher-easy", from_pixels=True, seed=4).reset()["pixels"]
    b = make_env("reacher-easy", from_pixels=True, seed=4).reset()["pixels"]
    c = make_env("reacher-easy", from_pixels=True, seed=5).reset()["pixels"]
    assert torch.equal(a, b)
    assert not torch.equal(a, c)


# ------------------------------------------------------------------------------- actions


@pytest.mark.parametrize(
    ("name", "oob", "clipped"),
    [
        ("cartpole-swingup", 5.0, 1.0),
        ("cartpole-swingup", -3.0, -1.0),
        ("gym:Pendulum-v1", 9.0, 2.0),
    ],
)
def test_out_of_bounds_actions_are_clipped(name, oob, clipped):
    shape = make_env(name).action_spec.shape
    _, o_oob = _run(make_env(name, seed=2), [torch.full(shape, oob)] * 3)
    _, o_clip = _run(make_env(name, seed=2), [torch.full(shape, clipped)] * 3)
    for a, b in zip(o_oob, o_clip, strict=True):
        assert torch.equal(a["observation"], b["observation"])
        assert torch.equal(a["reward"], b["reward"])


def test_gym_gets_the_clipped_action():
    # Pendulum clips its torque itself: what reaches gym's step shows the env's own clip
    env = make_env("gym:Pendulum-v1", seed=0)
    pendulum = env.base_env._env.unwrapped
    received, step = [], pendulum.step
    pendulum.step = lambda action: received.append(np.array(action)) or step(action)
    td = env.reset()
    env.step(td.set("action", torch.full((1,), 9.0)))
    np.testing.assert_array_equal(np.concatenate(received), [2.0])


def test_out_of_bounds_multidim_clipped_per_dimension():
    name = "cheetah-run"
    oob = torch.tensor([3.0, -2.0, 0.5, -0.25, 1.5, -9.0])
    env = make_env(name, seed=2)
    _, o_oob = _run(env, [oob] * 2)
    _, o_clip = _run(make_env(name, seed=2), [oob.clamp(-1, 1)] * 2)
    # The clipped action reaches the physics (MuJoCo's own ctrlrange clamp is not relied on).
    np.testing.assert_allclose(env.base_env._env.physics.data.ctrl, oob.clamp(-1, 1).numpy())
    for a, b in zip(o_oob, o_clip, strict=True):
        assert torch.equal(a["observation"], b["observation"])
        assert torch.equal(a["reward"], b["reward"])


@pytest.mark.parametrize("name", ["cartpole-swingup", "gym:Pendulum-v1"])
def test_wrong_action_shape_raises(name):
    env = make_env(name, seed=0)
    td = env.reset()
    td["action"] = torch.zeros(3)
    with pytest.raises(ValueError, match=r"action has shape \(3,\), the action spec expects"):
        env.step(td)


@pytest.mark.parametrize("name", ["cartpole-swingup", "gym:Pendulum-v1"])
def test_nan_action_raises(name):
    env = make_env(name, seed=0)
    td = env.reset()
    td["action"] = torch.full(env.action_spec.shape, float("nan"))
    with pytest.raises(ValueError, match="NaN"):
        env.step(td)


# ---------------------------------------------------------------------------- names, misc


def test_unknown_name_lists_families_and_close_matches():
    with pytest.raises(ValueError) as info:
        make_env("cartpol-swingup")
    msg = str(info.value)
    assert "cartpole-swingup" in msg.split("Valid families")[0]
    assert "gym:<id>" in msg and "walker-walk" in msg
    with pytest.raises(ValueError, match="Closest matches: Pendulum-v1"):
        make_env("gym:pendulum-v1")
    with pytest.raises(ValueError, match="Valid families"):
        make_env("no-such-task")


def test_aliases_and_case():
    assert make_env("Cartpole-Swingup").base_env.task_name == "swingup"
    assert make_env("ball_in_cup-catch").base_env.env_name == "ball_in_cup"
    assert make_env("dmc:cup-catch").base_env.action_repeat == 6


def test_gym_pixels_not_supported():
    with pytest.raises(ValueError, match="DMC"):
        make_env("gym:Pendulum-v1", from_pixels=True)


def test_gym_action_repeat_uses_frame_skip():
    env = make_env("gym:Pendulum-v1", action_repeat=3, max_episode_steps=5, seed=0)
    td = env.rollout(10)
    assert td.shape == (5,)
    assert td["next", "truncated"][-1].item()
    # one agent step = 3 env steps with the action held: rewards summed, the last observation
    repeated, single = (make_env("gym:Pendulum-v1", action_repeat=k, seed=0) for k in (3, 1))
    actions = _actions(repeated, 4)
    _, outs = _run(repeated, actions)
    _, single_outs = _run(single, [a for a in actions for _ in range(3)])
    for k, out in enumerate(outs):
        held = single_outs[3 * k : 3 * k + 3]
        expected = sum(o["reward"].item() for o in held)
        assert out["reward"].item() == pytest.approx(expected, rel=1e-5)
        torch.testing.assert_close(out["observation"], held[-1]["observation"])


def test_device_passed_through():
    # "cpu:0" is not the default "cpu" (an index): an env that ignored the argument differs
    cpu0 = torch.device("cpu", 0)
    assert cpu0 != torch.device("cpu") and make_env("cartpole-swingup").device != cpu0
    env = make_env("cartpole-swingup", device="cpu:0")
    assert env.device == cpu0 and env.base_env.device == cpu0
    assert env.reset()["observation"].device.type == "cpu"
    gym = make_env("gym:Pendulum-v1", device=cpu0)
    assert gym.device == cpu0 and gym.base_env.device == cpu0


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
@pytest.mark.parametrize("name", ["cartpole-swingup", "gym:Pendulum-v1"])
def test_device_cuda(name):
    env = make_env(name, device="cuda", seed=0)
    td = env.rollout(3)
    assert td.device.type == "cuda"
    assert td["next", "observation"].device.type == "cuda"
