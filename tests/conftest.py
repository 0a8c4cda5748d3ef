"""Test configuration: headless rendering, RNG isolation, markers."""

import os

# MuJoCo reads MUJOCO_GL when it is first imported: set it before anything imports it.
os.environ.setdefault("MUJOCO_GL", "egl")

import random  # noqa: E402

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402


@pytest.fixture(autouse=True)
def _restore_rng_state():
    """Seed every test and restore torch / numpy / random RNG states afterwards."""
    torch_state = torch.get_rng_state()
    np_state = np.random.get_state()
    py_state = random.getstate()
    torch.manual_seed(0)
    np.random.seed(0)
    random.seed(0)
    yield
    torch.set_rng_state(torch_state)
    np.random.set_state(np_state)
    random.setstate(py_state)


@pytest.fixture(scope="session")
def tiny_run_dir(tmp_path_factory):
    """A finished tiny run of the training script (state cartpole-swingup, dmwm_ac): its dir.

    For tests that read a run (checkpoint, replay, logs) without changing it.
    """
    import subprocess
    import sys

    from tests.test_example import SCRIPT, TINY

    tmp = tmp_path_factory.mktemp("tiny_run")
    run_dir = tmp / "run"
    args = [sys.executable, str(SCRIPT), f"hydra.run.dir={run_dir}", *TINY]
    subprocess.run(args, cwd=tmp, check=True, capture_output=True, timeout=240)
    return run_dir
