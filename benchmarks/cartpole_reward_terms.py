"""Which of dm_control's cartpole reward factors holds a trained agent's return down.

DMC's cartpole reward (``swingup`` and ``balance``, both dense) is the product of four factors,
each in ``[0, 1]``: ``upright = (cos θ + 1) / 2``, ``centered = (1 + tol(x, margin 2)) / 2``,
``small_control = (4 + tol(u, margin 1, quadratic)) / 5`` and ``small_velocity = (1 + tol(θ',
margin 5)) / 2``. This script loads runs' last checkpoints, plays deterministic episodes (as
the script's evaluation does) and prints, per run, the return and the mean of every factor
over the agent steps, read from the observation after each step (``[x, cos θ, sin θ, x', θ']``)
and the action taken. A factor far below 1 is what a better policy would have to fix: a mean
``small_control`` of 0.8 caps the return at 800, whatever the pole does. ``falls / ep.`` counts
the steps per episode where the pole passes below horizontal (``cos θ`` from ``≥ 0`` to ``< 0``):
a balance policy that lets the pole drift, fall and swings it back up loses about 75 per fall.

``--collected N`` reads the run's own training episodes from the ``N``-th on instead (its replay:
the exploration policy's episodes, noise and all), which is what the world model learnt from.
``--exploration-noise S`` plays the held-out episodes with the final checkpoint's exploration
policy instead (posterior and actor samples, Gaussian noise of std ``S``; torch seeded with the
held-out seed): what that policy would collect at that noise; with ``--posterior-mean`` it acts
from the posterior mean instead of a sample (the training script's ``sample_posterior=false``).
``--checkpoint best`` plays the run's ``checkpoints/best.pt`` instead (the agent at its best
evaluation; the row names its env steps).

    python benchmarks/cartpole_reward_terms.py runs/learning/cartpole-balance_dreamer_s0
    python benchmarks/cartpole_reward_terms.py runs/swap/cartpole-balance_dmwm_ac_s2 --collected 25
    python benchmarks/cartpole_reward_terms.py RUN_DIR --episodes 10 --exploration-noise 0.3
    python benchmarks/cartpole_reward_terms.py RUN_DIR --exploration-noise 0.3 --posterior-mean
    python benchmarks/cartpole_reward_terms.py RUN_DIR --episodes 10 --checkpoint best
"""

from __future__ import annotations

import argparse
import os
import tempfile
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import torch  # noqa: E402
from dm_control.utils.rewards import tolerance  # noqa: E402
from torchrl.data import LazyMemmapStorage, SliceSampler, TensorDictReplayBuffer  # noqa: E402

