"""Actor lock-in diagnosis: does a run's imagination rank policies the way the real env does?

For a training run's checkpoint, it scores a few fixed policies twice: in the real env (return
of one episode each) and in the run's imagination, close to how ``DreamerActorLoss`` sees them:
``H`` prior-mean steps (the loss samples the prior) from the posterior states of real
random-action episodes, the discounted sum of predicted rewards and the bootstrap
``γ^H v(s_H)`` of the learned value (the loss takes TD(λ) returns). Policies: the actor
(deterministic), uniform random, and constant actions from -1 to 1 (every action dimension set
to the same value).

What it showed on the cpu preset's seed-0 runs (state cartpole-swingup, 50k env steps): both
actors sit at a bound (dreamer at +1, dmwm_ac at -1) although their own imagination rates other
actions higher (dreamer: constant 0 scores 62.7 against the actor's 58.7; dmwm_ac: constant +1
79.0 against 43.8): at the bound the tanh-squashed actor has no gradient left. Earlier in a run
the value locks the actor in: after 10 episodes of ``algo=dreamer world_model.free_nats=0.3
exploration_noise=1.0``, ``v(s_H)`` is 37.8 after constant +1 (the actor's side) and -13.5 after
-1, although rewards are never negative and the real returns of ±1 are equal (75.0 and 74.5);
constant ±0.5 earns 152 in the real env.

From the start states the actor itself meets (``--starts actor --start-steps 5``: the first 5
posterior states of one real episode of the deterministic actor) the final cartpole-balance
dreamer run of the cpu preset (seed 0) rates constant 0 above its own actor (imagined rewards
53.6 against 44.6 over H 15, with the value flat at 217-219; real returns 773.8 against
239.3): the model knows the better action near the upright start, the actor has not learned it.
From random-episode starts (mostly a fallen, spinning pole) the actor scores highest.

    python benchmarks/imagined_vs_real.py RUN_DIR [--horizon 15] [--episodes 4]
    python benchmarks/imagined_vs_real.py RUN_DIR --starts actor --start-steps 5
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import torch  # noqa: E402
from tensordict import TensorDict  # noqa: E402
from torch import nn  # noqa: E402
from torchrl.envs.utils import ExplorationType, set_exploration_type  # noqa: E402

from torchrl_dmwm import DMWMAgent, make_policy  # noqa: E402
from torchrl_dmwm.evaluation.metrics import filter_posterior, imagine  # noqa: E402
from torchrl_dmwm.evaluation.runs import checkpoint_env  # noqa: E402

CONSTANTS = (-1.0, -0.5, 0.0, 0.5, 1.0)


class FixedPolicy(nn.Module):
    """Uniform random or constant actions, as a TensorDict actor for :func:`imagine`."""

    def __init__(self, name: str | float, action_dim: int):
        super().__init__()
        self.name, self.action_dim = name, action_dim

    def forward(self, tensordict: TensorDict) -> TensorDict:
        shape = (*tensordict.batch_size, self.action_dim)
        if self.name == "random":
            return tensordict.set("action", torch.rand(shape) * 2 - 1)
        return tensordict.set("action", torch.full(shape, float(self.name)))


@torch.no_grad()
def imagined_score(agent, policy, state, belief, horizon: int, gamma: float) -> tuple[float, ...]:
    """Mean discounted imagined reward, bootstrap value and their sum over the starts."""
    world_model = agent.world_model
    features, _ = imagine(world_model, policy, state, belief, horizon, sample=False)
    beliefs, states = features[:, 1:].split([world_model.belief_dim, world_model.state_dim], -1)
    discounts = gamma ** torch.arange(horizon, dtype=features.dtype)
    rewards = (world_model.reward_net(states, beliefs).squeeze(-1) * discounts).sum(-1)
    last = TensorDict({"state": states[:, -1], "belief": beliefs[:, -1]}, [len(states)])
    value = agent.value(last).get("state_value").squeeze(-1)
    total = rewards + gamma**horizon * value
    return rewards.mean().item(), value.mean().item(), total.mean().item()


@torch.no_grad()
def real_return(env, agent, policy_name, steps: int) -> float:
    """Return of one real episode (the actor through the world model's posterior filter)."""
    if policy_name == "actor":
        policy = make_policy(agent.world_model, agent.actor, env.action_spec, exploration_noise=0)
        env = env.append_transform(policy.make_tensordict_primer())
        episode = env.rollout(steps, policy)
    elif policy_name == "random":
        episode = env.rollout(steps)
    else:
        constant = torch.full(env.action_spec.shape, float(policy_name))
        episode = env.rollout(steps, lambda td: td.set("action", constant))
    return episode["next", "reward"].sum().item()


@torch.no_grad()
def actor_episode(env, agent, steps: int) -> TensorDict:
    """One real episode of the deterministic actor (its observations and actions only)."""
    policy = make_policy(agent.world_model, agent.actor, env.action_spec, exploration_noise=0)
    env = env.append_transform(policy.make_tensordict_primer())
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        return env.rollout(steps, policy).exclude("state", "belief", ("next", "belief"))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir", type=Path)
    parser.add_argument("--horizon", type=int, default=15, help="imagined steps H")
    parser.add_argument("--gamma", type=float, default=0.99)
    parser.add_argument("--episodes", type=int, default=4, help="random episodes for the starts")
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument(
        "--starts",
        choices=("random", "actor"),
        default="random",
        help="starts from random-action episodes or from one episode of the actor",
    )
    parser.add_argument(
        "--start-steps", type=int, default=None, help="use only each episode's first N steps"
    )
    args = parser.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(args.seed)
    checkpoint = torch.load(
        args.run_dir / "checkpoints" / "last.pt", map_location="cpu", weights_only=False
    )
    agent = DMWMAgent.from_checkpoint(checkpoint["agent"]).eval()
    steps = 10_000  # the env's own limit ends the episode
    env = checkpoint_env(checkpoint, args.seed)
    if args.starts == "actor":
        episodes = actor_episode(env, agent, steps)[None]
    else:
        episodes = torch.stack([env.rollout(steps) for _ in range(args.episodes)])
    posterior = filter_posterior(agent.world_model, episodes)[..., : args.start_steps]
    state = posterior["next", "state"].flatten(0, -2)
    belief = posterior["next", "belief"].flatten(0, -2)
    action_dim = env.action_spec.shape[-1]
    print(f"{args.run_dir}: {checkpoint['counters']['episodes']} episodes, {len(state)} starts")
    print("| policy | real return | imagined rewards | v(s_H) | imagined total |")
    print("|---|---|---|---|---|")
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        for name in ("actor", "random", *CONSTANTS):
            policy = agent.actor if name == "actor" else FixedPolicy(name, action_dim)
            rewards, value, total = imagined_score(
                agent, policy, state, belief, args.horizon, args.gamma
            )
            real = real_return(checkpoint_env(checkpoint, args.seed), agent, name, steps)
            print(f"| {name} | {real:.1f} | {rewards:.2f} | {value:.2f} | {total:.2f} |")


if __name__ == "__main__":
    main()
