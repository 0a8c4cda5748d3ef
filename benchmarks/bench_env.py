"""Agent steps per second: ``make_env`` against TorchRL's DMControlEnv + FrameSkipTransform.

Usage: ``python benchmarks/bench_env.py --steps 100``

Both paths run cartpole-swingup at action repeat 8 in the same process. The baseline renders
every inner step at dm_control's default 240x320 (``FrameSkipTransform``) and resizes the last
frame to 64x64 with ``torch.nn.functional.interpolate``; ``make_env`` steps the physics 8 times
and renders once at 64x64. ``make_env`` also runs its standard transforms (StepCounter,
RewardSum, InitTracker, DoubleToFloat), which the baseline does not.
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import argparse  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402

import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402
from torchrl.data import Unbounded  # noqa: E402
from torchrl.envs import (  # noqa: E402
    CatTensors,
    DMControlEnv,
    DoubleToFloat,
    FrameSkipTransform,
    Transform,
    TransformedEnv,
)

from torchrl_dmwm.envs import make_env  # noqa: E402

ACTION_REPEAT = 8


class InterpolateResize(Transform):
    """Resizes ``uint8 [H, W, 3]`` pixels to ``uint8 [3, size, size]`` (bilinear)."""

    def __init__(self, size: int = 64):
        super().__init__(in_keys=["pixels"], out_keys=["pixels"])
        self.size = size

    def _apply_transform(self, pixels: torch.Tensor) -> torch.Tensor:
        x = pixels.permute(2, 0, 1).unsqueeze(0).float()
        x = F.interpolate(x, size=(self.size, self.size), mode="bilinear", antialias=True)
        return x.squeeze(0).round().clamp(0, 255).to(torch.uint8)

    def _reset(self, tensordict, tensordict_reset):
        return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec):
        spec = observation_spec["pixels"]
        observation_spec["pixels"] = Unbounded(
            shape=(3, self.size, self.size), dtype=torch.uint8, device=spec.device
        )
        return observation_spec


def baseline(from_pixels: bool):
    if from_pixels:
        env = DMControlEnv("cartpole", "swingup", from_pixels=True, pixels_only=True)
        return TransformedEnv(env, FrameSkipTransform(ACTION_REPEAT)).append_transform(
            InterpolateResize(64)
        )
    env = TransformedEnv(DMControlEnv("cartpole", "swingup"), FrameSkipTransform(ACTION_REPEAT))
    env.append_transform(DoubleToFloat())
    keys = [k for k in env.observation_spec.keys() if k in ("position", "velocity")]
    return env.append_transform(CatTensors(keys, "observation", sort=False))


def ours(from_pixels: bool):
    return make_env("cartpole-swingup", from_pixels=from_pixels, action_repeat=ACTION_REPEAT)


def time_env(env, steps: int, repeats: int) -> float:
    """Median seconds per agent step of a random-action rollout (reset excluded)."""
    env.set_seed(0)
    env.rollout(3, break_when_any_done=False)  # warm-up (renderer, caches)
    times = []
    for _ in range(repeats):
        td = env.reset()
        t0 = time.perf_counter()
        env.rollout(steps, break_when_any_done=False, auto_reset=False, tensordict=td)
        times.append((time.perf_counter() - t0) / steps)
    return statistics.median(times)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=100, help="agent steps per timed rollout")
    parser.add_argument("--repeats", type=int, default=3, help="timed rollouts (median kept)")
    parser.add_argument("--threads", type=int, default=1, help="torch.set_num_threads")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    print(
        f"cartpole-swingup, action repeat {ACTION_REPEAT}, {args.steps} agent steps x "
        f"{args.repeats} (median), torch threads {args.threads}, "
        f"MUJOCO_GL={os.environ['MUJOCO_GL']}"
    )
    header = f"{'path':<44} {'obs':<20} {'ms/step':>8} {'steps/s':>9} {'ratio':>7}"
    print(header)
    print("-" * len(header))
    for from_pixels in (True, False):
        rows = [
            ("TorchRL DMControlEnv + FrameSkipTransform(8)", baseline(from_pixels)),
            ("torchrl_dmwm make_env", ours(from_pixels)),
        ]
        key = "pixels" if from_pixels else "observation"
        results = []
        for label, env in rows:
            spec = env.observation_spec[key]
            obs = f"{key} {list(spec.shape)}" if from_pixels else f"state {list(spec.shape)}"
            results.append((label, obs, time_env(env, args.steps, args.repeats)))
            env.close()
        base = results[0][2]
        for label, obs, sec in results:
            print(f"{label:<44} {obs:<20} {sec * 1e3:8.2f} {1 / sec:9.1f} {base / sec:6.1f}x")


if __name__ == "__main__":
    main()
