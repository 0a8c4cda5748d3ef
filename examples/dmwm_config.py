"""Typed configuration of ``dreamer_dmwm.py`` (Hydra structured configs).

The defaults here are the paper's (Table 3) where no comment says otherwise (LINN's optimiser and
negatives, L 50, 5 eval episodes); ``preset=paper`` is Table 3 throughout. The presets in
``config/preset/`` switch many values at once: ``cpu`` (the default: state observations, 1380
gradient updates, see the README for measured wall times), ``cpu_long`` (the same with the
paper's 100 updates per episode) and ``paper`` (pixels, Table 3). Every field can be overridden
from the command line, e.g.
``python examples/dreamer_dmwm.py env=walker-walk algo=dreamer linn.depth=10``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from hydra.core.config_store import ConfigStore
from omegaconf import OmegaConf


@dataclass
class WorldModelConfig:
    """RSSM-S1 sizes and optimiser (Table 3)."""

    belief_dim: int = 200  # GRU belief; must equal hidden_dim (TorchRL's RSSMPrior)
    state_dim: int = 30  # diagonal-Gaussian stochastic state
    hidden_dim: int = 200  # RSSM, encoder/decoder MLP and head width
    embedding_dim: int = 1024  # observation embedding (pixels: 32 * cnn_channels)
    cnn_channels: int = 32  # conv width of the pixel encoder / decoder
    bit_depth: int = 5  # PlaNet pixel bit depth
    free_nats: float = 3.0  # KL free nats per (batch, time) element
    dyn_weight: float = 1.0  # KL[sg(q) || p]
    rep_weight: float = 1.0  # KL[q || sg(p)]
    reco_weight: float = 1.0  # observation reconstruction error
    reward_weight: float = 1.0  # reward error
    lr: float = 1e-3  # Adam learning rate
    eps: float = 1e-4  # Adam epsilon


@dataclass
class LinnConfig:
    """LINN-S2 sizes and optimiser (paper §2.2, DESIGN.md §2)."""

    logic_dim: int = 64  # logic vector size d
    depth: int = 30  # reasoning depth alpha
    cross: str = "lowrank"  # AND/OR cross term: lowrank | bilinear | none
    kappa: float = 1.0  # Sim sharpness
    input_swap: bool = True  # AND / OR inputs swapped at random in training (the paper's)
    # Not the paper's (SGD 1e-2, no negatives): with those LINN collapses to IMPLY = T and
    # tells true from mismatched next states at chance (benchmarks/linn_on_replay.py: AUC 0.48
    # after 500 steps on a run's posterior features; Adam 1e-3 + 4 negatives: 0.94).
    negatives: int = 4  # mismatched next states per step (paper: 0)
    # batch: from any other (slice, step); trajectory: another step of the same slice (harder)
    negatives_from: str = "batch"
    optimizer: str = "adam"  # adam | sgd (paper)
    lr: float | None = None  # None: 1e-3 for adam, 1e-2 for sgd
    weight_decay: float = 1e-5  # the parameter part of Eq. 13


@dataclass
class FeedbackConfig:
    """S2 -> S1 feedback weights (Eq. 15-16); ``algo=dreamer`` sets both to 0."""

    posterior: float = 1.0  # -mean ln C(phi) on posterior features
    imagination: float = 1.0  # logic loss on imagined rollouts, into the transition model
    # depth of phi in the posterior term; None: linn.depth; 0: Eq. 16's one-step rule
    posterior_depth: int | None = None
    imagination_starts: int | None = None  # starts per batch (None: all B * L)
    # Not in the paper (0): both weights are 0 until this many env steps, so that System 2 has
    # learned from System 1's data before it steers System 1.
    start_env_steps: int = 0


@dataclass
class PlannerConfig:
    """Grad-MPC of ``algo=dmwm_gd`` (Appendix B.2, Table 3: J 1000, I 40)."""

    horizon: int = 12  # imagined steps per candidate
    candidates: int = 1000  # J
    iterations: int = 40  # I gradient-ascent steps (step sizes 0.1 / 0.01 / 0.005 / 1e-4)
    init_std: float = 0.3  # candidates around the warm-start plan
    value_bootstrap: bool = True  # add gamma^H v(s_H) of the learned value
    # Not the paper's plain gradient step (sgd: a <- a + lr * dR/da, which throws the candidates
    # onto the action bounds at Table 3's step sizes): Adam steps, each candidate's best iterate.
    optimizer: str = "adam"
    keep_best: bool = True


@dataclass
class ActorCriticConfig:
    """Dreamer-v1 actor-critic in imagination (Appendix B.1)."""

    actor_depth: int = 4
    value_depth: int = 3
    num_cells: int = 200
    actor_lr: float = 1e-4
    value_lr: float = 1e-4
    eps: float = 1e-4
    gamma: float = 0.99
    lmbda: float = 0.95
    # Not in the paper (DreamerV2/V3): -weight * entropy of the actor on imagined states,
    # summed over the horizon like TorchRL's actor loss sums the λ-returns. 0 is the paper's.
    entropy_weight: float = 0.0
    # tanh_normal (Dreamer-v1, the paper's) or trunc_normal (DreamerV2, bounded scale)
    distribution: str = "tanh_normal"
    min_std: float = 0.1  # lower bound of the trunc_normal scale
    # Not in the paper (DreamerV3: 0.3): the value also regresses on the replayed posterior
    # states towards TD(λ) returns of the real rewards, at this weight per step. 0 is the paper's.
    replay_value_weight: float = 0.0
    # Not in the paper (DreamerV2's target critic, as an EMA): > 0 bootstraps the λ-returns of
    # the actor, the value and the replay value from an EMA of the value's weights with this
    # decay per update (objectives/slow_value.py). 0, the paper's, bootstraps from the value.
    # 0.98 on cartpole-balance (cpu_long, κ 5, 50k, seeds 0-3): dmwm_ac 935.1 ± 74.3 against
    # 894.4 without, dreamer 923.6 ± 68.0 against 910.2; each lower on one seed of four.
    slow_value_decay: float = 0.0
    # Dreamer samples the prior state at every imagined step; false rolls the prior mean instead
    # (deterministic imagination, not in the paper). On state cartpole-balance it did worse than
    # sampling (one seed, docs/results/README.md).
    imagination_sample: bool = True
    # The actor imagines through LogicConsistency, which scores every imagined step (logged as
    # train/consistency_imagined). Not in the paper: > 0 adds this weight * ln C(φ^α_t) to each
    # imagined reward (reward shaping by System 2). 0, the paper's, leaves the rewards alone.
    logic_reward_shaping: float = 0.0


@dataclass
class TrainConfig:
    """Everything one run of Algorithm 1 needs.

    An "episode" in the counts below (``seed_episodes``, ``eval_every``, ``checkpoint_every``)
    is one collection of an episode's length in agent steps: exactly one episode on DMC, and
    parts of several on tasks that end early (gym, MyoSuite).
    """

    algo: str = "dmwm_ac"  # dmwm_ac | dreamer (S2 -> S1 feedback off) | dmwm_gd (Grad-MPC acting)
    env: str = "cartpole-swingup"  # a DMC task of the paper or gym:<id>
    obs: str = "pixels"  # state | pixels
    seed: int = 0
    action_repeat: int | None = None  # None: the paper's per-task value
    max_episode_steps: int | None = None  # agent steps; None: 1000 env steps / action repeat
    image_size: int = 64
    total_env_steps: int = 1_000_000  # env steps (after action repeat) to train for
    seed_episodes: int = 5  # episodes with random actions before training
    collect_interval: int = 100  # gradient steps C between two collected episodes
    pretrain_updates: int = 0  # extra gradient steps on the seed episodes, once (Dreamer-v1)
    batch_size: int = 50  # B: slices per batch
    batch_length: int = 50  # L: steps per slice (Dreamer-v1: 50; Table 3 and the paper preset: 64)
    imagination_horizon: int = 30  # H
    exploration_noise: float = 0.3
    sample_posterior: bool = True  # collection acts from a posterior sample (Dreamer) or its mean
    replay_size: int = 1_000_000  # transitions kept
    grad_clip: float = 100.0
    eval_every: int = 10  # episodes between evaluations
    eval_episodes: int = 5  # deterministic evaluation episodes (paper: 100)
    consistency_horizons: list[int] = field(default_factory=lambda: [10, 30, 50, 100])
    checkpoint_every: int = 10  # episodes between checkpoints
    logger: str = "csv"  # csv | wandb | tensorboard | none
    wandb_mode: str = "offline"  # offline unless you set online
    video: bool = False  # log a real eval episode next to the model's imagination (pixels)
    collector: str = "sync"  # sync | multi_async (several env workers)
    num_workers: int = 2  # env workers for multi_async
    bf16: bool = False  # bf16 autocast for world-model and actor-critic updates
    device: str = "auto"  # networks and updates: auto (cuda if available, else cpu) | cpu | cuda:N
    resume: str | None = None  # a run directory to continue
    max_updates: int | None = None  # stop after this many gradient steps (smoke runs)
    progress: bool = True  # tqdm progress bar
    world_model: WorldModelConfig = field(default_factory=WorldModelConfig)
    linn: LinnConfig = field(default_factory=LinnConfig)
    feedback: FeedbackConfig = field(default_factory=FeedbackConfig)
    actor_critic: ActorCriticConfig = field(default_factory=ActorCriticConfig)
    planner: PlannerConfig = field(default_factory=PlannerConfig)


def hydra_output_dir(resume: str | None, fresh: str, time: str) -> str:
    """Hydra's output dir: ``fresh`` for a new run, ``<resume>/resumes/<time>`` for a resume.

    A resume trains into the run it continues; its Hydra record (``.hydra/``, the job log) is
    kept inside that run, not in a stray new run dir.
    """
    if not resume:
        return fresh
    checkpoint = Path(resume) / "checkpoints" / "last.pt"
    if not checkpoint.is_file():  # refused before Hydra makes the dir and its job log
        hint = " (resume= takes the run dir, not the file)" if Path(resume).is_file() else ""
        raise FileNotFoundError(f"resume: no {checkpoint}{hint}.")
    return f"{resume}/resumes/{time}"


def register_configs() -> None:
    """Register the schema (the YAML presets are type-checked against it) and the run-dir rule."""
    ConfigStore.instance().store(name="train_schema", node=TrainConfig)
    OmegaConf.register_new_resolver("dmwm_output_dir", hydra_output_dir, replace=True)
