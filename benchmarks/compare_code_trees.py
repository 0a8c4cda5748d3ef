"""Do two versions of the project train alike? Their updates and acting, side by side.

For a change that should not alter learning (a refactor, speed work), or to find which part of
the training loop two versions differ in. Each code tree (a directory holding the project, e.g.
``git archive <commit> | tar -x -C DIR``; ``.`` for the working tree) runs in its own process,
with ``PYTHONPATH`` on it, and loads the same run checkpoint (networks and optimiser states):

- **update**: the training script's update (S1 + S2 + feedback and their optimiser step, actor,
  value, each with its step) on the same replay slices of the run, torch seeded alike before
  each; the actor imagines as that tree's script does (through ``LogicConsistency`` where its
  script adds it, which puts LINN in eval mode in trees before commit 8710f07). Prints every
  logged term per tree and the largest relative difference, then the parameters' after the
  updates.
- **acting**: one episode of the acting policy (the exploration policy, then the deterministic
  one) from the same env seed and torch seed; prints the largest action difference per step.

``--deterministic-linn`` keeps LINN's AND / OR input order (no random swap draws). Works on trees
from commit bee3e58 (the ninth session's) on.

    python benchmarks/compare_code_trees.py runs/old/cartpole-balance_dmwm_ac_s2 runs/code_bee3e58 .
"""

from __future__ import annotations

import argparse
import inspect
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

#: LINN's per-rule and per-depth terms: compared, not printed (the summed ones are)
HIDDEN_PREFIXES = ("logic_r", "logic_depth_")


def _tree_script(tree: Path):
    """The tree's training script module and its config schema (``PYTHONPATH`` is the tree)."""
    sys.path.insert(0, str(tree / "examples"))
    import dmwm_config
    import dreamer_dmwm

    return dreamer_dmwm, dmwm_config.TrainConfig


def _load_run(tree: Path, checkpoint: Path, env_seed: int):
    """The checkpoint's config (on the tree's schema), an env and the agent with its weights."""
    import torch
    from omegaconf import OmegaConf

    from torchrl_dmwm import DMWMAgent

    script, schema = _tree_script(tree)
    state = torch.load(checkpoint, map_location="cpu", weights_only=False)
    cfg = OmegaConf.merge(OmegaConf.structured(schema), state["config"])
    env = script.build_env(cfg, env_seed)
    agent = script.build_agent(cfg, env)
    agent.load_state_dict(DMWMAgent.from_checkpoint(state["agent"]).state_dict())
    return script, cfg, state, env, agent


def make_batches(tree: Path, checkpoint: Path, run_dir: Path, count: int, out: Path) -> None:
    """``count`` batches of ``[B, L]`` slices, each inside one stored episode, saved to ``out``."""
    import torch
    from omegaconf import OmegaConf

    script, schema = _tree_script(tree)
    state = torch.load(checkpoint, map_location="cpu", weights_only=False)
    cfg = OmegaConf.merge(OmegaConf.structured(schema), state["config"])
    length = cfg.batch_length
    with tempfile.TemporaryDirectory() as scratch:
        replay = script.build_replay_buffer(cfg, Path(scratch))
        replay.loads(run_dir / "replay")
        data = replay.storage[: state["counters"]["replay_transitions"]].clone()
    # one collector stores whole episodes in order: a slice whose ends share an id is inside one
    ids = data["collector", "traj_ids"]
    starts = torch.nonzero(ids[: len(ids) - length + 1] == ids[length - 1 :]).squeeze(-1)
    generator = torch.Generator().manual_seed(0)
    batches = []
    for _ in range(count):
        picks = starts[torch.randint(len(starts), (cfg.batch_size,), generator=generator)]
        index = (picks[:, None] + torch.arange(length)).reshape(-1)
        batches.append(data[index].reshape(cfg.batch_size, length))
    torch.save(batches, out)


def _set_deterministic(linn) -> None:
    for module in linn.modules():
        if hasattr(module, "deterministic"):
            module.deterministic = True


