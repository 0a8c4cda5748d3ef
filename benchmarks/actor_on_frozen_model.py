"""Train a run's actor and value alone on its frozen world model and replay; evaluate as it goes.

Is a run's return held down by its actor-critic (too few updates, its settings) or by its model
and data? This loads a training script checkpoint, keeps the world model, LINN and replay data
as they are, and runs only the actor + value step of the script (``actor_critic_step``: TorchRL's
Dreamer actor and value losses through ``LogicConsistency``, the entropy and replay-value terms
of the run's config) from posterior samples of replay slices, for ``--updates`` steps. Every
``--eval-every`` steps the deterministic policy plays held-out episodes (seed + 10 000, as the
report's). A return that climbs far above the checkpoint's says the actor-critic, not the
model, is the bottleneck; ``--set`` tries actor-critic settings on the same model in minutes
instead of a training run's hours. The run directory is only read (the replay is loaded into a
scratch copy).

    python benchmarks/actor_on_frozen_model.py runs/swap/cartpole-balance_dmwm_ac_s1 --updates 1000
    python benchmarks/actor_on_frozen_model.py RUN --set actor_critic.actor_lr=3e-4 --out lr.json
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch starts its OpenMP threads
sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "examples"))

import torch  # noqa: E402
from dmwm_config import TrainConfig  # noqa: E402
from dreamer_dmwm import (  # noqa: E402
    actor_critic_step,
    build_actor_critic,
    build_actor_critic_optimizers,
    build_replay_buffer,
    slow_value_of,
)
from omegaconf import OmegaConf  # noqa: E402

from torchrl_dmwm import DMWMAgent  # noqa: E402
from torchrl_dmwm.evaluation.episodes import episode_returns  # noqa: E402
from torchrl_dmwm.evaluation.metrics import filter_posterior  # noqa: E402
from torchrl_dmwm.evaluation.runs import (  # noqa: E402
    CHECKPOINT_FILE,
    HELD_OUT_SEED_OFFSET,
    checkpoint_env,
    play_checkpoint,
)

#: what ``--set`` may change: the world model and System 2 are frozen, so only these matter
SETTABLE = ("actor_critic.", "imagination_horizon", "batch_size", "batch_length", "grad_clip")


def run_config(checkpoint: dict, overrides: list[str]):
    """The run's config on today's schema, with ``--set`` overrides of the actor-critic."""
    bad = [o for o in overrides if "=" not in o or not o.split("=")[0].startswith(SETTABLE)]
    if bad:
        raise ValueError(
            f"--set {' '.join(bad)}: only KEY=VALUE of {', '.join(SETTABLE)} (the world model "
            f"and LINN are frozen here)."
        )
    cfg = OmegaConf.merge(OmegaConf.structured(TrainConfig), checkpoint["config"])
    return OmegaConf.merge(cfg, OmegaConf.from_dotlist(overrides))


def held_out_return(checkpoint: dict, agent: DMWMAgent, episodes: int) -> float:
    """Mean return of the deterministic policy of ``agent`` on the held-out episodes."""
    seed = int(checkpoint["config"]["seed"]) + HELD_OUT_SEED_OFFSET
    _, played = play_checkpoint({**checkpoint, "agent": agent.checkpoint()}, episodes, seed)
    return episode_returns(played).mean().item()


def actor_critic_optimizers(checkpoint: dict, cfg, agent: DMWMAgent, fresh: bool) -> dict:
    """The script's actor and value Adams, at the learning rates of ``cfg``.

    They hold the checkpoint's states unless ``fresh``; ``--set`` may have changed the rates.
    """
    optimizers = build_actor_critic_optimizers(cfg, agent)
    if not fresh:
        for name, optimizer in optimizers.items():
            lr = optimizer.param_groups[0]["lr"]
            optimizer.load_state_dict(checkpoint["optimizers"][name])
            for group in optimizer.param_groups:
                group["lr"] = lr
    return optimizers


def train_on_frozen_model(
    run_dir: Path,
    updates: int,
    eval_every: int,
    episodes: int,
    overrides: list[str] = (),
    fresh_optimizers: bool = False,
) -> tuple[DMWMAgent, list[dict]]:
    """``updates`` actor + value steps on the run's frozen model and replay.

    Returns:
        The agent after them and the curve: ``{"updates", "return", train/* metrics}`` at 0
        (the checkpoint's policy), every ``eval_every`` steps and at the end.
    """
    checkpoint = torch.load(run_dir / CHECKPOINT_FILE, map_location="cpu", weights_only=False)
    cfg = run_config(checkpoint, list(overrides))
    agent = DMWMAgent.from_checkpoint(checkpoint["agent"])
    env = checkpoint_env(checkpoint, int(cfg.seed))
    losses = build_actor_critic(cfg, agent, env)
    slow = slow_value_of(losses)  # the run's slow value, not a copy of the current value
    if slow is not None and checkpoint.get("slow_value") is not None:
        slow.load_state_dict(checkpoint["slow_value"])
    optimizers = actor_critic_optimizers(checkpoint, cfg, agent, fresh_optimizers)
    for module in (agent.world_model, agent.linn):
        module.requires_grad_(False)

    curve = [{"updates": 0, "return": held_out_return(checkpoint, agent, episodes)}]
    print(f"updates {0:>6}  held-out return {curve[0]['return']:7.1f}", flush=True)
    try:
        with tempfile.TemporaryDirectory() as scratch:
            replay = build_replay_buffer(cfg, Path(scratch))
            replay.loads(run_dir / "replay")  # into the scratch storage: the run's files stay
            start = time.time()
            for update in range(1, updates + 1):
                batch = replay.sample().reshape(cfg.batch_size, cfg.batch_length)
                with torch.no_grad():  # the script's starts: DMWMLoss's posterior samples
                    posterior = filter_posterior(agent.world_model, batch, sample=True)
                for key in ("state", "belief"):
                    batch.set(("next", key), posterior.get(("next", key)))
                metrics, _ = actor_critic_step(
                    cfg, agent, losses, optimizers, batch, torch.device("cpu")
                )
                if update % eval_every == 0 or update == updates:
                    result = held_out_return(checkpoint, agent, episodes)
                    curve.append({"updates": update, "return": result, **metrics})
                    print(
                        f"updates {update:>6}  held-out return {result:7.1f}  "
                        f"entropy {metrics.get('train/actor_entropy', float('nan')):6.2f}  "
                        f"({(time.time() - start) / update:.2f} s / update)",
                        flush=True,
                    )
    finally:
        env.close()
    return agent, curve


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", help="a run directory of examples/dreamer_dmwm.py")
    parser.add_argument("--updates", type=int, default=1000)
    parser.add_argument("--eval-every", type=int, default=250)
    parser.add_argument("--episodes", type=int, default=5, help="held-out episodes per eval")
    parser.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE")
    parser.add_argument(
        "--fresh-optimizers",
        action="store_true",
        help="new Adam states (default: the checkpoint's, at the config's learning rates)",
    )
    parser.add_argument("--seed", type=int, default=0, help="torch seed of the updates")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", help="also write the curve as JSON here")
    args = parser.parse_args(argv)
    if args.updates < 1 or args.eval_every < 1 or args.episodes < 1:
        parser.error("--updates, --eval-every and --episodes must be >= 1")
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    print(f"{args.run}: {' '.join(args.set) or 'the run settings'}")
    _, curve = train_on_frozen_model(
        Path(args.run),
        args.updates,
        args.eval_every,
        args.episodes,
        args.set,
        args.fresh_optimizers,
    )
    if args.out:
        record = {"run": args.run, "set": args.set, "curve": curve}
        Path(args.out).write_text(json.dumps(record))


if __name__ == "__main__":
    main()
