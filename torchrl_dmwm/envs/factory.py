"""``make_env``: the paper's DMC tasks and gymnasium envs with the project's transforms."""

from __future__ import annotations

import difflib
import math

import numpy as np
import torch
from torchrl.data import Bounded
from torchrl.envs import (
    CatTensors,
    DoubleToFloat,
    GymEnv,
    InitTracker,
    PermuteTransform,
    RewardSum,
    StepCounter,
    TransformedEnv,
)
from torchrl.envs.libs.gym import set_gym_backend

from torchrl_dmwm.envs.dmc import DMCEnv

__all__ = [
    "DMC_ACTION_REPEAT",
    "DMC_CAMERA",
    "DMC_EPISODE_ENV_STEPS",
    "DMC_TASKS",
    "default_action_repeat",
    "make_env",
]

#: The 20 DMC tasks of the paper (Appendix, logical consistency table): name -> (domain, task).
DMC_TASKS: dict[str, tuple[str, str]] = {
    "acrobot-swingup": ("acrobot", "swingup"),
    "cartpole-balance": ("cartpole", "balance"),
    "cartpole-balance_sparse": ("cartpole", "balance_sparse"),
    "cartpole-swingup": ("cartpole", "swingup"),
    "cartpole-swingup_sparse": ("cartpole", "swingup_sparse"),
    "cheetah-run": ("cheetah", "run"),
    "cup-catch": ("ball_in_cup", "catch"),
    "finger-spin": ("finger", "spin"),
    "finger-turn_easy": ("finger", "turn_easy"),
    "finger-turn_hard": ("finger", "turn_hard"),
    "hopper-hop": ("hopper", "hop"),
    "hopper-stand": ("hopper", "stand"),
    "pendulum-swingup": ("pendulum", "swingup"),
    "quadruped-run": ("quadruped", "run"),
    "quadruped-walk": ("quadruped", "walk"),
    "reacher-easy": ("reacher", "easy"),
    "reacher-hard": ("reacher", "hard"),
    "walker-run": ("walker", "run"),
    "walker-stand": ("walker", "stand"),
    "walker-walk": ("walker", "walk"),
}
_DMC_ALIASES = {"ball_in_cup-catch": "cup-catch"}