def _inline_actor_critic(script, cfg, agent, env, optimizer_states: dict):
    """The actor + value step of trees before 3a7f916, which had it inside ``train()``."""
    import torch
    from torchrl.envs import TransformedEnv
    from torchrl.objectives import DreamerActorLoss, DreamerValueLoss, ValueEstimators

    from torchrl_dmwm.envs import DMWMImaginationEnv
    from torchrl_dmwm.objectives import imagined_actor_entropy, replay_value_loss

    dmwm = cfg.algo != "dreamer"
    ac = cfg.actor_critic
    sample = ac.imagination_sample
    if "LogicConsistency(" in inspect.getsource(script.train):
        from torchrl_dmwm.envs import LogicConsistency

        shaping = ac.get("logic_reward_shaping", 0.0) if dmwm else 0.0
        imagination = TransformedEnv(
            DMWMImaginationEnv.from_world_model(agent.world_model, env, sample=sample),
            LogicConsistency(agent.linn, reward_shaping=shaping),
        )
    else:
        imagination = DMWMImaginationEnv(agent.world_model, sample=sample)
    actor_loss = DreamerActorLoss(
        agent.actor, agent.value, imagination, imagination_horizon=cfg.imagination_horizon
    )
    actor_loss.make_value_estimator(ValueEstimators.TDLambda, gamma=ac.gamma, lmbda=ac.lmbda)
    value_loss = DreamerValueLoss(agent.value, gamma=ac.gamma)
    actor_optim = torch.optim.Adam(agent.actor.parameters(), lr=ac.actor_lr, eps=ac.eps)
    value_optim = torch.optim.Adam(agent.value.parameters(), lr=ac.value_lr, eps=ac.eps)
    actor_optim.load_state_dict(optimizer_states["actor"])
    value_optim.load_state_dict(optimizer_states["value"])
    named = len(inspect.signature(script.optimizer_step).parameters) == 5

    def step(loss, optimizer, module, name):
        extra = (name,) if named else ()
        return script.optimizer_step(loss, optimizer, module, cfg.grad_clip, *extra)

    def actor_critic(batch) -> dict:
        starts = batch.get("next").select("state", "belief").reshape(-1)
        actor_td, imagined = actor_loss(starts)
        loss_actor = actor_td["loss_actor"]
        if ac.entropy_weight > 0:
            entropy = imagined_actor_entropy(agent.actor, imagined)
            loss_actor = loss_actor - ac.entropy_weight * entropy.sum(-1).mean()
        record = {"grad_actor": step(loss_actor, actor_optim, agent.actor, "actor")}
        value_td, _ = value_loss(imagined)
        loss_value = value_td["loss_value"]
        if ac.replay_value_weight > 0:
            replay = replay_value_loss(agent.value, batch, gamma=ac.gamma, lmbda=ac.lmbda)
            record["loss_value_replay"] = replay.item()
            loss_value = loss_value + ac.replay_value_weight * cfg.imagination_horizon * replay
        record["grad_value"] = step(loss_value, value_optim, agent.value, "value")
        record["loss_actor"] = actor_td["loss_actor"].item()
        record["loss_value"] = value_td["loss_value"].item()
        return record

    return actor_critic


def _script_actor_critic(script, cfg, agent, env, optimizer_states: dict):
    """The tree's own ``actor_critic_step`` (trees from 3a7f916 on), its terms named as above."""
    import torch

    losses = script.build_actor_critic(cfg, agent, env)
    optimizers = script.build_actor_critic_optimizers(cfg, agent)
    for name, optimizer in optimizers.items():
        optimizer.load_state_dict(optimizer_states[name])

    def actor_critic(batch) -> dict:
        metrics, grad_norms = script.actor_critic_step(
            cfg, agent, losses, optimizers, batch, torch.device("cpu")
        )
        record = {f"grad_{name}": norm for name, norm in grad_norms.items()}
        record.update({name.removeprefix("train/"): v for name, v in metrics.items()})
        return record

    return actor_critic


