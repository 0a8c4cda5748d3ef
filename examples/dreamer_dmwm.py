"""DMWM-AC: Algorithm 1 of "Dual-Mind World Models" (NeurIPS 2025) as a TorchRL training script.

    python examples/dreamer_dmwm.py                        # cpu preset: state cartpole-swingup
    python examples/dreamer_dmwm.py algo=dreamer           # the baseline: S2 -> S1 feedback off
    python examples/dreamer_dmwm.py algo=dmwm_gd           # DMWM-GD: acts by gradient-based MPC
    python examples/dreamer_dmwm.py preset=paper env=walker-walk
    python examples/dreamer_dmwm.py resume=runs/cartpole-swingup/dmwm_ac/seed0_...

Reads top to bottom as Algorithm 1: seed episodes with random actions, then repeat { C gradient
steps on System 1, System 2, the actor-critic in imagination and the S2 -> S1 feedback, each
with its own optimiser; collect one episode with the exploration policy; evaluate every N
episodes }. Everything reusable comes from ``torchrl_dmwm`` and TorchRL; the run directory holds
``config.yaml``, ``logs/`` (TorchRL logger), ``checkpoints/last.pt`` (everything a resume needs),
``checkpoints/best.pt`` (the agent at the run's best evaluation), ``replay/`` (memory-mapped
replay buffer), ``summary.json`` and ``eval_return.png``.

``algo=dmwm_gd`` (Algorithm 2) trains exactly as DMWM-AC but acts, in the real env and in
evaluation, with :class:`~torchrl_dmwm.GradMPCPlanner` over the world model (``planner.*``),
its imagined return bootstrapped with the learned value; the actor is still trained, because
the imagination feedback of Algorithm 1 imagines with it.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # before anything imports mujoco (torchrl.envs does)

import contextlib  # noqa: E402
import copy  # noqa: E402
import fcntl  # noqa: E402
import functools  # noqa: E402
import importlib.util  # noqa: E402
import itertools  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import random  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402
from pathlib import Path  # noqa: E402

import hydra  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from hydra.core.hydra_config import HydraConfig  # noqa: E402
from omegaconf import DictConfig, OmegaConf  # noqa: E402
from torch.optim.swa_utils import AveragedModel  # noqa: E402
from torchrl.collectors import Collector, MultiAsyncCollector  # noqa: E402
from torchrl.data import LazyMemmapStorage, SliceSampler, TensorDictReplayBuffer  # noqa: E402
from torchrl.envs import StepCounter, TransformedEnv  # noqa: E402
from torchrl.envs.utils import ExplorationType, set_exploration_type  # noqa: E402
from torchrl.objectives import DreamerActorLoss, DreamerValueLoss, ValueEstimators  # noqa: E402
from torchrl.record.loggers import CSVLogger, get_logger  # noqa: E402
from torchrl.weight_update import SharedMemWeightSyncScheme  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))
from dmwm_config import TrainConfig, register_configs  # noqa: E402

from torchrl_dmwm import (  # noqa: E402
    DMWMAgent,
    DMWMLoss,
    DMWMOptimizers,
    GradMPCPlanner,
    make_env,
    make_policy,
)
from torchrl_dmwm.agent import read_checkpoint  # noqa: E402
from torchrl_dmwm.atomic_files import atomic_open, write_text_atomic  # noqa: E402
from torchrl_dmwm.envs import (  # noqa: E402
    DMWMImaginationEnv,
    LogicConsistency,
    default_action_repeat,
)
from torchrl_dmwm.evaluation import (  # noqa: E402
    consistency_by_horizon,
    imagination_video,
    stack_episodes,
)
from torchrl_dmwm.evaluation.metrics import sorted_horizons  # noqa: E402
from torchrl_dmwm.evaluation.runs import BEST_CHECKPOINT_FILE, CHECKPOINT_FILE  # noqa: E402
from torchrl_dmwm.hardware import cpu_description, cpu_has_native_bf16  # noqa: E402
from torchrl_dmwm.objectives import (  # noqa: E402
    imagined_actor_entropy,
    make_slow_value,
    replay_value_loss,
)
from torchrl_dmwm.run_logs import purge_tensorboard_after, set_aside_rows_after  # noqa: E402

register_configs()

ALGOS = ("dmwm_ac", "dreamer", "dmwm_gd")
COLLECTORS = ("sync", "multi_async")
#: logger name -> the package it needs (the pip extra of the same name), None for none
LOGGERS = {"csv": None, "wandb": "wandb", "tensorboard": "tensorboard", "none": None}
TRAJ_KEY = ("collector", "traj_ids")
REPLAY_KEYS = ["action", "is_init", TRAJ_KEY]
NEXT_KEYS = ["reward", "done", "terminated", "truncated"]


def seed_everything(seed: int) -> None:
    """Seed torch, numpy and random."""
    torch.manual_seed(seed)
    np.random.seed(seed)
    random.seed(seed)


def resolve_device(name: str) -> torch.device:
    """The torch device of ``device=name``: ``auto`` is CUDA where there is a GPU, else the CPU.

    Raises:
        ValueError: ``name`` is not a device, or not one this machine has (e.g. ``cuda`` with a
            CPU build of torch), before anything is built.
    """
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(name)
        torch.empty(0, device=device)
    except (RuntimeError, AssertionError) as error:  # torch raises either for a missing device
        raise ValueError(
            f"device={name!r} cannot be used here ({error}); use device=auto, cpu or cuda:N."
        ) from error
    return device


def build_env(cfg: DictConfig, seed: int, device: torch.device | str = "cpu"):
    """The task of ``cfg`` with the project's transforms (action repeat inside the env).

    The simulators run on the CPU; ``device`` is where the env's outputs are put.
    """
    return make_env(
        cfg.env,
        from_pixels=cfg.obs == "pixels",
        image_size=cfg.image_size,
        action_repeat=cfg.action_repeat,
        seed=seed,
        device=device,
        max_episode_steps=cfg.max_episode_steps,
    )


def episode_length(env, action_repeat: int) -> int:
    """Agent steps of one episode: the env's ``StepCounter`` limit (or gymnasium's).

    Gymnasium's time limit counts env steps; ``action_repeat`` of them make one agent step.
    """
    for transform in env.transform:
        if isinstance(transform, StepCounter) and transform.max_steps is not None:
            return transform.max_steps
    limit = getattr(env.base_env._env.spec, "max_episode_steps", None)
    if limit is None:
        raise ValueError("the env has no episode limit: set max_episode_steps.")
    return -(-limit // action_repeat)


def build_agent(cfg: DictConfig, env) -> DMWMAgent:
    """World model, LINN, actor and value at the sizes of ``cfg``."""
    wm = cfg.world_model
    return DMWMAgent.from_env(
        env,
        world_model=dict(
            belief_dim=wm.belief_dim,
            state_dim=wm.state_dim,
            hidden_dim=wm.hidden_dim,
            embedding_dim=wm.embedding_dim,
            cnn_channels=wm.cnn_channels,
            bit_depth=wm.bit_depth,
        ),
        linn=dict(
            logic_dim=cfg.linn.logic_dim,
            depth=cfg.linn.depth,
            cross=cfg.linn.cross,
            kappa=cfg.linn.kappa,
            input_swap=cfg.linn.input_swap,
            negatives=cfg.linn.negatives,
            negatives_from=cfg.linn.negatives_from,
            seed=cfg.seed,
        ),
        actor=dict(
            depth=cfg.actor_critic.actor_depth,
            num_cells=cfg.actor_critic.num_cells,
            distribution=cfg.actor_critic.distribution,
            min_std=cfg.actor_critic.min_std,
        ),
        value=dict(depth=cfg.actor_critic.value_depth, num_cells=cfg.actor_critic.num_cells),
    )


def build_replay_buffer(cfg: DictConfig, run_dir: Path) -> TensorDictReplayBuffer:
    """Memory-mapped buffer in the run dir; slices stay in one trajectory, pixels uint8.

    Trajectories are told apart by the collector's trajectory ids, not by ``done``: the batches
    of several ``multi_async`` workers are stored one after the other, and one worker's
    unfinished episode must not run on into another worker's. Slices are ``batch_length`` long
    (strict), so an episode that ends sooner (early termination) is stored but never sampled.
    """
    return TensorDictReplayBuffer(
        storage=LazyMemmapStorage(cfg.replay_size, scratch_dir=run_dir / "replay" / "storage"),
        sampler=SliceSampler(slice_len=cfg.batch_length, traj_key=TRAJ_KEY, strict_length=True),
        batch_size=cfg.batch_size * cfg.batch_length,
    )


def next_trajectory_id(replay_buffer: TensorDictReplayBuffer) -> int:
    """One past the largest trajectory id stored (0 when empty).

    A new collector numbers its trajectories from 0 again; on resume its ids are shifted by this
    so that they never continue a stored trajectory.
    """
    if len(replay_buffer) == 0:
        return 0
    return int(replay_buffer.storage[: len(replay_buffer)][TRAJ_KEY].max()) + 1


def build_collector(
    cfg, env, policy, *, seed, frames_per_episode, total_frames, random_frames, device
):
    """One episode per batch; random actions for the seed episodes (Algorithm 1).

    ``env`` is the single collector's env; ``multi_async`` workers build their own, with the
    policy's recurrent-state primer like ``env``, seeded (env, torch and numpy) from ``seed`` by
    ``MultiAsyncCollector.set_seed``, so that ``seed=`` reproduces their seed episodes; they
    keep their own copy of the weights, refreshed by ``update_policy_weights_()`` after each
    round of updates (not the trainer's weights read in place, mid-update). The envs step on the
    CPU and the policy acts on ``device`` (TorchRL's collectors move the data between them);
    episodes are stored on the CPU, where the replay buffer is.
    """
    devices = dict(env_device="cpu", policy_device=device, storing_device="cpu")
    if cfg.collector == "multi_async":
        # the workers get this CPU primer, not the policy (its specs may be on a GPU)
        primer = policy.make_tensordict_primer()

        def make_worker_env(worker: int):
            torch.set_num_threads(1)  # spinning torch threads starve the software renderer
            worker_env = build_env(cfg, seed + worker)
            worker_env.append_transform(primer.clone())
            return worker_env

        collector = MultiAsyncCollector(
            [functools.partial(make_worker_env, worker) for worker in range(cfg.num_workers)],
            policy,
            frames_per_batch=frames_per_episode,
            total_frames=total_frames,
            init_random_frames=random_frames,
            weight_sync_schemes={"policy": SharedMemWeightSyncScheme(atomic=True)},
            **devices,
        )
        # the workers' own torch / numpy RNGs (seed-episode actions, exploration noise,
        # posterior samples) and envs, from ``seed``: TorchRL's per-worker "seed" message
        collector.set_seed(seed)
        return collector
    return Collector(
        env,
        policy,
        frames_per_batch=frames_per_episode,
        total_frames=total_frames,
        init_random_frames=random_frames,
        **devices,
    )


def build_acting(cfg: DictConfig, agent: DMWMAgent, env) -> torch.nn.Module:
    """The actor, or for ``algo=dmwm_gd`` a Grad-MPC planner in the world model (Algorithm 2).

    It picks the action from the posterior ``"state"`` / ``"belief"`` inside ``make_policy``.
    """
    if cfg.algo != "dmwm_gd":
        return agent.actor
    return GradMPCPlanner.from_config(
        cfg.planner, agent.world_model, env, value=agent.value, gamma=cfg.actor_critic.gamma
    )


def build_model_loss(cfg: DictConfig, agent: DMWMAgent) -> DMWMLoss:
    """System 1 + System 2 + feedback (Eq. 12-16); ``algo=dreamer`` turns the feedback off."""
    dmwm = cfg.algo != "dreamer"
    wm = cfg.world_model
    return DMWMLoss(
        agent.world_model,
        agent.linn,
        free_nats=wm.free_nats,
        dyn_weight=wm.dyn_weight,
        rep_weight=wm.rep_weight,
        reco_weight=wm.reco_weight,
        reward_weight=wm.reward_weight,
        feedback_posterior_weight=cfg.feedback.posterior if dmwm else 0.0,
        feedback_imagination_weight=cfg.feedback.imagination if dmwm else 0.0,
        feedback_posterior_depth=cfg.feedback.posterior_depth,
        imagination_horizon=cfg.imagination_horizon,
        imagination_starts=cfg.feedback.imagination_starts,
        actor=agent.actor if dmwm and cfg.feedback.imagination > 0 else None,
    )


def build_actor_critic(
    cfg: DictConfig, agent: DMWMAgent, env
) -> tuple[DreamerActorLoss, DreamerValueLoss]:
    """TorchRL's Dreamer actor and value losses, imagining through ``LogicConsistency``.

    ``env`` is a real env of the run (its specs shape the imagination env). With ``algo=dreamer``
    System 2 only scores the imagined steps (``train/consistency_imagined``), it never shapes
    their rewards. With ``actor_critic.slow_value_decay > 0`` the actor loss's value model (which
    its λ-returns, and so the value's targets, bootstrap from) is the value's slow EMA copy,
    ``actor_loss.value_model``, that :func:`actor_critic_step` updates.
    """
    ac = cfg.actor_critic
    imagination_env = TransformedEnv(
        DMWMImaginationEnv.from_world_model(agent.world_model, env, sample=ac.imagination_sample),
        LogicConsistency(
            agent.linn,
            reward_shaping=ac.logic_reward_shaping if cfg.algo != "dreamer" else 0.0,
        ),
    )
    bootstrap = agent.value
    if ac.slow_value_decay > 0:
        bootstrap = make_slow_value(agent.value, ac.slow_value_decay)
    actor_loss = DreamerActorLoss(
        agent.actor, bootstrap, imagination_env, imagination_horizon=cfg.imagination_horizon
    )
    # time_dim: TorchRL 0.15's actor loss hands the estimator a batch-less tensordict of [B, H, 1]
    # rewards and values, whose time dim it then takes to be the last (size 1): every λ-return
    # would be r_t + γ v(s_t+1), whatever λ (tests/test_example.py)
    actor_loss.make_value_estimator(
        ValueEstimators.TDLambda, gamma=ac.gamma, lmbda=ac.lmbda, time_dim=-2
    )
    return actor_loss, DreamerValueLoss(agent.value, gamma=ac.gamma)


def slow_value_of(losses: tuple[DreamerActorLoss, DreamerValueLoss]) -> AveragedModel | None:
    """The slow value the actor loss bootstraps from, ``None`` where it is the value itself."""
    value_model = losses[0].value_model
    return value_model if isinstance(value_model, AveragedModel) else None


def build_actor_critic_optimizers(cfg: DictConfig, agent: DMWMAgent) -> dict:
    """Adam for the actor and for the value (Appendix B.1), as ``{"actor", "value"}``."""
    ac = cfg.actor_critic
    return {
        "actor": torch.optim.Adam(agent.actor.parameters(), lr=ac.actor_lr, eps=ac.eps),
        "value": torch.optim.Adam(agent.value.parameters(), lr=ac.value_lr, eps=ac.eps),
    }


def actor_critic_step(
    cfg: DictConfig,
    agent: DMWMAgent,
    losses: tuple[DreamerActorLoss, DreamerValueLoss],
    optimizers: dict,
    batch,
    device: torch.device,
) -> tuple[dict, dict]:
    """One actor and one value step in imagination from the posterior states of ``batch``.

    ``batch`` is a replay batch that ``DMWMLoss`` has filled with ``("next", "state" |
    "belief")``; ``optimizers`` holds ``"actor"`` and ``"value"``. Returns the logged metrics
    and the gradient norms before clipping.
    """
    ac = cfg.actor_critic
    actor_loss, value_loss = losses
    starts = batch.get("next").select("state", "belief").reshape(-1)
    with torch.autocast(device.type, torch.bfloat16, enabled=cfg.bf16):
        actor_td, imagined = actor_loss(starts)
        loss_actor = actor_td["loss_actor"]
        if ac.entropy_weight > 0:
            entropy = imagined_actor_entropy(agent.actor, imagined)
            loss_actor = loss_actor - ac.entropy_weight * entropy.sum(-1).mean()
    grad_norms = {
        "actor": optimizer_step(
            loss_actor, optimizers["actor"], agent.actor, cfg.grad_clip, "actor"
        )
    }
    with torch.autocast(device.type, torch.bfloat16, enabled=cfg.bf16):
        value_td, _ = value_loss(imagined)
        loss_value = value_td["loss_value"]
        if ac.replay_value_weight > 0:
            # TorchRL's imagined value loss sums its H steps: weigh the replay states alike
            replay = replay_value_loss(
                agent.value, batch, gamma=ac.gamma, lmbda=ac.lmbda, bootstrap=slow_value_of(losses)
            )
            loss_value = loss_value + ac.replay_value_weight * cfg.imagination_horizon * replay
    grad_norms["value"] = optimizer_step(
        loss_value, optimizers["value"], agent.value, cfg.grad_clip, "value"
    )
    if (slow := slow_value_of(losses)) is not None:
        slow.update_parameters(agent.value)
    metrics = {"train/loss_actor": actor_td["loss_actor"].item()}
    metrics["train/consistency_imagined"] = imagined["next", "logic", "consistency"].mean().item()
    if ac.entropy_weight > 0:
        metrics["train/actor_entropy"] = entropy.mean().item()
    metrics["train/loss_value"] = value_td["loss_value"].item()
    if ac.replay_value_weight > 0:
        metrics["train/loss_value_replay"] = replay.item()
    return metrics, grad_norms


def build_logger(cfg: DictConfig, run_dir: Path, saved_state: dict | None = None):
    """TorchRL logger in ``run_dir/logs`` (``None`` for ``logger=none``).

    The csv logger writes videos as mp4 when torchcodec is installed, else as ``.pt`` uint8
    tensors (``get_logger`` would insist on mp4). ``saved_state`` (a resumed run's
    ``logger.state_dict()``) continues the same wandb run / tensorboard log.
    """
    if cfg.logger == "none":
        return None
    if cfg.logger == "csv":
        mp4 = importlib.util.find_spec("torchcodec") is not None
        return CSVLogger("logs", log_dir=str(run_dir), video_format="mp4" if mp4 else "pt")
    if saved_state is not None:  # the run dir may have moved since
        saved_state = {**saved_state, "log_dir": str(run_dir)}
    return get_logger(
        cfg.logger,
        state_dict=saved_state,
        logger_name=str(run_dir),
        # tensorboard writes to run_dir/logs; wandb names the run after its dir
        experiment_name="logs" if cfg.logger == "tensorboard" else run_dir.name,
        wandb_kwargs={
            "mode": cfg.wandb_mode,
            "project": "torchrl_dmwm",
            "group": f"{cfg.env}/{cfg.algo}",
            "config": OmegaConf.to_container(cfg, resolve=True),
        },
    )


def optimizer_step(loss, optimizer, module, grad_clip: float, name: str) -> float:
    """Backward, clip ``module``'s gradient norm, step; returns the norm before clipping.

    Raises:
        FloatingPointError: a non-finite ``name`` loss or gradient norm, before ``name``'s
            parameters change; the run stops there, and its last checkpoint is the last good
            state.
    """
    if not torch.isfinite(loss):
        raise FloatingPointError(
            f"non-finite {name} loss ({loss.item()}); the run stops before the {name} step "
            f"(its last checkpoint holds the last good state)."
        )
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    params = [p for p in module.parameters() if p.grad is not None]
    norm = torch.nn.utils.get_total_norm([p.grad for p in params])
    if not norm.isfinite():
        raise FloatingPointError(
            f"non-finite {name} gradient norm ({norm.item()}); the run stops before the {name} "
            f"step (its last checkpoint holds the last good state)."
        )
    torch.nn.utils.clip_grads_with_norm_(params, grad_clip, norm)
    optimizer.step()
    return norm.item()


def evaluate(cfg, agent, policy, eval_env, frames_per_episode) -> tuple[dict, list]:
    """Deterministic policy for ``eval_episodes`` episodes; consistency of imagination by H.

    Returns the metrics and the episodes.
    """
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        episodes = [
            eval_env.rollout(frames_per_episode, policy, break_when_any_done=True)
            for _ in range(cfg.eval_episodes)
        ]
    returns = torch.stack([ep["next", "reward"].sum() for ep in episodes])
    # episodes that end early (gym, MyoSuite) are padded and masked, not cut to the shortest
    stacked = stack_episodes(episodes)
    by_h = consistency_by_horizon(agent, stacked, horizons=tuple(cfg.consistency_horizons))
    metrics = {
        "return_mean": returns.mean().item(),
        "return_std": returns.std().item() if len(returns) > 1 else 0.0,
        "consistency": {str(h): mean for h, (mean, _) in by_h.items()},
    }
    return metrics, episodes


def save_atomic(state: dict, path: Path) -> None:
    """``torch.save`` to ``path`` through ``atomic_open``.

    A crash mid-write (or a power loss after the rename) never leaves a broken checkpoint.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_open(path, "wb") as file:
        torch.save(state, file)


def checkpoint_env_info(cfg) -> dict:
    """The env a checkpoint's agent acts in (``torchrl_dmwm.evaluation.checkpoint_env``)."""
    return {
        "name": cfg.env,
        "from_pixels": cfg.obs == "pixels",
        "action_repeat": cfg.action_repeat,
        "image_size": cfg.image_size,
        "max_episode_steps": cfg.max_episode_steps,
    }


def best_policy_state(cfg, agent, counters, result: dict) -> dict:
    """The content of ``checkpoints/best.pt``: a copy of the agent as it was evaluated.

    It loads like ``last.pt`` for acting (``DMWMAgent.from_checkpoint``, the evaluation tools),
    holds no optimiser or replay state, and is not a run to resume.
    """
    return {
        "agent": copy.deepcopy(agent.checkpoint()),
        "env": checkpoint_env_info(cfg),
        "counters": dict(counters),
        "eval": {k: result[k] for k in ("env_steps", "episodes", "return_mean", "return_std")},
        "config": OmegaConf.to_container(cfg, resolve=True),
    }


def restore_best_checkpoint(run_dir: Path, best: dict | None, env_steps: int) -> None:
    """On resume, make ``best.pt`` the best of the history ``last.pt`` holds.

    A ``best.pt`` written after that checkpoint (the run was killed between an evaluation and
    its checkpoint) is from steps the resumed run discards: it is set aside as
    ``best_after_checkpoint_<env_steps>.pt`` (``..._2.pt`` … when that exists), not lost, and
    the checkpoint's own best written.
    """
    path = run_dir / BEST_CHECKPOINT_FILE
    if path.exists():
        on_disk = torch.load(path, map_location="cpu", weights_only=False)
        if best is None or on_disk["eval"]["env_steps"] != best["eval"]["env_steps"]:
            aside = path.with_name(f"best_after_checkpoint_{env_steps}.pt")
            copies = itertools.count(2)  # a second interrupted resume of one checkpoint
            while aside.exists():
                aside = path.with_name(f"best_after_checkpoint_{env_steps}_{next(copies)}.pt")
            os.replace(path, aside)
            print(f"resume: {BEST_CHECKPOINT_FILE} of a later evaluation moved to {aside}")
    if best is not None and not path.exists():
        save_atomic(best, path)


def save_checkpoint(
    run_dir,
    *,
    agent,
    optimizers,
    counters,
    eval_history,
    best,
    cfg,
    replay_buffer,
    logger,
    device,
    slow_value=None,
):
    """Refresh the replay buffer's state on disk, then write ``checkpoints/last.pt`` atomically.

    The replay data (memmaps) is written in place as it is collected; its small metadata files
    (length, cursor, ...) are also kept in ``last.pt`` and restored from it on resume, so a kill
    while TorchRL rewrites them leaves the last checkpoint whole. ``best`` (the content of
    ``best.pt``, or ``None``) goes in too, so a resume restores the best policy of its history;
    ``slow_value`` (the actor-critic's slow value, or ``None``) likewise.
    """
    replay_dir = run_dir / "replay"
    replay_buffer.dumps(replay_dir)
    state = {
        "agent": agent.checkpoint(),
        "env": checkpoint_env_info(cfg),
        "optimizers": {name: opt.state_dict() for name, opt in optimizers.items()},
        "slow_value": None if slow_value is None else slow_value.state_dict(),
        "counters": dict(counters),
        "eval_history": list(eval_history),
        "best": best,
        "rng": {
            "torch": torch.get_rng_state(),
            "cuda": torch.cuda.get_rng_state(device) if device.type == "cuda" else None,
            "numpy": np.random.get_state(),
            "random": random.getstate(),
        },
        "config": OmegaConf.to_container(cfg, resolve=True),
        # wandb's run id (tensorboard's dir): a resume logs on into the same run
        "logger": None if cfg.logger in ("csv", "none") else logger.state_dict(),
        "replay_metadata": {
            str(p.relative_to(replay_dir)): p.read_bytes()
            for p in replay_dir.rglob("*")
            if p.is_file() and p.suffix != ".memmap"
        },
    }
    save_atomic(state, run_dir / CHECKPOINT_FILE)


def write_summary(run_dir, cfg, counters, eval_history, wall_time):
    """``summary.json`` and the eval-return plot ``eval_return.png``."""
    returns = [e["return_mean"] for e in eval_history]
    summary = {
        "algo": cfg.algo,
        "env": cfg.env,
        "obs": cfg.obs,
        "seed": cfg.seed,
        "imagination_horizon": cfg.imagination_horizon,
        "linn_depth": cfg.linn.depth,
        "final_return": returns[-1] if returns else None,
        "best_return": max(returns) if returns else None,
        "env_steps": counters["env_steps"],
        "episodes": counters["episodes"],
        "updates": counters["updates"],
        "replay_transitions": counters.get("replay_transitions", 0),
        "wall_time_s": wall_time,
        "consistency_by_horizon": eval_history[-1]["consistency"] if eval_history else {},
        "eval_history": eval_history,
    }
    write_text_atomic(run_dir / "summary.json", json.dumps(summary, indent=2))
    if eval_history:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        steps = [e["env_steps"] for e in eval_history]
        mean = np.array(returns)
        std = np.array([e["return_std"] for e in eval_history])
        fig, ax = plt.subplots(figsize=(5, 3.2))
        ax.plot(steps, mean, marker="o", label=cfg.algo)
        ax.fill_between(steps, mean - std, mean + std, alpha=0.25)
        ax.set_xlabel("env steps")
        ax.set_ylabel("eval return")
        ax.set_title(f"{cfg.env} ({cfg.obs})")
        ax.legend()
        fig.tight_layout()
        fig.savefig(run_dir / "eval_return.png", dpi=100)
        plt.close(fig)


RESUME_OVERRIDES = ("resume", "total_env_steps", "max_updates", "progress", "device")
RESUME_STATE = ("agent", "optimizers", "counters", "eval_history", "rng", "config")
# what a run writes into its dir: a fresh run refuses a dir holding any of them
RUN_ENTRIES = ("checkpoints", "replay", "logs", "summary.json", "config.yaml")
RUN_LOCK = ".lock"  # held by the process training into the run dir; holds its pid


def check_replay_on_disk(replay_dir: Path, metadata: dict[str, bytes]) -> None:
    """Refuse a checkpoint whose replay metadata does not describe the data in ``replay_dir``.

    Every storage ``meta.json`` of the checkpoint lists its tensors' shapes and dtypes; each
    tensor's ``.memmap`` file must be on disk with that many bytes. Checked before anything is
    written, so a ``last.pt`` of another run (another task, obs mode or replay size) is refused
    with the replay data, logs and config untouched.
    """
    for name, content in metadata.items():
        if Path(name).name != "meta.json":
            continue
        for key, entry in json.loads(content).items():
            if not (isinstance(entry, dict) and "shape" in entry and "dtype" in entry):
                continue  # a nested TensorDict: its own meta.json lists its tensors
            memmap = replay_dir / Path(name).parent / f"{key}.memmap"
            dtype = getattr(torch, entry["dtype"].removeprefix("torch."))
            expected = math.prod(entry["shape"]) * dtype.itemsize
            found = memmap.stat().st_size if memmap.is_file() else None
            if found != expected:
                raise ValueError(
                    f"resume: the checkpoint's replay holds {key!r} of shape {entry['shape']} "
                    f"({entry['dtype']}, {expected} bytes), but {memmap} "
                    f"{'is missing' if found is None else f'has {found} bytes'}: the checkpoint "
                    f"is not this run's (another task, obs mode or replay size?)."
                )


def resolve_run(
    cfg: DictConfig, held: contextlib.ExitStack
) -> tuple[DictConfig, Path, dict | None]:
    """A fresh run lives in Hydra's output dir; ``resume=DIR`` reloads DIR's checkpoint.

    The run dir is held (:func:`hold_run_dir`, entered on ``held``) before its checkpoint is
    read, so a resume never goes on from a state that the process training into the run is
    about to replace.

    Raises:
        RuntimeError: another process holds the run dir.
        FileExistsError: a fresh run into a dir that already holds a run.
        FileNotFoundError: on resume, no checkpoint or no replay directory.
        ValueError: on resume, an override other than the budgets, a budget already spent, or
            a checkpoint that is not a training checkpoint of this run.
    """
    if cfg.resume:
        run_dir = Path(cfg.resume)
        if not (run_dir / CHECKPOINT_FILE).exists():
            raise FileNotFoundError(f"resume: no {CHECKPOINT_FILE} in {run_dir}.")
        # the checkpoint's config defines the experiment; only the budgets may change
        overrides = {o.split("=")[0]: o for o in HydraConfig.get().overrides.task}
        fixed = [o for key, o in overrides.items() if key not in RESUME_OVERRIDES]
        if fixed:
            raise ValueError(
                f"resume: only {', '.join(RESUME_OVERRIDES[1:])} can be overridden, the run "
                f"fixes the rest; got {' '.join(fixed)}."
            )
        held.enter_context(hold_run_dir(run_dir))
        state = read_checkpoint(run_dir / CHECKPOINT_FILE)
        if missing := [k for k in RESUME_STATE if k not in state]:
            raise ValueError(
                f"resume: {run_dir / CHECKPOINT_FILE} has no {', '.join(missing)}: not a "
                f"training checkpoint of this script (best.pt holds an agent only)."
            )
        if not (run_dir / "replay").is_dir():
            raise FileNotFoundError(
                f"resume: {run_dir} has no replay/ directory to reattach the replay buffer from."
            )
        check_replay_on_disk(run_dir / "replay", state.get("replay_metadata", {}))
        # onto the schema: fields added since the checkpoint was written take their defaults
        saved = OmegaConf.merge(OmegaConf.structured(TrainConfig), state["config"])
        saved.resume = str(run_dir)
        for key in set(RESUME_OVERRIDES[1:]) & set(overrides):  # the others keep the run's
            saved[key] = cfg[key]
        env_steps, updates = state["counters"]["env_steps"], state["counters"]["updates"]
        max_updates = math.inf if saved.max_updates is None else saved.max_updates
        if env_steps >= saved.total_env_steps or updates >= max_updates:
            raise ValueError(
                f"resume: the run is done ({env_steps} env steps, {updates} updates); pass a "
                f"larger total_env_steps= (now {saved.total_env_steps}) or max_updates= "
                f"(now {saved.max_updates}) to continue it."
            )
        return saved, run_dir, state
    run_dir = Path(HydraConfig.get().runtime.output_dir)
    if found := [name for name in RUN_ENTRIES if (run_dir / name).exists()]:
        hint = (
            f"continue it with resume={run_dir}"
            if (run_dir / CHECKPOINT_FILE).is_file()
            else "it has no checkpoint to resume from (it stopped before its first one): "
            "delete it to reuse the dir"
        )
        raise FileExistsError(
            f"{run_dir} already holds a run ({', '.join(found)}): pick a new hydra.run.dir, or "
            f"{hint}."
        )
    run_dir.mkdir(parents=True, exist_ok=True)
    held.enter_context(hold_run_dir(run_dir))
    return cfg, run_dir, None


def claim_run_dir(run_dir: Path) -> None:
    """Make a fresh run's ``checkpoints/`` before its first write.

    Of two runs started into one dir at once (the same default dir in the same second), only
    one goes on.

    Raises:
        FileExistsError: another run made it first.
    """
    try:
        (run_dir / CHECKPOINT_FILE.parent).mkdir()
    except FileExistsError:
        raise FileExistsError(
            f"{run_dir} was taken by another run started at the same time: pick a new "
            f"hydra.run.dir."
        ) from None


@contextlib.contextmanager
def hold_run_dir(run_dir: Path):
    """Hold ``run_dir`` while this process trains into it (an exclusive ``flock``).

    A second process into the same run (``resume=`` started twice, a scheduler requeueing a
    job that still runs) is refused before it touches the replay data, logs or checkpoints.
    The lock goes with the process, so a killed run leaves nothing to clean up.

    Raises:
        RuntimeError: another process holds the run dir.
    """
    with open(run_dir / RUN_LOCK, "a+", encoding="utf-8") as lock:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            lock.seek(0)
            raise RuntimeError(
                f"{run_dir} is in use by another process (pid {lock.read().strip() or '?'}): "
                f"wait for it to end, or stop it, before training into it."
            ) from None
        lock.truncate(0)
        lock.write(f"{os.getpid()}\n")
        lock.flush()
        yield


def save_hydra_record(cfg: DictConfig) -> None:
    """Hydra's record of this call (``config.yaml``, ``hydra.yaml``, ``overrides.yaml``).

    Written to ``<Hydra output dir>/.hydra`` as Hydra writes it, but only once
    :func:`resolve_run` has accepted the run dir. The config turns Hydra's own writing off
    (``hydra.output_subdir: null``): Hydra writes before the script runs, so a refused fresh
    call into a run's dir would overwrite that run's record.
    """
    hydra_cfg = HydraConfig.instance().cfg
    record = Path(hydra_cfg.hydra.runtime.output_dir) / ".hydra"
    record.mkdir(parents=True, exist_ok=True)
    nodes = {"config": cfg, "hydra": hydra_cfg, "overrides": hydra_cfg.hydra.overrides.task}
    for name, node in nodes.items():
        (record / f"{name}.yaml").write_text(OmegaConf.to_yaml(node), encoding="utf-8")


def train(cfg: DictConfig, run_dir: Path, state: dict | None) -> dict:
    """Algorithm 1: seed episodes, then gradient steps, collection and evaluation."""
    if cfg.algo not in ALGOS:
        raise ValueError(f"algo must be one of {', '.join(ALGOS)}, got {cfg.algo!r}.")
    if cfg.obs not in ("state", "pixels"):
        raise ValueError(f"obs must be state or pixels, got {cfg.obs!r}.")
    if cfg.video and cfg.obs != "pixels":
        raise ValueError("video=true needs obs=pixels (the videos show decoded frames).")
    positive = ("collect_interval", "batch_size", "batch_length", "eval_every", "eval_episodes")
    positive += ("checkpoint_every", "num_workers", "replay_size")
    if bad := [f"{k}={cfg[k]}" for k in positive if cfg[k] < 1]:
        raise ValueError(f"{', '.join(bad)}: must be >= 1 ({', '.join(positive)}).")
    if cfg.collector not in COLLECTORS:
        raise ValueError(
            f"collector must be one of {', '.join(COLLECTORS)}, got {cfg.collector!r}."
        )
    if cfg.logger not in LOGGERS:
        raise ValueError(f"logger must be one of {', '.join(LOGGERS)}, got {cfg.logger!r}.")
    if (package := LOGGERS[cfg.logger]) and importlib.util.find_spec(package) is None:
        raise ModuleNotFoundError(
            f"logger={cfg.logger} needs the {package} package: pip install "
            f"'torchrl_dmwm[{package}]' (or pick logger=csv)."
        )
    if not (cfg.grad_clip > 0 and math.isfinite(cfg.grad_clip)):
        raise ValueError(
            f"grad_clip={cfg.grad_clip}: must be a finite max norm > 0 (a norm <= 0 would zero "
            f"or flip every gradient)."
        )
    if not cfg.exploration_noise >= 0:
        raise ValueError(f"exploration_noise={cfg.exploration_noise}: must be >= 0.")
    gamma, lmbda = cfg.actor_critic.gamma, cfg.actor_critic.lmbda
    if not (0 < gamma <= 1 and 0 <= lmbda <= 1):
        raise ValueError(
            f"actor_critic.gamma={gamma}, actor_critic.lmbda={lmbda}: need 0 < gamma <= 1 and "
            f"0 <= lmbda <= 1."
        )
    if not 0 <= cfg.actor_critic.slow_value_decay < 1:
        raise ValueError(
            f"actor_critic.slow_value_decay={cfg.actor_critic.slow_value_decay}: must be in "
            f"[0, 1) (0: the λ-returns bootstrap from the value itself)."
        )
    if cfg.total_env_steps < 1 or (cfg.max_updates is not None and cfg.max_updates < 1):
        raise ValueError(
            f"total_env_steps={cfg.total_env_steps}, max_updates={cfg.max_updates}: the budgets "
            f"must be >= 1 (max_updates=null: no limit)."
        )
    try:  # checked before any training: the first evaluation would fail otherwise
        sorted_horizons(cfg.consistency_horizons)
    except ValueError as error:
        raise ValueError(f"consistency_horizons={cfg.consistency_horizons}: {error}") from None
    if cfg.seed_episodes < 0 or cfg.pretrain_updates < 0:
        raise ValueError(
            f"seed_episodes={cfg.seed_episodes}, pretrain_updates={cfg.pretrain_updates}: "
            f"must be >= 0."
        )
    if (
        cfg.algo == "dmwm_gd"
        and cfg.planner.value_bootstrap
        and cfg.actor_critic.logic_reward_shaping
    ):
        raise ValueError(
            "algo=dmwm_gd with planner.value_bootstrap=true and actor_critic.logic_reward_shaping"
            f"={cfg.actor_critic.logic_reward_shaping}: the value would hold the shaping bonus "
            "that the planner's imagined rewards lack; set one of them off."
        )
    device = resolve_device(cfg.device)
    if device.type == "cuda":
        torch.cuda.set_device(device)  # TorchRL's collectors synchronise the current device
        torch.backends.cudnn.benchmark = True  # the convolutions see a few fixed shapes
    if cfg.bf16 and device.type == "cpu" and not cpu_has_native_bf16():
        warnings.warn(
            f"bf16=true, but this CPU has no bf16 instructions (AMX / AVX512-BF16): the "
            f"updates will be slower than in fp32 ({cpu_description()}).",
            stacklevel=2,
        )
    if cfg.bf16 and device.type == "cuda" and not torch.cuda.is_bf16_supported():
        warnings.warn(
            f"bf16=true, but {torch.cuda.get_device_name(device)} has no native bf16: the "
            "updates will be slower than in fp32.",
            stacklevel=2,
        )
    seed_everything(cfg.seed)

    # Environments and networks.
    # a resumed run's envs take new seeds: its episodes do not start as the first ones did
    env_seed = cfg.seed + (10_007 * state["counters"]["episodes"] if state else 0)
    train_env = build_env(cfg, env_seed)  # on the CPU: the collector moves its data
    # evaluation rolls the policy in the env itself: its outputs on the networks' device
    eval_env = build_env(cfg, env_seed + 1_000, device)  # the report evaluates on seed + 10_000
    agent = build_agent(cfg, train_env).to(device)
    policy = make_policy(
        agent.world_model,
        build_acting(cfg, agent, train_env),
        train_env.action_spec.to(device),
        exploration_noise=cfg.exploration_noise,
        sample_posterior=cfg.sample_posterior,
    ).to(device)
    # evaluation acts with its own planner: its warm-start plan never carries into collection
    eval_policy = make_policy(
        agent.world_model,
        build_acting(cfg, agent, eval_env),
        eval_env.action_spec,
        exploration_noise=0.0,
    )
    train_env.append_transform(policy.make_tensordict_primer())
    eval_env.append_transform(eval_policy.make_tensordict_primer())
    action_repeat = cfg.action_repeat or default_action_repeat(cfg.env)
    frames_per_episode = episode_length(train_env, action_repeat)
    if cfg.batch_length > frames_per_episode:
        raise ValueError(
            f"batch_length={cfg.batch_length} is longer than an episode ({frames_per_episode} "
            f"agent steps), and slices never cross an episode end: lower batch_length or raise "
            f"max_episode_steps."
        )

    # Losses: System 1 + System 2 + feedback (DMWMLoss), actor and value in imagination (TorchRL).
    dmwm = cfg.algo != "dreamer"
    model_loss = build_model_loss(cfg, agent)
    actor_critic = build_actor_critic(cfg, agent, train_env)

    # One optimiser per part (Algorithm 1).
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
    optimizers = {"model": model_optim, **build_actor_critic_optimizers(cfg, agent)}

    if state is None:
        claim_run_dir(run_dir)
    replay_buffer = build_replay_buffer(cfg, run_dir)
    counters = {"env_steps": 0, "episodes": 0, "updates": 0, "wall_time_s": 0.0}
    eval_history: list[dict] = []
    best = None  # best.pt's content: the agent at the best evaluation so far
    if state is not None:  # resume: networks, optimisers, counters, RNG, replay data
        agent.load_state_dict(DMWMAgent.from_checkpoint(state["agent"]).state_dict())
        for name, opt in optimizers.items():
            opt.load_state_dict(state["optimizers"][name])
        if (slow := slow_value_of(actor_critic)) is not None:
            if state.get("slow_value") is not None:
                slow.load_state_dict(state["slow_value"])
            else:  # a run that trained without it: the slow value starts from the value
                slow.module.load_state_dict(agent.value.state_dict())
        counters.update(state["counters"])
        eval_history = list(state["eval_history"])
        best = state.get("best")  # checkpoints of earlier versions hold none
        restore_best_checkpoint(run_dir, best, counters["env_steps"])
        torch.set_rng_state(state["rng"]["torch"])
        if device.type == "cuda" and state["rng"].get("cuda") is not None:
            torch.cuda.set_rng_state(state["rng"]["cuda"], device)
        np.random.set_state(state["rng"]["numpy"])
        random.setstate(state["rng"]["random"])
        # checkpoints of earlier versions hold no replay metadata: theirs is on disk only
        for name, content in state.get("replay_metadata", {}).items():
            (run_dir / "replay" / name).write_bytes(content)
        replay_buffer.loads(run_dir / "replay")
        # a run killed between checkpoints has logged rows past its checkpoint
        logs = run_dir / "logs"
        if cfg.logger == "csv" and (aside := set_aside_rows_after(logs, counters["env_steps"])):
            print(f"resume: csv rows logged after the checkpoint moved to {aside}")
    # once the run is built (and its state restored)
    write_text_atomic(run_dir / "config.yaml", OmegaConf.to_yaml(cfg))

    logger = build_logger(cfg, run_dir, state.get("logger") if state is not None else None)
    if state is not None and cfg.logger == "tensorboard":
        purge_tensorboard_after(logger.experiment, counters["env_steps"])

    def log(metrics: dict) -> None:
        if logger is not None:
            for name, value in metrics.items():
                logger.log_scalar(name, float(value), step=counters["env_steps"])

    remaining = max(cfg.total_env_steps - counters["env_steps"], 0) // action_repeat
    remaining_episodes = max(-(-remaining // frames_per_episode), 1)
    random_frames = max(cfg.seed_episodes - counters["episodes"], 0) * frames_per_episode
    collector = build_collector(
        cfg,
        train_env,
        policy,
        seed=env_seed,
        frames_per_episode=frames_per_episode,
        total_frames=remaining_episodes * frames_per_episode,
        random_frames=random_frames,
        device=device,
    )
    keep = REPLAY_KEYS + [("next", k) for k in NEXT_KEYS + [agent.world_model.obs_key]]
    trajectory_id_offset = next_trajectory_id(replay_buffer)

    def update() -> dict:
        """One gradient step of every part: S1 + S2 + feedback, then actor and value."""
        if dmwm:  # the feedback is off until feedback.start_env_steps
            on = counters["env_steps"] >= cfg.feedback.start_env_steps
            model_loss.feedback_posterior_weight = cfg.feedback.posterior if on else 0.0
            model_loss.feedback_imagination_weight = cfg.feedback.imagination if on else 0.0
        batch = replay_buffer.sample().reshape(cfg.batch_size, cfg.batch_length)
        batch = batch.to(device, non_blocking=True)
        with torch.autocast(device.type, torch.bfloat16, enabled=cfg.bf16):
            losses = model_loss(batch)
        grad_norms = model_optim.step(losses)
        metrics = {f"train/{k}": v.item() for k, v in losses.items()}
        ac_metrics, ac_grad_norms = actor_critic_step(
            cfg, agent, actor_critic, optimizers, batch, device
        )
        metrics.update(ac_metrics)
        grad_norms.update(ac_grad_norms)
        metrics.update({f"train/grad_norm_{k}": v for k, v in grad_norms.items()})
        return metrics

    def record_eval() -> None:
        nonlocal best
        result, episodes = evaluate(cfg, agent, eval_policy, eval_env, frames_per_episode)
        result.update(env_steps=counters["env_steps"], episodes=counters["episodes"])
        if all(result["return_mean"] > e["return_mean"] for e in eval_history):
            best = best_policy_state(cfg, agent, counters, result)
            save_atomic(best, run_dir / BEST_CHECKPOINT_FILE)
        eval_history.append(result)
        log({"eval/return": result["return_mean"], "eval/return_std": result["return_std"]})
        log({f"eval/consistency_h{h}": c for h, c in result["consistency"].items()})
        if cfg.video and logger is not None:
            # the first eval episode, real (left) and imagined open-loop from 5 steps (right)
            context = min(5, episodes[0].shape[0])  # an episode may end within 5 steps
            video = imagination_video(agent.world_model, episodes[0], context=context)
            video = video[None].cpu()
            logger.log_video("eval/real_vs_imagined", video, step=counters["env_steps"])

    def checkpoint() -> None:
        counters["wall_time_s"] = previous_wall_time + time.time() - start_time
        save_checkpoint(
            run_dir,
            agent=agent,
            optimizers=optimizers,
            counters=counters,
            eval_history=eval_history,
            best=best,
            cfg=cfg,
            replay_buffer=replay_buffer,
            logger=logger,
            device=device,
            slow_value=slow_value_of(actor_critic),
        )

    progress = None
    if cfg.progress:
        from tqdm import tqdm

        progress = tqdm(total=cfg.total_env_steps, initial=counters["env_steps"], unit="step")
    start_time, start_env_steps = time.time(), counters["env_steps"]  # this process's share
    previous_wall_time = counters.get("wall_time_s", 0.0)
    last_return, last_loss = float("nan"), float("nan")
    iteration_start = time.time()
    try:
        for data in collector:
            counters["episodes"] += 1
            counters["env_steps"] += data.numel() * action_repeat
            stored = data.select(*keep)
            stored[TRAJ_KEY] = stored[TRAJ_KEY] + trajectory_id_offset
            replay_buffer.extend(stored)
            counters["replay_transitions"] = len(replay_buffer)
            done = data["next", "done"].squeeze(-1)
            last_return = data["next", "episode_reward"][done].mean().item()
            log({"train/episode_return": last_return, "train/episodes": counters["episodes"]})

            if counters["episodes"] >= cfg.seed_episodes:
                update_start = time.time()
                # Dreamer-v1's "pretrain": extra updates on the seed episodes, once
                first = counters["updates"] == 0
                steps = cfg.collect_interval + (cfg.pretrain_updates if first else 0)
                updates_before = counters["updates"]
                for _ in range(steps):
                    metrics = update()
                    counters["updates"] += 1
                    if cfg.max_updates is not None and counters["updates"] >= cfg.max_updates:
                        break
                update_time = time.time() - update_start
                steps_run = counters["updates"] - updates_before
                metrics["train/update_time_s"] = update_time / steps_run
                metrics["train/env_steps_per_s"] = (counters["env_steps"] - start_env_steps) / (
                    time.time() - start_time
                )
                # one iteration of Algorithm 1: this episode's collection + its C updates
                iteration_time = time.time() - iteration_start
                metrics["train/iteration_time_s"] = iteration_time
                metrics["train/iteration_env_steps_per_s"] = (
                    data.numel() * action_repeat / iteration_time
                )
                last_loss = metrics["train/loss_model_reco"]
                log(metrics)
                collector.update_policy_weights_()

            if counters["episodes"] % cfg.eval_every == 0:
                record_eval()
            if counters["episodes"] % cfg.checkpoint_every == 0:
                checkpoint()
            if progress is not None:
                progress.update(data.numel() * action_repeat)
                progress.set_postfix(ret=f"{last_return:.1f}", reco=f"{last_loss:.3f}")
            iteration_start = time.time()
            budget_spent = counters["env_steps"] >= cfg.total_env_steps
            if budget_spent or (
                cfg.max_updates is not None and counters["updates"] >= cfg.max_updates
            ):
                break
    finally:  # also on an error or Ctrl-C: stop the env workers
        collector.shutdown()
        if progress is not None:
            progress.close()

    if not eval_history or eval_history[-1]["episodes"] != counters["episodes"]:
        record_eval()
    checkpoint()
    write_summary(run_dir, cfg, counters, eval_history, counters["wall_time_s"])
    if logger is not None:
        logger.close()  # wandb finishes its run here, before the script prints its result
    return {"run_dir": str(run_dir), **counters, "final_return": eval_history[-1]["return_mean"]}


@hydra.main(config_path="config", config_name="config", version_base=None)
def main(cfg: DictConfig) -> None:
    """Hydra entry point."""
    with contextlib.ExitStack() as held:
        resolved, run_dir, state = resolve_run(cfg, held)
        save_hydra_record(cfg)
        result = train(resolved, run_dir, state)
    print(json.dumps(result))


if __name__ == "__main__":
    main()
