"""Which of dm_control's cartpole reward factors holds a trained agent's return down.

DMC's cartpole reward (``swingup`` and ``balance``, both dense) is the product of four factors,
each in ``[0, 1]``: ``upright = (cos θ + 1) / 2``, ``centered = (1 + tol(x, margin 2)) / 2``,
``small_control = (4 + tol(u, margin 1, quadratic)) / 5`` and ``small_velocity = (1 + tol(θ',
margin 5)) / 2``. This script loads runs' last checkpoints, plays deterministic episodes (as
the script's evaluation does) and prints, per run, the return and the mean of every factor
over the agent steps, read from the observation after each step (``[x, cos θ, sin θ, x', θ']``)
and the action taken. A factor far below 1 is what a better policy would have to fix: a mean
``small_control`` of 0.8 caps the return at 800, whatever the pole does.

    python benchmarks/cartpole_reward_terms.py runs/learning/cartpole-balance_dreamer_s0
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import torch  # noqa: E402
from dm_control.utils.rewards import tolerance  # noqa: E402

from torchrl_dmwm.evaluation.episodes import episode_returns  # noqa: E402
from torchrl_dmwm.evaluation.runs import (  # noqa: E402
    CHECKPOINT_FILE,
    HELD_OUT_SEED_OFFSET,
    play_checkpoint,
)

FACTORS = ("upright", "centered", "small_control", "small_velocity")


def reward_factors(observation: torch.Tensor, action: torch.Tensor) -> dict[str, torch.Tensor]:
    """The four factors of DMC's dense cartpole reward per step (``[..., 5]`` obs, ``[..., 1]``)."""
    obs, u = observation.double().numpy(), action.double().numpy()[..., 0]
    x, cos, angular_velocity = obs[..., 0], obs[..., 1], obs[..., 4]
    factors = {
        "upright": (cos + 1) / 2,
        "centered": (1 + tolerance(x, margin=2)) / 2,
        "small_control": (4 + tolerance(u, margin=1, value_at_margin=0, sigmoid="quadratic")) / 5,
        "small_velocity": (1 + tolerance(angular_velocity, margin=5)) / 2,
    }
    return {name: torch.as_tensor(value) for name, value in factors.items()}


def analyse(run_dir: str, episodes: int) -> dict:
    """Plays ``episodes`` held-out episodes of the run's last checkpoint; returns the means."""
    checkpoint = torch.load(f"{run_dir}/{CHECKPOINT_FILE}", map_location="cpu", weights_only=False)
    env_info = checkpoint["env"]
    if not env_info["name"].startswith("cartpole-") or env_info.get("from_pixels"):
        raise ValueError(f"{run_dir}: needs a state cartpole run, got {env_info['name']}.")
    seed = int(checkpoint["config"]["seed"]) + HELD_OUT_SEED_OFFSET
    _, played = play_checkpoint(checkpoint, episodes, seed)
    mask = played.get("mask")
    factors = reward_factors(played.get(("next", "observation")), played.get("action"))
    row = {"return": episode_returns(played).mean().item()}
    for name in FACTORS:
        row[name] = factors[name][mask].mean().item()
    action = played.get("action")[..., 0][mask]
    row["|u| > 0.9"] = (action.abs() > 0.9).double().mean().item()
    row["upright > 0.95"] = (factors["upright"][mask] > 0.95).double().mean().item()
    return row


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", help="run directories with checkpoints/last.pt")
    parser.add_argument("--episodes", type=int, default=3)
    args = parser.parse_args(argv)
    columns = ("return", *FACTORS, "|u| > 0.9", "upright > 0.95")
    print("| run | " + " | ".join(columns) + " |")
    print("|---" * (len(columns) + 1) + "|")
    for run_dir in args.runs:
        row = analyse(run_dir, args.episodes)
        cells = [f"{row['return']:.1f}", *(f"{row[c]:.3f}" for c in columns[1:])]
        print(f"| {run_dir} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