from torchrl_dmwm.evaluation.episodes import episode_returns  # noqa: E402
from torchrl_dmwm.evaluation.runs import (  # noqa: E402
    BEST_CHECKPOINT_FILE,
    CHECKPOINT_FILE,
    HELD_OUT_SEED_OFFSET,
    checkpoint_planner,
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


CHECKPOINT_FILES = {"last": CHECKPOINT_FILE, "best": BEST_CHECKPOINT_FILE}


def _checkpoint(run_dir: str, which: str = "last") -> dict:
    """The run's ``last`` or ``best`` checkpoint; a ValueError unless it is a state cartpole run."""
    path = Path(run_dir) / CHECKPOINT_FILES[which]
    if not path.is_file():
        raise FileNotFoundError(f"{run_dir}: no {CHECKPOINT_FILES[which]} (--checkpoint {which}).")
    checkpoint = torch.load(path, map_location="cpu", weights_only=False)
    env_info = checkpoint["env"]
    if not env_info["name"].startswith("cartpole-") or env_info.get("from_pixels"):
        got = f"{'a pixel run of ' if env_info.get('from_pixels') else ''}{env_info['name']}"
        raise ValueError(f"{run_dir}: needs a state cartpole run, got {got}.")
    return checkpoint


def _factor_means(
    observation: torch.Tensor, action: torch.Tensor, mask: torch.Tensor, first: torch.Tensor
) -> dict:
    """Mean of every factor, ``|u| > 0.9``, ``upright > 0.95`` and falls per episode.

    Over the steps in ``mask``; ``first`` (same shape) marks every episode's first step, and the
    kept steps of one episode are consecutive in row-major order.
    """
    factors = reward_factors(observation, action)
    row = {name: factors[name][mask].mean().item() for name in FACTORS}
    row["|u| > 0.9"] = (action[..., 0][mask].abs() > 0.9).double().mean().item()
    row["upright > 0.95"] = (factors["upright"][mask] > 0.95).double().mean().item()
    cos, first = observation[..., 1][mask], first[mask]
    falls = (cos[:-1] >= 0) & (cos[1:] < 0) & ~first[1:]  # not across an episode boundary
    row["falls / ep."] = falls.sum().item() / first.sum().item()
    return row


def analyse(
    run_dir: str,
    episodes: int,
    exploration_noise: float | None = None,
    sample_posterior: bool | None = None,
    which: str = "last",
) -> dict:
    """Plays ``episodes`` held-out episodes of the run's ``which`` checkpoint; returns the means.

    Deterministic, or with ``exploration_noise`` the exploration policy at that noise, acting
    from a posterior sample or mean as ``sample_posterior`` says (``None``: as the run did).
    ``which`` is ``"last"`` (``last.pt``) or ``"best"`` (``best.pt``); the row's ``env_steps``
    says when that agent was saved.
    """
    checkpoint = _checkpoint(run_dir, which)
    seed = int(checkpoint["config"]["seed"]) + HELD_OUT_SEED_OFFSET
    torch.manual_seed(seed)  # the exploration policy's samples, a planner's candidates
    _, played = play_checkpoint(
        checkpoint,
        episodes,
        seed,
        acting=checkpoint_planner(checkpoint),  # a dmwm_gd run acts by its planner
        exploration_noise=exploration_noise,
        sample_posterior=sample_posterior,
    )
    row = {
        "return": episode_returns(played).mean().item(),
        "env_steps": checkpoint["counters"]["env_steps"],
    }
    mask = played["mask"]
    first = torch.zeros_like(mask)
    first[:, 0] = True
    row.update(
        _factor_means(played.get(("next", "observation")), played.get("action"), mask, first)
    )
    return row


def analyse_collected(run_dir: str, first_episode: int) -> dict:
    """The same means over the run's stored training episodes from ``first_episode`` on.

    The replay files are read into a scratch copy: the run's own stay untouched.
    """
    checkpoint = _checkpoint(run_dir)
    capacity = int(checkpoint["config"]["replay_size"])  # loads() needs the run's capacity
    with tempfile.TemporaryDirectory() as scratch:
        buffer = TensorDictReplayBuffer(
            storage=LazyMemmapStorage(capacity, scratch_dir=scratch),
            sampler=SliceSampler(slice_len=2, end_key=("next", "done")),
        )
        buffer.loads(Path(run_dir) / "replay")
        data = buffer.storage[: checkpoint["counters"]["replay_transitions"]].clone()
    # episodes in storage order: one starts after a done, or where the trajectory id changes
    # (a resumed run's collector of an earlier version numbered its episodes from 0 again)
    ids, done = data.get(("collector", "traj_ids")), data.get(("next", "done")).reshape(-1)
    starts = torch.ones(len(ids), dtype=torch.bool)
    starts[1:] = done[:-1] | (ids[1:] != ids[:-1])
    first_steps = torch.nonzero(starts).squeeze(-1)
    if first_episode >= len(first_steps):
        raise ValueError(f"{run_dir}: no stored episode from episode {first_episode} on.")
    kept_from = int(first_steps[first_episode])
    steps = data[kept_from:]  # the kept episodes, end to end
    row = {"return": steps["next", "reward"].sum().item() / (len(first_steps) - first_episode)}
    mask = torch.ones(len(steps), dtype=torch.bool)
    row.update(
        _factor_means(steps["next", "observation"], steps["action"], mask, starts[kept_from:])
    )
    return row


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", help="run directories with checkpoints/last.pt")
    parser.add_argument("--episodes", type=int, default=3)
    source = parser.add_mutually_exclusive_group()
    source.add_argument(
        "--collected",
        type=int,
        metavar="N",
        help="the run's stored training episodes from the N-th on, not held-out ones",
    )
    source.add_argument(
        "--exploration-noise",
        type=float,
        metavar="S",
        help="held-out episodes of the exploration policy with noise std S, not deterministic",
    )
    parser.add_argument(
        "--posterior-mean",
        action="store_true",
        help="with --exploration-noise: act from the posterior mean, not a sample",
    )
    parser.add_argument(
        "--checkpoint",
        choices=tuple(CHECKPOINT_FILES),
        default="last",
        help="play checkpoints/last.pt (default) or best.pt, the agent at the best evaluation",
    )
    args = parser.parse_args(argv)
    if args.posterior_mean and args.exploration_noise is None:
        parser.error("--posterior-mean needs --exploration-noise")
    if args.episodes < 1 or (args.collected or 0) < 0 or (args.exploration_noise or 0) < 0:
        parser.error("--episodes must be >= 1, --collected and --exploration-noise >= 0")
    if args.collected is not None and args.checkpoint != "last":
        parser.error("--collected reads the run's replay, not a checkpoint's agent")
    columns = ("return", *FACTORS, "|u| > 0.9", "upright > 0.95", "falls / ep.")
    print("| run | " + " | ".join(columns) + " |")
    print("|---" * (len(columns) + 1) + "|")
    for run_dir in args.runs:
        if args.collected is None:
            sample = False if args.posterior_mean else None
            row = analyse(run_dir, args.episodes, args.exploration_noise, sample, args.checkpoint)
        else:
            row = analyse_collected(run_dir, args.collected)
        cells = [f"{row['return']:.1f}", *(f"{row[c]:.3f}" for c in columns[1:])]
        name = run_dir if args.checkpoint == "last" else f"{run_dir} (best.pt, {row['env_steps']})"
        print(f"| {name} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