#: Paper's action repeat per dm_control domain (Table 2); other domains use 2, gym uses 1.
DMC_ACTION_REPEAT: dict[str, int] = {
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
_OTHER_DMC_ACTION_REPEAT = 2
_GYM_ACTION_REPEAT = 1

#: Render camera per domain (Dreamer convention: quadruped uses camera 2); others use 0.
DMC_CAMERA: dict[str, int] = {"quadruped": 2}

#: dm_control's default episode length in env (control) steps.
DMC_EPISODE_ENV_STEPS = 1000

_GYM_PREFIX = "gym:"
_FAMILIES = (
    f"DMC tasks of the paper, '<domain>-<task>': {', '.join(DMC_TASKS)}; "
    f"gymnasium envs, '{_GYM_PREFIX}<id>' (e.g. '{_GYM_PREFIX}Pendulum-v1')"
)


def _unknown(name: str, candidates, what: str) -> ValueError:
    by_lower = {c.lower(): c for c in candidates}
    close = difflib.get_close_matches(name.lower(), list(by_lower), n=5, cutoff=0.5)
    close = [by_lower[c] for c in close]
    hint = f" Closest matches: {', '.join(close)}." if close else ""
    return ValueError(f"Unknown {what} {name!r}.{hint} Valid families: {_FAMILIES}.")


def _resolve_dmc(name: str) -> tuple[str, str]:
    key = name.strip().lower()
    if key.startswith("dmc:"):
        key = key[4:]
    key = _DMC_ALIASES.get(key, key)
    if key not in DMC_TASKS:
        raise _unknown(name, list(DMC_TASKS) + [f"{_GYM_PREFIX}<id>"], "env name")
    return DMC_TASKS[key]


def default_action_repeat(name: str) -> int:
    """The paper's action repeat for an env name (see :func:`make_env`)."""
    if name.startswith(_GYM_PREFIX):
        return _GYM_ACTION_REPEAT
    domain, _ = _resolve_dmc(name)
    return DMC_ACTION_REPEAT.get(domain, _OTHER_DMC_ACTION_REPEAT)


class _CheckedGymEnv(GymEnv):
    """``GymEnv`` that rejects wrong action shapes and non-finite values, and clips to bounds."""

    def read_action(self, action):
        spec = self.action_spec
        if tuple(action.shape) != tuple(spec.shape):
            raise ValueError(
                f"action has shape {tuple(action.shape)}, the action spec expects "
                f"{tuple(spec.shape)}"
            )
        if isinstance(spec, Bounded):
            if action.is_floating_point() and not torch.isfinite(action).all():
                raise ValueError(f"action contains NaN or inf values: {action}")
            action = action.clamp(spec.space.low, spec.space.high)
        return super().read_action(action)


def _make_gym(gym_id, *, from_pixels, action_repeat, device, max_episode_steps):
    if from_pixels:
        raise ValueError("from_pixels=True is supported for DMC tasks only, not for gym envs")
    import gymnasium

    if gym_id not in gymnasium.registry:
        raise _unknown(gym_id, gymnasium.registry.keys(), "gymnasium id")
    kwargs = {}
    if max_episode_steps is not None:
        # gymnasium's TimeLimit counts env steps; StepCounter below counts agent steps.
        kwargs["max_episode_steps"] = max_episode_steps * action_repeat
    with set_gym_backend("gymnasium"):
        env = _CheckedGymEnv(gym_id, frame_skip=action_repeat, device=device, **kwargs)
    transforms = [
        DoubleToFloat(),
        StepCounter(max_steps=max_episode_steps),
        RewardSum(),
        InitTracker(),
    ]
    return env, transforms


def _make_dmc(name, *, from_pixels, image_size, action_repeat, device, max_episode_steps, camera):
    domain, task = _resolve_dmc(name)
    task_kwargs = {}
    if max_episode_steps is None:
        max_episode_steps = math.ceil(DMC_EPISODE_ENV_STEPS / action_repeat)
    else:
        # The episode length is set in agent steps by StepCounter, not by dm_control.
        task_kwargs["time_limit"] = float("inf")
    env = DMCEnv(
        domain,
        task,
        action_repeat=action_repeat,
        from_pixels=from_pixels,
        image_size=image_size,
        camera_id=DMC_CAMERA.get(domain, 0) if camera is None else camera,
        device=device,
        **task_kwargs,
    )
    if from_pixels:
        obs = [PermuteTransform((-1, -3, -2), in_keys=["pixels"])]
    else:
        keys = list(env.observation_spec.keys())
        obs = [CatTensors(in_keys=keys, out_key="observation", del_keys=True, sort=False)]
    transforms = [
        DoubleToFloat(),
        *obs,
        StepCounter(max_steps=max_episode_steps),
        RewardSum(),
        InitTracker(),
    ]
    return env, transforms


def make_env(
    name: str,
    *,
    from_pixels: bool = False,
    image_size: int = 64,
    action_repeat: int | None = None,
    seed: int | None = None,
    device: torch.device | str = "cpu",
    max_episode_steps: int | None = None,
    camera_id: int | None = None,
) -> TransformedEnv:
    """Builds a TorchRL env for one of the paper's DMC tasks or a gymnasium id.

    DMC envs repeat the action inside the env (physics stepped ``action_repeat`` times,
    rewards summed, stopping at the first ``timestep.last()``) and render one frame per agent
    step. Observations: ``"pixels"`` (``uint8 [3, image_size, image_size]``, pixels only) when
    ``from_pixels``, else one float32 ``"observation"`` vector (the dm_control entries
    concatenated in their spec order). Transforms: ``DoubleToFloat``, ``StepCounter``,
    ``RewardSum``, ``InitTracker``. Actions outside the action spec's bounds are clipped to
    them (so they act exactly like the clipped action); a wrong action shape or a NaN/inf
    value raises ``ValueError``.

    Args:
        name: ``"<domain>-<task>"`` for a DMC task of the paper (e.g. ``"cartpole-swingup"``,
            ``"cup-catch"`` for dm_control's ``ball_in_cup catch``; see ``DMC_TASKS``) or
            ``"gym:<id>"`` for a gymnasium env (e.g. ``"gym:Pendulum-v1"``).
        from_pixels: pixel observations (DMC only).
        image_size: rendered height and width in pixels.
        action_repeat: env steps per agent step; ``None`` takes the paper's value for the
            domain (``DMC_ACTION_REPEAT``; other DMC domains 2, gym 1). For gym it uses
            TorchRL's ``frame_skip``.
        seed: if given, seeds the env (same seed, same actions: same observations and rewards).
        device: device of the env's outputs.
        max_episode_steps: episode length in agent steps. ``None``: DMC's 1000 env steps,
            i.e. ``ceil(1000 / action_repeat)`` agent steps, or gymnasium's own time limit.
            When given for DMC, dm_control's time limit is lifted and ``StepCounter`` truncates.
        camera_id: MuJoCo render camera; ``None`` takes ``DMC_CAMERA`` (quadruped 2, else 0).

    Returns:
        A ``TransformedEnv``.

    Raises:
        ValueError: for an unknown name (the message lists the valid families and the closest
            matches), ``from_pixels`` with a gym env, or invalid sizes.
    """
    if not isinstance(name, str):
        raise TypeError(f"name must be a str, got {type(name).__name__}")
    if action_repeat is None:
        action_repeat = default_action_repeat(name)
    if isinstance(action_repeat, bool) or not isinstance(action_repeat, (int, np.integer)):
        raise ValueError(f"action_repeat must be a positive int, got {action_repeat!r}")
    if action_repeat < 1:
        raise ValueError(f"action_repeat must be a positive int, got {action_repeat!r}")
    if max_episode_steps is not None and max_episode_steps < 1:
        raise ValueError(f"max_episode_steps must be >= 1, got {max_episode_steps!r}")
    if from_pixels and image_size < 1:
        raise ValueError(f"image_size must be >= 1, got {image_size!r}")
    action_repeat = int(action_repeat)

    if name.startswith(_GYM_PREFIX):
        env, transforms = _make_gym(
            name[len(_GYM_PREFIX) :],
            from_pixels=from_pixels,
            action_repeat=action_repeat,
            device=device,
            max_episode_steps=max_episode_steps,
        )
    else:
        env, transforms = _make_dmc(
            name,
            from_pixels=from_pixels,
            image_size=image_size,
            action_repeat=action_repeat,
            device=device,
            max_episode_steps=max_episode_steps,
            camera=camera_id,
        )
    env = TransformedEnv(env)
    for transform in transforms:
        env.append_transform(transform)
    if seed is not None:
        env.set_seed(seed)
    return env
