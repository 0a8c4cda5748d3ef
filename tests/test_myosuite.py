"""MyoSuite tasks in ``make_env``: names, the optional dependency, specs, action repeat, pixels.

The tests that build envs skip when ``myosuite`` cannot be imported (it is an optional extra,
``pip install torchrl_dmwm[myosuite]``, which needs gymnasium<1.3).
"""

import subprocess
import sys

import pytest
import torch
from torchrl.data import Bounded
from torchrl.envs.utils import check_env_specs

from torchrl_dmwm.envs import MYOSUITE_TASKS, default_action_repeat, make_env

PAPER_IDS = {
    "myo-key-turn-hard": "myoHandKeyTurnRandom-v0",
    "myo-obj-hold-hard": "myoHandObjHoldRandom-v0",
    "myo-pen-twirl": "myoHandPenTwirlFixed-v0",
    "myo-reach-hard": "myoHandReachRandom-v0",
}


def _myosuite():
    return pytest.importorskip("myosuite")


def _sim(env):
    """The MuJoCo data of the MyoSuite env under the TorchRL wrapper."""
    return env.base_env._env.unwrapped


# ---------------------------------------------------------------------------- without myosuite


def test_paper_aliases_map_to_myosuite_ids():
    assert MYOSUITE_TASKS == PAPER_IDS


@pytest.mark.parametrize("name", [*PAPER_IDS, "myo:myoHandPoseRandom-v0", "Myo-Pen-Twirl"])
def test_default_action_repeat_is_one(name):
    assert default_action_repeat(name) == 1


def test_importing_the_package_does_not_import_myosuite():
    code = (
        "import sys, torchrl_dmwm, torchrl_dmwm.envs; "
        "from torchrl_dmwm.envs import make_env; "
        "assert 'myosuite' not in sys.modules, 'myosuite imported'"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=180)


@pytest.mark.parametrize("name", ["myo-reach-hard", "myo:myoHandKeyTurnRandom-v0"])
def test_missing_myosuite_raises_import_error_with_install_hint(monkeypatch, name):
    monkeypatch.setitem(sys.modules, "myosuite", None)  # `import myosuite` raises ImportError
    with pytest.raises(ImportError, match=r"pip install torchrl_dmwm\[myosuite\]"):
        make_env(name)


def test_unknown_name_lists_myosuite_aliases_and_prefix():
    with pytest.raises(ValueError) as info:
        make_env("myo-key-turn")
    closest, families = str(info.value).split("Valid families")
    assert "myo-key-turn-hard" in closest
    assert "myo:<id>" in families and "torchrl_dmwm[myosuite]" in families
    assert all(alias in families for alias in PAPER_IDS)


# ---------------------------------------------------------------------------- with myosuite


@pytest.mark.parametrize("name", list(PAPER_IDS))
def test_paper_task_specs_and_random_steps(name):
    _myosuite()
    env = make_env(name, seed=0)
    assert env.base_env._env.spec.id == PAPER_IDS[name]
    action_spec = env.action_spec
    assert isinstance(action_spec, Bounded) and action_spec.shape == (39,)
    obs_spec = env.observation_spec["observation"]
    assert obs_spec.dtype == torch.float32 and obs_spec.ndim == 1
    assert "pixels" not in env.observation_spec.keys()

    # Action repeat 1: one agent step is one MyoSuite step (its dt of simulated time).
    sim = _sim(env)
    assert env.base_env.wrapper_frame_skip == 1
    td = env.reset()
    t0 = sim.data.time
    td = env.step(env.rand_action(td))
    assert sim.data.time == pytest.approx(t0 + sim.dt)
    assert td["next", "step_count"].item() == 1

    td = env.rollout(4, auto_reset=True)
    obs = td["next", "observation"]
    assert obs.dtype == torch.float32 and obs.shape == (td.shape[0], *obs_spec.shape)
    assert torch.isfinite(obs).all() and torch.isfinite(td["next", "reward"]).all()
    assert td["next", "reward"].dtype == torch.float32


def test_check_env_specs_and_wrong_action_shape():
    _myosuite()
    env = make_env("myo-obj-hold-hard", seed=0)
    check_env_specs(env, seed=0)
    td = env.reset()
    td["action"] = torch.zeros(38)
    with pytest.raises(ValueError, match="shape"):
        env.step(td)


def test_myo_prefix_takes_any_registered_id_and_rejects_unknown_ids():
    _myosuite()
    env = make_env("myo:myoHandPenTwirlRandom-v0")
    assert env.action_spec.shape == (39,)
    with pytest.raises(ValueError, match="Closest matches: myoHandPenTwirlRandom-v0"):
        make_env("myo:myoHandPenTwirlRandom-v1")
    with pytest.raises(ValueError, match="MyoSuite id"):
        make_env("myo:Pendulum-v1")  # a gymnasium id, not a MyoSuite one


def test_action_repeat_and_episode_length_in_agent_steps():
    _myosuite()
    env = make_env("myo-pen-twirl", action_repeat=2, max_episode_steps=3, seed=0)
    sim = _sim(env)
    td = env.reset()
    t0 = sim.data.time
    td = env.step(td.set("action", torch.zeros(39)))
    assert sim.data.time == pytest.approx(t0 + 2 * sim.dt)
    td = env.rollout(10, policy=lambda td: td.set("action", torch.zeros(39)))
    assert td.shape == (3,) and td["next", "truncated"][-1].item()


def test_same_seed_same_actions_same_observations():
    _myosuite()
    actions = torch.rand(3, 39) * 2 - 1
    runs = []
    for _ in range(2):
        env = make_env("myo-reach-hard", seed=3)
        td = env.reset()
        obs = [td["observation"]]
        for action in actions:
            td = env.step(td.set("action", action))
            obs.append(td["next", "observation"])
            td = td["next"]
        runs.append(torch.stack(obs))
    torch.testing.assert_close(runs[0], runs[1])


@pytest.mark.pixels
def test_pixels_are_rendered_once_per_agent_step(monkeypatch):
    _myosuite()
    env = make_env("myo-pen-twirl", from_pixels=True, image_size=32, action_repeat=2, seed=0)
    assert env.base_env._camera == "hand_side_inter"
    assert "pixels" in env.observation_spec.keys()
    assert "observation" not in env.observation_spec.keys()
    renderer = env.base_env._renderer
    render, calls = renderer.render, []
    monkeypatch.setattr(renderer, "render", lambda: calls.append(1) or render())
    td = env.rollout(2, policy=lambda td: td.set("action", torch.zeros(39)))
    assert len(calls) == 3  # reset + one frame per agent step, not per env step
    pixels = td["next", "pixels"]
    assert pixels.dtype == torch.uint8 and pixels.shape == (2, 3, 32, 32)
    assert pixels.float().std() > 0  # a rendered scene, not a blank frame
    env.close()
