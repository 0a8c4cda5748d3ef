"""Agent steps per second: ``make_env`` against TorchRL's DMControlEnv + FrameSkipTransform.

Usage: ``python benchmarks/bench_env.py --steps 100``

All paths run cartpole-swingup at action repeat 8 in the same process. The pixel baselines
render at every inner step (``FrameSkipTransform`` steps the pixel env 8 times): once at
dm_control's default 240x320 with the last frame resized to 64x64 by
``torch.nn.functional.interpolate`` (as TorchRL's sota Dreamer config does, with ``Resize``),
once rendered at 64x64 directly (``DMControlWrapper(..., render_kwargs=...)``: the best a
TorchRL user can do with ``FrameSkipTransform``). ``make_env`` steps the physics 8 times and
renders once at 64x64, so the two ratios separate the render size from the number of renders.
``make_env`` also runs its standard transforms (StepCounter, RewardSum, InitTracker,
DoubleToFloat), which the baselines do not. The last column is each path's time over ``make_env``'s.
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import argparse  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402

import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402
from dm_control import suite  # noqa: E402
from torchrl.data import Unbounded  # noqa: E402
from torchrl.envs import (  # noqa: E402
    CatTensors,
    DMControlEnv,
    DMControlWrapper,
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
        if pixels.shape[:2] == (self.size, self.size):  # rendered at the size: layout only
            return pixels.permute(2, 0, 1).contiguous()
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


def baseline(from_pixels: bool, render_size: int | None = None):
    """TorchRL's env with frame skip; pixels rendered at ``render_size`` (default 240x320)."""
    if from_pixels:
        if render_size is None:
            env = DMControlEnv("cartpole", "swingup", from_pixels=True, pixels_only=True)
        else:  # DMControlEnv passes render_kwargs on to the task: the wrapper takes them
            env = DMControlWrapper(
                suite.load("cartpole", "swingup"),
                from_pixels=True,
                pixels_only=True,
                render_kwargs={"height": render_size, "width": render_size},
            )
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
    for from_pixels in (True, False):
        paths = {"TorchRL DMControlEnv + FrameSkipTransform(8)": baseline(from_pixels)}
        if from_pixels:
            paths["  the same, rendered at 64x64"] = baseline(True, render_size=64)
        paths["torchrl_dmwm make_env"] = ours(from_pixels)
        key = "pixels" if from_pixels else "observation"
        steps = args.steps if from_pixels else state_steps
        secs = time_pair(list(paths.values()), steps, args.repeats)
        for (label, env), sec in zip(paths.items(), secs, strict=True):
            shape = list(env.observation_spec[key].shape)
            obs = f"pixels {shape}" if from_pixels else f"state {shape}"
            print(f"{label:<44} {obs:<20} {sec * 1e3:8.2f} {1 / sec:9.1f} {sec / secs[-1]:6.1f}x")
            env.close()


if __name__ == "__main__":
    main()
