"""How far the actor's sampled imagination spreads from one real trajectory, and the prior mean's.

Dreamer's actor imagines with a *sample* of the prior state at every step
(``DMWMImaginationEnv(sample=True)``, ``actor_critic.imagination_sample=true``). On a
deterministic task the real trajectory is one line; this script shows how wide the model's
sampled imagination of it is. For a run's last checkpoint it plays one real episode with a
constant action (default 0: on cartpole-balance, holding still from the upright start) or, with
``--policy``, with the run's deterministic policy (as its evaluation acts), filters the first
``--context`` steps through the posterior, then rolls the prior ``--horizon`` steps with the
episode's real actions: once with the prior mean and ``--samples`` times with prior samples.
Per step it prints the real reward, the mean rollout's predicted reward, the sampled rollouts'
mean ± std, and the observation errors (squared, averaged over the elements) of the mean rollout
and of the samples, with the samples' spread (std over the samples, averaged over the elements).

    python benchmarks/imagination_spread.py runs/learning/cartpole-balance_dreamer_s0
    python benchmarks/imagination_spread.py RUN_DIR --policy --context 3 --horizon 22
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import torch  # noqa: E402

from torchrl_dmwm import DMWMAgent  # noqa: E402
from torchrl_dmwm.evaluation.metrics import filter_posterior, observation_target  # noqa: E402
from torchrl_dmwm.evaluation.runs import (  # noqa: E402
    CHECKPOINT_FILE,
    HELD_OUT_SEED_OFFSET,
    checkpoint_env,
    checkpoint_planner,
    play_checkpoint,
)


@torch.no_grad()
def spread(agent: DMWMAgent, episode, context: int, horizon: int, samples: int) -> dict:
    """Per-step rewards and observation errors of mean and sampled open-loop rollouts.

    Args:
        agent: the run's agent (eval mode).
        episode: one real ``[T]`` episode with ``"action"``, ``("next", obs)``, ``("next",
            "reward")``; ``T >= context + horizon``.
        context: real steps filtered by the posterior before the rollouts.
        horizon: prior steps rolled with the episode's actions ``action[context + k]``.
        samples: sampled rollouts.

    Returns:
        ``[horizon]`` tensors: ``real_reward``, ``mean_reward``, ``sample_reward`` and
        ``sample_reward_std``, ``mean_obs_mse``, ``sample_obs_mse``, ``sample_obs_std``.
    """
    world_model = agent.world_model
    if episode.shape[-1] < context + horizon:
        raise ValueError(
            f"the episode has {episode.shape[-1]} steps; context + horizon needs "
            f"{context + horizon}."
        )
    post = filter_posterior(world_model, episode[None, :context])
    start_state = post.get(("next", "state"))[:, -1]
    start_belief = post.get(("next", "belief"))[:, -1]
    actions = episode.get("action")[context : context + horizon]
    target = observation_target(
        world_model, episode.get(("next", world_model.obs_key))[context : context + horizon]
    )
    rows = {"mean": 1, "sample": samples}
    out = {"real_reward": episode.get(("next", "reward"))[context : context + horizon, 0]}
    for mode, n in rows.items():
        state, belief = start_state.expand(n, -1), start_belief.expand(n, -1)
        rewards, observations = [], []
        for k in range(horizon):
            mean, _, sample, belief = world_model.prior(state, belief, actions[k].expand(n, -1))
            state = mean if mode == "mean" else sample
            rewards.append(world_model.reward_net(torch.cat([state, belief], -1))[:, 0])
            observations.append(world_model.decoder(state, belief).flatten(1))
        rewards, observations = torch.stack(rewards, 1), torch.stack(observations, 1)
        error = (observations - target.flatten(1)).pow(2).mean(-1)
        out[f"{mode}_reward"] = rewards.mean(0)
        out[f"{mode}_obs_mse"] = error.mean(0)
        if mode == "sample":
            out["sample_reward_std"] = rewards.std(0)
            out["sample_obs_std"] = observations.std(0).mean(-1)
    return out


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir", help="a run directory with checkpoints/last.pt")
    acting = parser.add_mutually_exclusive_group()
    acting.add_argument("--action", type=float, default=0.0, help="the constant real action")
    acting.add_argument(
        "--policy", action="store_true", help="act with the run's deterministic policy"
    )
    parser.add_argument("--context", type=int, default=5)
    parser.add_argument("--horizon", type=int, default=15)
    parser.add_argument("--samples", type=int, default=256)
    parser.add_argument("--seed", type=int, default=0, help="added to the held-out env seed")
    args = parser.parse_args(argv)
    if args.context < 1 or args.horizon < 1 or args.samples < 2:
        parser.error("--context and --horizon must be >= 1, --samples >= 2 (for their spread)")
    torch.set_num_threads(1)
    torch.manual_seed(args.seed)
    checkpoint = torch.load(
        f"{args.run_dir}/{CHECKPOINT_FILE}", map_location="cpu", weights_only=False
    )
    seed = int(checkpoint["config"]["seed"]) + HELD_OUT_SEED_OFFSET + args.seed
    if args.policy:
        agent, played = play_checkpoint(checkpoint, 1, seed, acting=checkpoint_planner(checkpoint))
        episode = played[0][played["mask"][0]]
        acted = "the run's deterministic policy"
    else:
        agent = DMWMAgent.from_checkpoint(checkpoint["agent"]).eval()
        env = checkpoint_env(checkpoint, seed)
        constant = torch.full(env.action_spec.shape, args.action)
        episode = env.rollout(args.context + args.horizon, lambda td: td.set("action", constant))
        acted = f"constant action {args.action}"
    rows = spread(agent, episode, args.context, args.horizon, args.samples)
    print(f"{args.run_dir}: {acted}, {args.samples} samples")
    print(
        "| step | real reward | mean rollout | samples (mean ± std) | obs MSE mean rollout "
        "| obs MSE samples | samples' spread |"
    )
    print("|---|---|---|---|---|---|---|")
    for k in range(args.horizon):
        print(
            f"| {k + 1} | {rows['real_reward'][k]:.2f} | {rows['mean_reward'][k]:.2f} | "
            f"{rows['sample_reward'][k]:.2f} ± {rows['sample_reward_std'][k]:.2f} | "
            f"{rows['mean_obs_mse'][k]:.4f} | {rows['sample_obs_mse'][k]:.4f} | "
            f"{rows['sample_obs_std'][k]:.3f} |"
        )
    sums = {key: rows[key].sum().item() for key in ("real_reward", "mean_reward", "sample_reward")}
    print(
        f"reward over {args.horizon} steps: real {sums['real_reward']:.1f}, mean rollout "
        f"{sums['mean_reward']:.1f}, samples {sums['sample_reward']:.1f}"
    )


if __name__ == "__main__":
    main()
