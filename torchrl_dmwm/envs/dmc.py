"""DeepMind Control env with the action repeat inside the env, before rendering.

TorchRL's ``DMControlEnv(frame_skip=k, from_pixels=True)`` (and ``FrameSkipTransform``) render
a frame at every inner step. :class:`DMCEnv` repeats the action on the raw dm_control
environment and renders once per agent step, directly at the requested size.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from torchrl.envs import DMControlEnv, DMControlWrapper

if TYPE_CHECKING:
    import dm_env

__all__ = ["ActionRepeat", "DMCEnv"]


class ActionRepeat:
    """A dm_env-style wrapper that repeats each action ``repeat`` times on the physics.

    Rewards of the inner steps are summed; the loop stops early at the first inner
    ``timestep.last()`` (time limit or termination), and the returned step type and
    discount are those of the last inner step. Actions are validated: a wrong shape or a
    non-finite value raises ``ValueError``; values outside the bounds are clipped to them.

    Args:
        env: a dm_control ``control.Environment`` (or any dm_env with a ``physics``).
        repeat: the number of physics control steps per agent step (>= 1).
    """

    def __init__(self, env, repeat: int = 1):
        if not isinstance(repeat, (int, np.integer)) or isinstance(repeat, bool) or repeat < 1:
            raise ValueError(f"action_repeat must be an integer >= 1, got {repeat!r}")
        self._env = env
        self._repeat = int(repeat)
        spec = env.action_spec()
        self._shape = tuple(spec.shape)
        self._dtype = spec.dtype
        self._low = np.broadcast_to(np.asarray(spec.minimum, dtype=spec.dtype), self._shape)
        self._high = np.broadcast_to(np.asarray(spec.maximum, dtype=spec.dtype), self._shape)

    @property
    def repeat(self) -> int:
        """Physics control steps per agent step."""
        return self._repeat

    def check_action(self, action) -> np.ndarray:
        """Returns ``action`` as an array of the spec's dtype, clipped to the spec's bounds.

        Raises:
            ValueError: if the shape differs from the action spec's or a value is NaN/inf.
        """
        action = np.asarray(action, dtype=self._dtype)
        if action.shape != self._shape:
            raise ValueError(
                f"action has shape {tuple(action.shape)}, the action spec expects {self._shape}"
            )
        if not np.all(np.isfinite(action)):
            raise ValueError(f"action contains NaN or inf values: {action}")
        return np.clip(action, self._low, self._high)

    def reset(self) -> dm_env.TimeStep:
        """Resets the wrapped environment."""
        return self._env.reset()

    def step(self, action) -> dm_env.TimeStep:
        """Steps the physics up to ``repeat`` times with the same (clipped) action."""
        action = self.check_action(action)
        reward = 0.0
        for _ in range(self._repeat):
            timestep = self._env.step(action)
            if timestep.reward is not None:
                reward += timestep.reward
            if timestep.last():
                break
        return timestep._replace(reward=reward)

    def observation_spec(self):
        """The wrapped environment's observation spec."""
        return self._env.observation_spec()

    def action_spec(self):
        """The wrapped environment's action spec."""
        return self._env.action_spec()

    def reward_spec(self):
        """The wrapped environment's reward spec."""
        return self._env.reward_spec()

    def discount_spec(self):
        """The wrapped environment's discount spec."""
        return self._env.discount_spec()

    def close(self):
        """Closes the wrapped environment."""
        return self._env.close()

    def __getattr__(self, name):
        # physics, task, control_timestep, ... come from the wrapped env.
        if name == "_env":
            raise AttributeError(name)
        return getattr(self._env, name)


class DMCEnv(DMControlEnv):
    """TorchRL ``DMControlEnv`` whose action repeat happens before rendering.

    The physics is stepped ``action_repeat`` times with the same action, the rewards are
    summed, the inner loop stops at the first ``timestep.last()``, and with
    ``from_pixels=True`` a single ``image_size`` x ``image_size`` frame is rendered per agent
    step (pixels only, ``uint8`` ``[H, W, 3]`` under ``"pixels"``). Out-of-bounds actions are
    clipped to the action spec's bounds; a wrong action shape raises ``ValueError``.

    Args:
        env_name: dm_control domain, e.g. ``"cartpole"``.
        task_name: dm_control task, e.g. ``"swingup"``.

    Keyword Args:
        action_repeat: physics control steps per agent step. Defaults to 1.
        from_pixels: return rendered pixels only (no state entries). Defaults to False.
        image_size: rendered height and width. Defaults to 64.
        camera_id: MuJoCo camera used for rendering. Defaults to 0.
        **kwargs: TorchRL env arguments (``device``, ``batch_size``, ...); any other key is
            passed to the dm_control task (e.g. ``time_limit`` in seconds, ``random``).
    """

    def __init__(
        self,
        env_name: str,
        task_name: str,
        *,
        action_repeat: int = 1,
        from_pixels: bool = False,
        image_size: int = 64,
        camera_id: int | str = 0,
        **kwargs,
    ):
        if kwargs.get("frame_skip", 1) != 1:
            raise ValueError("DMCEnv repeats actions itself: use action_repeat, not frame_skip")
        if kwargs.pop("pixels_only", True) is not True:
            raise ValueError("DMCEnv supports pixels_only=True only")
        super().__init__(
            env_name,
            task_name,
            action_repeat=action_repeat,
            from_pixels=from_pixels,
            image_size=int(image_size),
            camera_id=camera_id,
            **kwargs,
        )

    def _build_env(
        self,
        env_name: str,
        task_name: str,
        action_repeat: int = 1,
        from_pixels: bool = False,
        image_size: int = 64,
        camera_id: int | str = 0,
        _seed: int | None = None,
        **task_kwargs,
    ):
        from dm_control import suite

        self.env_name = env_name
        self.task_name = task_name
        self.action_repeat = int(action_repeat)
        if _seed is not None:
            task_kwargs["random"] = np.random.RandomState(_seed)
        env = ActionRepeat(suite.load(env_name, task_name, task_kwargs=task_kwargs), action_repeat)
        # DMControlEnv._build_env would forward render_kwargs to the task: skip to the wrapper's,
        # which puts dm_control's pixels.Wrapper (one render per step() call) over ActionRepeat.
        return DMControlWrapper._build_env(
            self,
            env,
            from_pixels=from_pixels,
            pixels_only=True,
            render_kwargs={"height": image_size, "width": image_size},
            camera_id=camera_id,
        )

    def __repr__(self) -> str:
        return (
            f"{self.__class__.__name__}(env={self.env_name}, task={self.task_name}, "
            f"action_repeat={self.action_repeat}, from_pixels={self.from_pixels}, "
            f"batch_size={self.batch_size})"
        )