def run_updates(tree: Path, checkpoint: Path, batches: Path, deterministic: bool) -> dict:
    """The tree's training-script update on each batch; the logged terms and parameter norms."""
    import torch

    from torchrl_dmwm import DMWMLoss, DMWMOptimizers

    script, cfg, state, env, agent = _load_run(tree, checkpoint, env_seed=0)
    if deterministic:
        _set_deterministic(agent.linn)
    dmwm = cfg.algo != "dreamer"
    if hasattr(script, "build_model_loss"):
        model_loss = script.build_model_loss(cfg, agent)
    else:  # trees before ef1755b built the loss inside train(), with these weights only
        model_loss = DMWMLoss(
            agent.world_model,
            agent.linn,
            free_nats=cfg.world_model.free_nats,
            dyn_weight=cfg.world_model.dyn_weight,
            rep_weight=cfg.world_model.rep_weight,
            feedback_posterior_weight=cfg.feedback.posterior if dmwm else 0.0,
            feedback_imagination_weight=cfg.feedback.imagination if dmwm else 0.0,
            feedback_posterior_depth=cfg.feedback.posterior_depth,
            imagination_horizon=cfg.imagination_horizon,
            imagination_starts=cfg.feedback.imagination_starts,
            actor=agent.actor if dmwm and cfg.feedback.imagination > 0 else None,
        )
    model_optim = DMWMOptimizers(
        model_loss,
        model_lr=cfg.world_model.lr,
        model_eps=cfg.world_model.eps,
        logic_optimizer=cfg.linn.optimizer,
        logic_lr=cfg.linn.lr,
        logic_weight_decay=cfg.linn.weight_decay,
        transition_lr=cfg.world_model.lr,
        transition_eps=cfg.world_model.eps,
        grad_clip=cfg.grad_clip,
    )
    model_optim.load_state_dict(state["optimizers"]["model"])
    build = _script_actor_critic if hasattr(script, "actor_critic_step") else _inline_actor_critic
    actor_critic = build(script, cfg, agent, env, state["optimizers"])

    records = []
    for i, batch in enumerate(torch.load(batches, weights_only=False)):
        torch.manual_seed(1_000 + i)
        losses = model_loss(batch)
        record = {f"grad_{k}": v for k, v in model_optim.step(losses).items()}
        record.update({k: v.item() for k, v in losses.items()})
        record.update(actor_critic(batch))
        records.append(record)
    params = {
        name: value.double().norm().item()
        for name, value in agent.state_dict().items()
        if value.is_floating_point()
    }
    return {"records": records, "params": params}


def run_acting(tree: Path, checkpoint: Path, env_seed: int) -> dict:
    """One episode of the exploration policy and one of the deterministic one: the actions."""
    import torch
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from torchrl_dmwm import make_policy

    _, cfg, _, env, agent = _load_run(tree, checkpoint, env_seed)
    policy = make_policy(
        agent.world_model, agent.actor, env.action_spec, exploration_noise=cfg.exploration_noise
    )
    env.append_transform(policy.make_tensordict_primer())
    result = {}
    kinds = {"exploration": ExplorationType.RANDOM, "deterministic": ExplorationType.DETERMINISTIC}
    for name, kind in kinds.items():
        torch.manual_seed(0)
        env.set_seed(env_seed)
        with set_exploration_type(kind), torch.no_grad():
            episode = env.rollout(10_000, policy, break_when_any_done=True)
        result[name] = {
            "actions": episode["action"].reshape(episode.shape[0], -1).tolist(),
            "return": episode["next", "reward"].sum().item(),
        }
    return result


def relative_difference(a: float, b: float) -> float:
    return abs(a - b) / max(abs(a), abs(b), 1e-12)


def update_table(trees: list[Path], results: list[dict]) -> str:
    """Per update, each term of the first tree, the others' and the largest relative difference."""
    names = [str(t) for t in trees]
    lines = [
        "| update | term | " + " | ".join(names) + " | max rel. diff |",
        "|---" * (len(trees) + 3) + "|",
    ]
    worst = 0.0
    for i, first in enumerate(results[0]["records"]):
        for term, value in first.items():
            others = [r["records"][i].get(term) for r in results[1:]]
            if any(v is None for v in others):
                continue
            diff = max(relative_difference(value, v) for v in others)
            worst = max(worst, diff)
            if not term.startswith(HIDDEN_PREFIXES):
                cells = " | ".join(f"{v:.6g}" for v in [value, *others])
                lines.append(f"| {i} | {term} | {cells} | {diff:.1e} |")
    params = results[0]["params"]
    shared = [k for k in params if all(k in r["params"] for r in results[1:])]
    param_diff = max(
        relative_difference(params[k], r["params"][k]) for k in shared for r in results[1:]
    )
    lines.append("")
    lines.append(f"largest relative difference over every logged term: {worst:.1e}")
    lines.append(
        f"parameter norms after the updates ({len(shared)} tensors): largest relative "
        f"difference {param_diff:.1e}"
    )
    return "\n".join(lines)


