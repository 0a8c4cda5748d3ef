"""``make_env``: the paper's DMC and MyoSuite tasks and gymnasium envs, with standard transforms."""

from __future__ import annotations

import difflib
import math

import numpy as np
import torch
from torchrl.data import Bounded, Composite
from torchrl.envs import (
    CatTensors,
    DoubleToFloat,
    GymEnv,
    GymWrapper,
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
    "MYOSUITE_CAMERA",
    "MYOSUITE_TASKS",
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

#: The 4 MyoSuite tasks of the paper (39 muscle actuations, action repeat 1): name -> MyoSuite id.
#: "Hard" is MyoSuite's ``Random`` variant (random targets / initial states), as in TD-MPC2's
#: ``myo-*`` names; Pen Twirl without "Hard" is the ``Fixed`` variant.
MYOSUITE_TASKS: dict[str, str] = {
    "myo-key-turn-hard": "myoHandKeyTurnRandom-v0",
    "myo-obj-hold-hard": "myoHandObjHoldRandom-v0",
    "myo-pen-twirl": "myoHandPenTwirlFixed-v0",
    "myo-reach-hard": "myoHandReachRandom-v0",
}
_MYOSUITE_ACTION_REPEAT = 1

#: Render camera of MyoSuite pixel observations, used when the model has it (else the free camera).
MYOSUITE_CAMERA = "hand_side_inter"

_GYM_PREFIX = "gym:"
_MYO_PREFIX = "myo:"
_MYOSUITE_INSTALL = "pip install torchrl_dmwm[myosuite]"
_FAMILIES = (
    f"DMC tasks of the paper, '<domain>-<task>': {', '.join(DMC_TASKS)}; "
    f"MyoSuite tasks of the paper: {', '.join(MYOSUITE_TASKS)}, and any MyoSuite id as "
    f"'{_MYO_PREFIX}<id>' (e.g. '{_MYO_PREFIX}myoHandPoseRandom-v0'; both need "
    f"`{_MYOSUITE_INSTALL}`); gymnasium envs, '{_GYM_PREFIX}<id>' (e.g. '{_GYM_PREFIX}Pendulum-v1')"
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
        candidates = [*DMC_TASKS, *MYOSUITE_TASKS, f"{_GYM_PREFIX}<id>", f"{_MYO_PREFIX}<id>"]
        raise _unknown(name, candidates, "env name")
    return DMC_TASKS[key]


def _myosuite_id(name: str) -> str | None:
    """The MyoSuite id of ``name`` (``"myo:<id>"`` or a paper alias), ``None`` if not MyoSuite."""
    if name.startswith(_MYO_PREFIX):
        return name[len(_MYO_PREFIX) :]
    return MYOSUITE_TASKS.get(name.strip().lower())


def default_action_repeat(name: str) -> int:
    """The paper's action repeat for an env name (see :func:`make_env`)."""
    if name.startswith(_GYM_PREFIX):
        return _GYM_ACTION_REPEAT
    if _myosuite_id(name) is not None:
        return _MYOSUITE_ACTION_REPEAT
    domain, _ = _resolve_dmc(name)
    return DMC_ACTION_REPEAT.get(domain, _OTHER_DMC_ACTION_REPEAT)


class _CheckedActions:
    """Mixin for gym envs: rejects wrong action shapes and non-finite values, clips to bounds."""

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


class _CheckedGymEnv(_CheckedActions, GymEnv):
    """``GymEnv`` that rejects wrong action shapes and non-finite values, and clips to bounds."""


class _MyoSuiteEnv(_CheckedActions, GymWrapper):
    """A MyoSuite gymnasium env, with state observations or one rendered frame per agent step.

    With ``image_size`` set, the observation is ``"pixels"`` only (``uint8 [H, W, 3]``), rendered
    by a ``mujoco.Renderer`` from ``camera`` after the ``frame_skip`` env steps of an agent step
    (and after reset); otherwise it is MyoSuite's flat ``"observation"`` vector.
    """

    def __init__(self, env, *, image_size: int | None = None, camera: int | str = -1, **kwargs):
        self._image_size = image_size
        self._camera = camera
        self._renderer = None
        super().__init__(env=env, **kwargs)

    def _build_env(self, env, **kwargs):
        env = super()._build_env(env, **kwargs)
        if self._image_size is not None:
            import mujoco

            # MuJoCo's offscreen buffer (model.vis.global_.offwidth/offheight) bounds the size.
            try:
                self._renderer = mujoco.Renderer(
                    env.unwrapped.model, height=self._image_size, width=self._image_size
                )
            except mujoco.FatalError as err:
                raise RuntimeError(
                    f"MuJoCo could not create an OpenGL context to render MyoSuite pixels "
                    f"({err}). For headless rendering set MUJOCO_GL=egl (or osmesa) before "
                    f"importing torchrl.envs or torchrl_dmwm."
                ) from err
        return env

    def _make_specs(self, env, batch_size=None):
        super()._make_specs(env, batch_size=batch_size)
        if self._renderer is not None:
            size = self._image_size
            pixels = Bounded(
                low=0,
                high=255,
                shape=(*self.batch_size, size, size, 3),
                dtype=torch.uint8,
                device=self.device,
            )
            self.observation_spec = Composite(pixels=pixels, shape=self.batch_size)

    def read_obs(self, observations):
        if self._renderer is None:
            return super().read_obs(observations)
        self._renderer.update_scene(self._env.unwrapped.data, camera=self._camera)
        return {"pixels": torch.from_numpy(self._renderer.render().copy())}

    def close(self, *, raise_if_closed: bool = True):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        super().close(raise_if_closed=raise_if_closed)


def _import_myosuite():
    """Imports MyoSuite (which registers its envs in gymnasium); returns ``gymnasium``."""
    try:
        import myosuite  # noqa: F401
    except ImportError as err:
        raise ImportError(
            f"MyoSuite tasks need the optional `myosuite` package, which could not be imported "
            f"({err}). Install it with `{_MYOSUITE_INSTALL}`."
        ) from err
    import gymnasium

    return gymnasium


def _make_myo(myo_id, *, from_pixels, image_size, action_repeat, device, max_episode_steps, camera):
    gymnasium = _import_myosuite()
    myo_ids = [
        k for k, spec in gymnasium.registry.items() if str(spec.entry_point).startswith("myosuite")
    ]
    if myo_id not in myo_ids:
        raise _unknown(myo_id, myo_ids, "MyoSuite id")
    kwargs = {}
    if max_episode_steps is not None:
        # gymnasium's TimeLimit counts env steps; StepCounter below counts agent steps.
        kwargs["max_episode_steps"] = max_episode_steps * action_repeat
    gym_env = gymnasium.make(myo_id, disable_env_checker=True, **kwargs)
    if camera is None:
        model = gym_env.unwrapped.model
        cameras = [model.camera(i).name for i in range(model.ncam)]
        camera = MYOSUITE_CAMERA if MYOSUITE_CAMERA in cameras else -1
    with set_gym_backend("gymnasium"):
        env = _MyoSuiteEnv(
            gym_env,
            image_size=image_size if from_pixels else None,
            camera=camera,
            frame_skip=action_repeat,
            device=device,
        )
    obs = [PermuteTransform((-1, -3, -2), in_keys=["pixels"])] if from_pixels else []
    return env, _standard_transforms(obs, max_episode_steps)


def _standard_transforms(observation: list, max_episode_steps: int | None) -> list:
    """float32 values, the task's observation transforms, then step count, return, is_init."""
    return [
        DoubleToFloat(),
        *observation,
        StepCounter(max_steps=max_episode_steps),
        RewardSum(),
        InitTracker(),
    ]


def _make_gym(gym_id, *, from_pixels, action_repeat, device, max_episode_steps):
    if from_pixels:
        raise ValueError(
            "from_pixels=True is supported for DMC and MyoSuite tasks only, not for gym envs"
        )
    import gymnasium

    if gym_id not in gymnasium.registry:
        raise _unknown(gym_id, gymnasium.registry.keys(), "gymnasium id")
    kwargs = {}
    if max_episode_steps is not None:
        # gymnasium's TimeLimit counts env steps; StepCounter below counts agent steps.
        kwargs["max_episode_steps"] = max_episode_steps * action_repeat
    with set_gym_backend("gymnasium"):
        env = _CheckedGymEnv(gym_id, frame_skip=action_repeat, device=device, **kwargs)
    return env, _standard_transforms([], max_episode_steps)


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
    transforms = _standard_transforms(obs, max_episode_steps)
    return env, transforms


def _positive_int(name: str, value) -> int:
    """``value`` as an int, or a ValueError naming ``name`` (bools and floats are refused)."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ValueError(f"{name} must be a positive int, got {value!r}")
    return int(value)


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
    """Builds a TorchRL env for one of the paper's DMC or MyoSuite tasks or a gymnasium id.

    DMC envs repeat the action inside the env (physics stepped ``action_repeat`` times,
    rewards summed, stopping at the first ``timestep.last()``) and render one frame per agent
    step. Observations: ``"pixels"`` (``uint8 [3, image_size, image_size]``, pixels only) when
    ``from_pixels``, else one float32 ``"observation"`` vector (the dm_control entries
    concatenated in their spec order). Transforms: ``DoubleToFloat``, ``StepCounter``,
    ``RewardSum``, ``InitTracker``. Actions outside the action spec's bounds are clipped to
    them (so they act exactly like the clipped action); a wrong action shape or a NaN/inf
    value raises ``ValueError``.

    MyoSuite envs (optional dependency, ``pip install torchrl_dmwm[myosuite]``) are MyoSuite's
    gymnasium envs with the same transforms: state observations are MyoSuite's flat float32
    ``"observation"`` vector; pixels are rendered by MuJoCo (``MUJOCO_GL``, e.g. ``egl``) from
    ``MYOSUITE_CAMERA`` once per agent step. Episodes end at MyoSuite's own terminations (e.g.
    a dropped pen) and time limits.

    Args:
        name: ``"<domain>-<task>"`` for a DMC task of the paper (e.g. ``"cartpole-swingup"``,
            ``"cup-catch"`` for dm_control's ``ball_in_cup catch``; see ``DMC_TASKS``), one of
            the paper's MyoSuite tasks (``"myo-key-turn-hard"``, ``"myo-obj-hold-hard"``,
            ``"myo-pen-twirl"``, ``"myo-reach-hard"``; see ``MYOSUITE_TASKS``),
            ``"myo:<id>"`` for any MyoSuite id (e.g. ``"myo:myoHandPoseRandom-v0"``) or
            ``"gym:<id>"`` for a gymnasium env (e.g. ``"gym:Pendulum-v1"``).
        from_pixels: pixel observations (DMC and MyoSuite only).
        image_size: rendered height and width in pixels.
        action_repeat: env steps per agent step; ``None`` takes the paper's value for the
            domain (``DMC_ACTION_REPEAT``; other DMC domains 2, MyoSuite and gym 1). For
            MyoSuite and gym it uses TorchRL's ``frame_skip`` (rewards summed, stopping at the
            first termination or truncation).
        seed: if given, seeds the env (same seed, same actions: same observations and rewards).
        device: device of the env's outputs.
        max_episode_steps: episode length in agent steps. ``None``: DMC's 1000 env steps,
            i.e. ``ceil(1000 / action_repeat)`` agent steps, or gymnasium's (MyoSuite's) own
            time limit. When given for DMC, dm_control's time limit is lifted and
            ``StepCounter`` truncates.
        camera_id: MuJoCo render camera; ``None`` takes ``DMC_CAMERA`` (quadruped 2, else 0)
            for DMC and ``MYOSUITE_CAMERA`` for MyoSuite (the free camera, -1, for models
            without it).

    Returns:
        A ``TransformedEnv``.

    Raises:
        ValueError: for an unknown name (the message lists the valid families and the closest
            matches), ``from_pixels`` with a gym env, or invalid sizes.
        ImportError: for a MyoSuite task when ``myosuite`` cannot be imported.
        RuntimeError: for MyoSuite pixels when MuJoCo has no OpenGL context (``MUJOCO_GL``).
    """
    if not isinstance(name, str):
        raise TypeError(f"name must be a str, got {type(name).__name__}")
    if action_repeat is None:
        action_repeat = default_action_repeat(name)
    action_repeat = _positive_int("action_repeat", action_repeat)
    if max_episode_steps is not None:
        max_episode_steps = _positive_int("max_episode_steps", max_episode_steps)
    if from_pixels:
        image_size = _positive_int("image_size", image_size)

    myo_id = _myosuite_id(name)
    if name.startswith(_GYM_PREFIX):
        env, transforms = _make_gym(
            name[len(_GYM_PREFIX) :],
            from_pixels=from_pixels,
            action_repeat=action_repeat,
            device=device,
            max_episode_steps=max_episode_steps,
        )
    elif myo_id is not None:
        env, transforms = _make_myo(
            myo_id,
            from_pixels=from_pixels,
            image_size=image_size,
            action_repeat=action_repeat,
            device=device,
            max_episode_steps=max_episode_steps,
            camera=camera_id,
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
