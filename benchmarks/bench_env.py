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


def _prepare(env):
    env.set_seed(0)
    env.rollout(3, break_when_any_done=False)  # warm-up (renderer, caches)
    return env


def time_pair(envs, steps: int, repeats: int) -> list[float]:
    """Median over ``repeats`` passes of the mean seconds per random-action agent step.

    The envs are stepped alternately, one agent step each in turn, so that load changes on a
    shared machine hit all of them alike. Resets at episode ends count; the first one does not.
    """
    envs = [_prepare(env) for env in envs]
    passes = [[] for _ in envs]
    for _ in range(repeats):
        tds = [env.reset() for env in envs]
        totals = [0.0] * len(envs)
        for _ in range(steps):
            for i, env in enumerate(envs):
                td = env.rand_action(tds[i])
                t0 = time.perf_counter()
                _, tds[i] = env.step_and_maybe_reset(td)
                totals[i] += time.perf_counter() - t0
        for i, total in enumerate(totals):
            passes[i].append(total / steps)
    return [statistics.median(p) for p in passes]


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=100, help="agent steps per pixel rollout")
    parser.add_argument(
        "--state-steps", type=int, default=None, help="agent steps per state rollout (10 x steps)"
    )
    parser.add_argument("--repeats", type=int, default=3, help="timed rollouts (median kept)")
    parser.add_argument("--threads", type=int, default=1, help="torch.set_num_threads")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    state_steps = args.state_steps or 10 * args.steps

    print(
        f"cartpole-swingup, action repeat {ACTION_REPEAT}, {args.steps} (pixels) / "
        f"{state_steps} (state) agent steps x {args.repeats} passes, interleaved step by step "
        f"(median), torch threads {args.threads}, MUJOCO_GL={os.environ['MUJOCO_GL']}"
    )
    header = f"{'path':<44} {'obs':<20} {'ms/step':>8} {'steps/s':>9} {'ratio':>7}"
    print(header)
    print("-" * len(header))
    labels = ("TorchRL DMControlEnv + FrameSkipTransform(8)", "torchrl_dmwm make_env")
    for from_pixels in (True, False):
        envs = [baseline(from_pixels), ours(from_pixels)]
        key = "pixels" if from_pixels else "observation"
        steps = args.steps if from_pixels else state_steps
        secs = time_pair(envs, steps, args.repeats)
        for label, env, sec in zip(labels, envs, secs, strict=True):
            shape = list(env.observation_spec[key].shape)
            obs = f"pixels {shape}" if from_pixels else f"state {shape}"
            print(f"{label:<44} {obs:<20} {sec * 1e3:8.2f} {1 / sec:9.1f} {secs[0] / sec:6.1f}x")
            env.close()


if __name__ == "__main__":
    main()
