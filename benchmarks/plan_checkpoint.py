"""DMWM-GD on a trained run: Grad-MPC in its world model against its actor, held-out episodes.

Algorithm 2 acts by planning in the world model that Algorithm 1 trains. This script loads runs'
last checkpoints and plays the same held-out episodes (env seed ``seed + 10_000``, as
``torchrl_dmwm.evaluation.report``; torch seeded with ``--seed`` before each policy) with the
actor, and with :class:`~torchrl_dmwm.GradMPCPlanner` over the run's world model
(``--horizon``, ``--candidates``, ``--iterations``, ``--init-std``; Table 3: 12 / 1000 / 40)
once per ``--optimizers`` entry
(``adam``: the default, ``sgd``: the paper's plain step ``a ← a + η ∇R``), its return
bootstrapped with the learned value unless ``--no-value``, each candidate's best iterate kept
unless ``--no-keep-best``. Prints the return of every episode and the wall time per agent step.

    OMP_NUM_THREADS=1 python benchmarks/plan_checkpoint.py RUN_DIR --candidates 100 --iterations 10
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import torch  # noqa: E402

from torchrl_dmwm import GradMPCPlanner  # noqa: E402
from torchrl_dmwm.envs import DMWMImaginationEnv  # noqa: E402
from torchrl_dmwm.evaluation.episodes import episode_returns  # noqa: E402
from torchrl_dmwm.evaluation.runs import (  # noqa: E402
    CHECKPOINT_FILE,
    HELD_OUT_SEED_OFFSET,
    play_checkpoint,
)


def planner_builder(args: argparse.Namespace, gamma: float, optimizer: str):
    """``acting(agent, env)`` for :func:`play_checkpoint`: Grad-MPC in the agent's world model."""

    def build(agent, env) -> GradMPCPlanner:
        return GradMPCPlanner(
            DMWMImaginationEnv.from_world_model(agent.world_model, env),
            planning_horizon=args.horizon,
            num_candidates=args.candidates,
            optim_steps=args.iterations,
            init_std=args.init_std,
            gamma=gamma,
            value=None if args.no_value else agent.value,
            optimizer=optimizer,
            keep_best=not args.no_keep_best,
        )

    return build


def play(
    checkpoint: dict, episodes: int, seed: int, torch_seed: int, acting=None
) -> tuple[list[float], float]:
    """Returns of ``episodes`` episodes and the wall milliseconds per agent step.

    The time includes building the agent and the env (about 0.3 s on the first call, 0.1 s
    after: over 250 agent steps 1.2 and 0.4 ms of each step's time).
    """
    torch.manual_seed(torch_seed)  # the planner's candidate draws
    start = time.perf_counter()
    _, played = play_checkpoint(checkpoint, episodes, seed, acting=acting)
    elapsed = time.perf_counter() - start
    steps = int(played.get("mask").sum())
    return episode_returns(played).tolist(), 1000 * elapsed / steps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", help="run directories of the training script")
    parser.add_argument("--episodes", type=int, default=2)
    parser.add_argument("--horizon", type=int, default=12)
    parser.add_argument("--candidates", type=int, default=100)
    parser.add_argument("--iterations", type=int, default=10)
    parser.add_argument("--init-std", type=float, default=0.3, help="candidates' std")
    parser.add_argument("--seed", type=int, default=0, help="torch seed before each policy")
    parser.add_argument("--optimizers", nargs="+", default=["adam"], choices=["adam", "sgd"])
    parser.add_argument("--no-value", action="store_true", help="plan without the value")
    parser.add_argument("--no-keep-best", action="store_true", help="take the last iterates")
    args = parser.parse_args()
    print(
        f"torch {torch.__version__}, {torch.get_num_threads()} threads; Grad-MPC H "
        f"{args.horizon}, J {args.candidates}, I {args.iterations}, value bootstrap "
        f"{not args.no_value}, keep best {not args.no_keep_best}; {args.episodes} held-out "
        "episodes"
    )
    print(f"{'run':50s} {'acting':8s} {'mean':>8s} {'ms/step':>8s}  returns")
    for run in args.runs:
        checkpoint = torch.load(f"{run}/{CHECKPOINT_FILE}", map_location="cpu", weights_only=False)
        config = checkpoint["config"]
        seed = int(config["seed"]) + HELD_OUT_SEED_OFFSET
        gamma = float(config["actor_critic"]["gamma"])
        rows = {"actor": play(checkpoint, args.episodes, seed, args.seed)}
        for optimizer in args.optimizers:
            acting = planner_builder(args, gamma, optimizer)
            rows[f"mpc_{optimizer}"] = play(checkpoint, args.episodes, seed, args.seed, acting)
        for name, (returns, ms) in rows.items():
            mean = sum(returns) / len(returns)
            listed = " ".join(f"{r:.1f}" for r in returns)
            print(f"{run:50s} {name:8s} {mean:8.1f} {ms:8.1f}  {listed}")


if __name__ == "__main__":
    main()
