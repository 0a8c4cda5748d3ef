"""Train with the example script as it is, and evaluate EMAs of the actor's weights beside it.

Late in training the deterministic policy's evaluation return swings from one evaluation to the
next (balance and swingup, both algorithms; docs/results/README.md), and the actor trained alone
on a frozen model swings the same way. Would an exponential moving average of the actor's
weights (Polyak averaging, ``torch.optim.swa_utils.AveragedModel``) act more steadily? This runs
``examples/dreamer_dmwm.py``'s ``train()`` unchanged (the raw actor trains and collects) and,
after every actor step, updates one EMA per ``--decays`` value. At each evaluation every EMA
actor is swapped into the agent and plays the run's own evaluation (same env, episodes and
deterministic policy); torch's and numpy's RNG states are restored afterwards, so the run trains
as it would without the readout (its losses match a plain run's to the bit; the raw actor's
evaluation episodes start from other states, the eval env having played more). The returns go
to ``<run dir>/ema_evals.jsonl`` (one row per evaluation: the raw actor's and every EMA's), and
at every checkpoint each EMA actor is written as a copy of ``last.pt`` to
``<run dir>_ema<decay>/checkpoints/last.pt``, which the evaluation tools play like a run of
their own (``cartpole_reward_terms.py``).

    python benchmarks/actor_ema_readout.py --decays 0.99 0.995 0.999 -- env=cartpole-balance \
        algo=dmwm_ac seed=0 preset=cpu_long linn.kappa=5 hydra.run.dir=runs/ema/balance_dmwm_ac_s0
    python benchmarks/cartpole_reward_terms.py runs/ema/balance_dmwm_ac_s0 \
        runs/ema/balance_dmwm_ac_s0_ema0.995 --episodes 10

Only fresh runs: the EMAs live in this process, so ``resume=`` is refused.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import json
import os
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "examples"))

import dreamer_dmwm  # noqa: E402
import hydra  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn  # noqa: E402

from torchrl_dmwm.evaluation.runs import CHECKPOINT_FILE  # noqa: E402

CONFIG_DIR = str(Path(dreamer_dmwm.__file__).resolve().parent / "config")


class ActorEMAReadout:
    """EMAs of a run's actor, updated after each actor step and evaluated with the raw actor."""

    def __init__(self, decays: list[float], run_dir: Path):
        if bad := [d for d in decays if not 0 < d < 1]:
            raise ValueError(f"--decays {bad}: every decay must be in (0, 1).")
        self.decays, self.run_dir = decays, run_dir
        self.emas: dict[float, AveragedModel] = {}
        self.actor_critic_step = dreamer_dmwm.actor_critic_step
        self.evaluate = dreamer_dmwm.evaluate
        self.save_checkpoint = dreamer_dmwm.save_checkpoint

    def install(self) -> None:
        """Route the script's actor step, evaluation and checkpoint through this readout."""
        dreamer_dmwm.actor_critic_step = self.step_and_average
        dreamer_dmwm.evaluate = self.evaluate_all
        dreamer_dmwm.save_checkpoint = self.checkpoint_all

    def step_and_average(self, cfg, agent, *args, **kwargs):
        """The script's actor + value step, then every EMA's update from the new actor."""
        out = self.actor_critic_step(cfg, agent, *args, **kwargs)
        if not self.emas:  # the first update copies the actor (AveragedModel's start)
            self.emas = {
                d: AveragedModel(agent.actor, multi_avg_fn=get_ema_multi_avg_fn(d))
                for d in self.decays
            }
        for ema in self.emas.values():
            ema.update_parameters(agent.actor)
        return out

    def evaluate_all(self, cfg, agent, policy, eval_env, frames_per_episode):
        """The run's evaluation of its actor, then the same evaluation of every EMA actor."""
        result, episodes = self.evaluate(cfg, agent, policy, eval_env, frames_per_episode)
        # the n-th row is the n-th entry of the run's eval_history (summary.json)
        row = {"raw": result["return_mean"]}
        if self.emas:
            rng = torch.get_rng_state(), np.random.get_state()
            raw = copy.deepcopy(agent.actor.state_dict())
            for decay, ema in self.emas.items():
                agent.actor.load_state_dict(ema.module.state_dict())
                ema_result, _ = self.evaluate(cfg, agent, policy, eval_env, frames_per_episode)
                row[str(decay)] = ema_result["return_mean"]
            agent.actor.load_state_dict(raw)
            torch.set_rng_state(rng[0])
            np.random.set_state(rng[1])
            row["updates_averaged"] = int(next(iter(self.emas.values())).n_averaged)
        with (self.run_dir / "ema_evals.jsonl").open("a") as f:
            f.write(json.dumps(row) + "\n")
        print("ema readout:", json.dumps(row), flush=True)
        return result, episodes

    def checkpoint_all(self, run_dir, **kwargs) -> None:
        """The run's checkpoint, then a copy of it per EMA with that EMA as the actor."""
        self.save_checkpoint(run_dir, **kwargs)
        if not self.emas:
            return
        last = torch.load(Path(run_dir) / CHECKPOINT_FILE, map_location="cpu", weights_only=False)
        for decay, ema in self.emas.items():
            copied = copy.deepcopy(last)
            weights = copied["agent"]["state_dict"]
            for name, value in ema.module.state_dict().items():
                weights[f"actor.{name}"] = value.detach().cpu().clone()
            dreamer_dmwm.save_atomic(copied, Path(f"{run_dir}_ema{decay}") / CHECKPOINT_FILE)


def main() -> None:
    argv = sys.argv[1:]
    overrides = argv[argv.index("--") + 1 :] if "--" in argv else []
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--decays", type=float, nargs="+", default=[0.99, 0.995, 0.999])
    args = parser.parse_args(argv[: argv.index("--")] if "--" in argv else argv)
    if any(o.startswith("resume=") for o in overrides):
        raise ValueError("resume=: the EMAs live in this process only; start a fresh run.")

    @hydra.main(config_path=CONFIG_DIR, config_name="config", version_base=None)
    def run(cfg) -> None:
        with contextlib.ExitStack() as held:  # the run dir held while training, as the script
            cfg, run_dir, state = dreamer_dmwm.resolve_run(cfg, held)
            ActorEMAReadout(args.decays, Path(run_dir)).install()
            print(json.dumps(dreamer_dmwm.train(cfg, run_dir, state)))

    sys.argv = [sys.argv[0], *overrides]
    run()


if __name__ == "__main__":
    main()