def acting_table(trees: list[Path], results: list[dict]) -> str:
    lines = []
    for name in ("exploration", "deterministic"):
        first = results[0][name]
        for tree, other in zip(trees[1:], results[1:], strict=True):
            steps = min(len(first["actions"]), len(other[name]["actions"]))
            diffs = [
                max(
                    abs(x - y)
                    for x, y in zip(first["actions"][t], other[name]["actions"][t], strict=True)
                )
                for t in range(steps)
            ]
            first_diff = next((t for t, d in enumerate(diffs) if d > 1e-6), None)
            lines.append(
                f"{name}: {trees[0]} return {first['return']:.1f}, {tree} "
                f"{other[name]['return']:.1f}; largest action difference {max(diffs):.3g}, "
                f"first step that differs: {first_diff}; steps 0-4: "
                + " ".join(f"{d:.3g}" for d in diffs[:5])
            )
    return "\n".join(lines)


def _in_tree(tree: Path, args: list[str]) -> None:
    """Runs this script's worker with ``tree`` first on the path and one torch thread."""
    env = dict(os.environ, PYTHONPATH=str(tree.resolve()), OMP_NUM_THREADS="1")
    subprocess.run([sys.executable, __file__, "--worker", str(tree), *args], env=env, check=True)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path, help="run dir of examples/dreamer_dmwm.py")
    parser.add_argument("trees", type=Path, nargs="+", help="code trees (dirs of the project)")
    parser.add_argument("--updates", type=int, default=3)
    parser.add_argument("--env-seed", type=int, default=5, help="the acting episode's env seed")
    parser.add_argument("--deterministic-linn", action="store_true")
    parser.add_argument("--worker", type=Path, help=argparse.SUPPRESS)
    parser.add_argument("--job", nargs=2, help=argparse.SUPPRESS)  # kind, output file
    args = parser.parse_args(argv)
    checkpoint = args.run / "checkpoints" / "last.pt"
    if args.worker is not None:
        import torch

        torch.set_num_threads(1)
        kind, out = args.job
        out = Path(out)
        if kind == "batches":
            make_batches(args.worker, checkpoint, args.run, args.updates, out)
        elif kind == "updates":
            batches = out.parent / "batches.pt"
            result = run_updates(args.worker, checkpoint, batches, args.deterministic_linn)
            out.write_text(json.dumps(result))
        else:
            out.write_text(json.dumps(run_acting(args.worker, checkpoint, args.env_seed)))
        return
    if len(args.trees) < 2:
        parser.error("give at least two code trees")
    common = [str(args.run), ".", "--updates", str(args.updates), "--env-seed", str(args.env_seed)]
    if args.deterministic_linn:
        common.append("--deterministic-linn")
    with tempfile.TemporaryDirectory() as scratch:
        scratch = Path(scratch)
        _in_tree(args.trees[0], [*common, "--job", "batches", str(scratch / "batches.pt")])
        updates, acting = [], []
        for i, tree in enumerate(args.trees):
            _in_tree(tree, [*common, "--job", "updates", str(scratch / f"updates_{i}.json")])
            _in_tree(tree, [*common, "--job", "acting", str(scratch / f"acting_{i}.json")])
            updates.append(json.loads((scratch / f"updates_{i}.json").read_text()))
            acting.append(json.loads((scratch / f"acting_{i}.json").read_text()))
    print(
        f"run {args.run}, {args.updates} updates, LINN order "
        f"{'kept' if args.deterministic_linn else 'swapped at random (training mode)'}\n"
    )
    print(update_table(args.trees, updates))
    print()
    print(acting_table(args.trees, acting))


if __name__ == "__main__":
    main()
