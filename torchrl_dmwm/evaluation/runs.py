"""Training run directories: finding, loading and evaluating them (results cached on disk).

A run directory, as the example script writes it::

    RUN_DIR/
      config.yaml          # resolved config: algo, env, obs, seed, imagination_horizon,
                           # linn.depth, ...
      summary.json         # algo, env, obs, seed, imagination_horizon, linn_depth, final_return,
                           # best_return, env_steps, episodes, wall_time_s, consistency_by_horizon,
                           # eval_history: [{env_steps, episodes, return_mean, return_std}, ...]
      checkpoints/last.pt  # {"agent": DMWMAgent.checkpoint(), "env": {name, from_pixels,
                           #  action_repeat, image_size, max_episode_steps}, ...}
      checkpoints/best.pt  # the agent at the best evaluation: {"agent", "env", "config",
                           #  "counters", "eval": {env_steps, episodes, return_mean, return_std}}

:func:`evaluate_run` adds ``evaluation.json`` and ``evaluation_heatmap.npy`` beside them.
"""

from __future__ import annotations

import inspect
import json
import os
import time
import warnings
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch
from torchrl.envs.utils import ExplorationType

from torchrl_dmwm.agent import read_checkpoint
from torchrl_dmwm.atomic_files import atomic_open, write_text_atomic
from torchrl_dmwm.evaluation.episodes import collect_episodes, episode_returns
from torchrl_dmwm.evaluation.metrics import (
    DEFAULT_HORIZONS,
    consistency_per_episode,
    global_chain_diagnostic,
    logic_discrimination,
    logic_heatmap,
    open_loop_error,
    posterior_transitions,
    regulariser_satisfaction,
    sorted_horizons,
)

if TYPE_CHECKING:
    from torchrl.envs import EnvBase

    from torchrl_dmwm.agent import DMWMAgent

__all__ = [
    "BEST_CHECKPOINT_FILE",
    "CHECKPOINT_FILE",
    "EVALUATION_FILE",
    "HEATMAP_FILE",
    "HELD_OUT_SEED_OFFSET",
    "evaluate_run",
    "find_runs",
    "load_evaluation",
    "load_run",
    "checkpoint_env",
    "checkpoint_planner",
    "play_checkpoint",
    "run_fields",
]

CHECKPOINT_FILE = Path("checkpoints") / "last.pt"
BEST_CHECKPOINT_FILE = Path("checkpoints") / "best.pt"
EVALUATION_FILE = "evaluation.json"
HEATMAP_FILE = "evaluation_heatmap.npy"
#: The evaluation env is seeded with ``config seed + HELD_OUT_SEED_OFFSET`` unless told otherwise.
HELD_OUT_SEED_OFFSET = 10_000
EVALUATION_VERSION = 4  # 4: dmwm_gd runs act with their planner


# ---------------------------------------------------------------------------- discovery, loading
def is_run_dir(path: str | Path) -> bool:
    """Whether ``path`` is a run directory (holds ``summary.json`` or ``checkpoints/last.pt``)."""
    path = Path(path)
    return path.is_dir() and (
        (path / "summary.json").is_file() or (path / CHECKPOINT_FILE).is_file()
    )


def find_runs(paths: str | Path | Iterable[str | Path]) -> list[Path]:
    """Run directories among ``paths``, searching directories that are not runs recursively.

    So ``multirun/*/*`` works whether Hydra's sweep layout puts the runs one or two levels down;
    a run killed before it finished (``checkpoints/last.pt``, no ``summary.json``) is found too.
    Files (e.g. Hydra's ``multirun.yaml``) are skipped, a path that does not exist is warned
    about; duplicates are removed, order is kept. One path may be given alone.
    """
    if isinstance(paths, (str, os.PathLike)):
        paths = [paths]
    found: list[Path] = []
    for path in map(Path, paths):
        if is_run_dir(path):
            found.append(path)
        elif path.is_dir():
            checkpoints = (p for p in path.rglob("last.pt") if p.parent.name == "checkpoints")
            runs = {p.parent for p in path.rglob("summary.json")} | {
                p.parent.parent for p in checkpoints
            }
            found.extend(sorted(p for p in runs if ".hydra" not in p.parts and is_run_dir(p)))
        elif not path.exists():
            warnings.warn(f"find_runs: {path} does not exist; skipped.", stacklevel=2)
    unique, seen = [], set()
    for path in found:
        key = path.resolve()
        if key not in seen:
            seen.add(key)
            unique.append(path)
    return unique


def _load_config(path: Path) -> dict:
    if not path.is_file():
        return {}
    try:
        from omegaconf import OmegaConf

        config = OmegaConf.to_container(OmegaConf.load(path), resolve=True)
    except ImportError:  # pragma: no cover - omegaconf ships with the examples extra
        import yaml

        config = yaml.safe_load(path.read_text())
    return config or {}


def load_run(run_dir: str | Path) -> dict:
    """``{"dir", "config", "summary", "evaluation", "heatmap"}`` of a run directory.

    Missing files give empty dicts (``evaluation`` / ``heatmap``: ``None``).
    """
    run_dir = Path(run_dir)
    summary_path = run_dir / "summary.json"
    summary = json.loads(summary_path.read_text()) if summary_path.is_file() else {}
    evaluation, heatmap = load_evaluation(run_dir)
    return {
        "dir": run_dir,
        "config": _load_config(run_dir / "config.yaml"),
        "summary": summary,
        "evaluation": evaluation,
        "heatmap": heatmap,
    }


def load_evaluation(run_dir: str | Path) -> tuple[dict | None, np.ndarray | None]:
    """The cached ``evaluation.json`` and heatmap of a run, or ``(None, None)``."""
    run_dir = Path(run_dir)
    path = run_dir / EVALUATION_FILE
    if not path.is_file():
        return None, None
    evaluation = json.loads(path.read_text())
    heatmap_path, heatmap = run_dir / HEATMAP_FILE, None
    if evaluation.get("heatmap_file") is not None and heatmap_path.is_file():
        try:
            heatmap = np.load(heatmap_path)
        except (ValueError, OSError, EOFError) as error:  # damaged: recomputed on evaluation
            warnings.warn(
                f"{heatmap_path} is unreadable ({error}); it counts as missing.", stacklevel=2
            )
    return evaluation, heatmap


def run_fields(run: dict) -> dict:
    """The fields runs are grouped by: algo, env, obs, seed, imagination_horizon, linn_depth.

    Read from ``summary.json`` first, then ``config.yaml`` (``linn.depth``), else ``None``.
    """
    summary, config = run.get("summary") or {}, run.get("config") or {}
    linn = config.get("linn") or {}
    fields = {}
    for name in ("algo", "env", "obs", "seed", "imagination_horizon"):
        fields[name] = summary.get(name, config.get(name))
    fields["linn_depth"] = summary.get("linn_depth", linn.get("depth"))
    return fields


# ---------------------------------------------------------------------------- evaluation
def _env_kwargs(env_info: dict) -> dict:
    from torchrl_dmwm.envs import make_env

    accepted = set(inspect.signature(make_env).parameters) - {"name", "seed", "device"}
    return {k: v for k, v in env_info.items() if k in accepted and v is not None}


def _stamp(path: Path) -> dict:
    stat = path.stat()
    return {"size": stat.st_size, "mtime_ns": stat.st_mtime_ns}


def checkpoint_env(checkpoint: dict, seed: int):
    """The env a checkpoint was trained on (its name and options), seeded with ``seed``."""
    from torchrl_dmwm.envs import make_env

    env_info = dict(checkpoint["env"])
    return make_env(env_info["name"], seed=seed, **_env_kwargs(env_info))


def play_checkpoint(
    checkpoint: dict,
    n_episodes: int,
    seed: int,
    *,
    acting: Callable[[DMWMAgent, EnvBase], torch.nn.Module] | None = None,
    exploration_noise: float | None = None,
    sample_posterior: bool | None = None,
):
    """Rebuild a checkpoint's agent and env and play episodes with it.

    The episodes are deterministic with the actor (posterior mean, actor mean, no noise) unless
    ``exploration_noise`` is given; a planner given as ``acting`` still draws its candidates from
    torch's global generator.

    Args:
        checkpoint: a loaded ``checkpoints/last.pt`` of the training script.
        n_episodes: episodes to play.
        seed: seed of the env (:func:`~torchrl_dmwm.envs.make_env`, the checkpoint's options).

    Keyword Args:
        acting: ``acting(agent, env) -> module`` that picks the action from the posterior
            ``"state"`` / ``"belief"`` in place of the actor, e.g. a
            :class:`~torchrl_dmwm.GradMPCPlanner` over the agent's world model (DMWM-GD).
        exploration_noise: play the exploration policy of training collection instead
            (posterior and actor samples from torch's global generator, plus Gaussian noise of
            this std; 0 keeps the samples alone).
        sample_posterior: with ``exploration_noise``, act from a posterior sample (``True``) or
            its mean (``False``); ``None`` (default) as the run collected (its
            ``sample_posterior``, ``True`` for runs of versions without it).

    Returns:
        ``(agent, episodes)``: the :class:`DMWMAgent` in eval mode and the ``[E, T]`` episodes
        of :func:`~torchrl_dmwm.evaluation.episodes.collect_episodes`.
    """
    from torchrl_dmwm.agent import DMWMAgent
    from torchrl_dmwm.modules.policy import make_policy

    agent = DMWMAgent.from_checkpoint(checkpoint["agent"])
    agent.eval()
    env = checkpoint_env(checkpoint, seed)
    try:
        picker = agent.actor if acting is None else acting(agent, env)
        if exploration_noise is None:
            noise, exploration = 0.0, ExplorationType.DETERMINISTIC
        else:
            noise, exploration = exploration_noise, ExplorationType.RANDOM
        if sample_posterior is None:
            sample_posterior = checkpoint.get("config", {}).get("sample_posterior", True)
        policy = make_policy(
            agent.world_model,
            picker,
            agent.action_spec,
            exploration_noise=noise,
            sample_posterior=sample_posterior,
        )
        return agent, collect_episodes(env, policy, n_episodes, exploration=exploration)
    finally:
        env.close()


def checkpoint_planner(
    checkpoint: dict,
) -> Callable[[DMWMAgent, EnvBase], torch.nn.Module] | None:
    """How a ``algo=dmwm_gd`` run acts (Algorithm 2); ``None`` for a run that acts by its actor.

    Returns ``acting(agent, env)`` for :func:`play_checkpoint`: a
    :class:`~torchrl_dmwm.GradMPCPlanner` over the agent's world model with the run's
    ``planner`` settings (its return bootstrapped with the value where ``value_bootstrap``) and
    its discount ``actor_critic.gamma``, as the training script's evaluation acts. Entries that
    a checkpoint of an earlier version lacks take the planner's defaults.
    """
    config = checkpoint.get("config", {})
    if config.get("algo") != "dmwm_gd":
        return None
    from torchrl_dmwm.planners import GradMPCPlanner

    planner, gamma = config.get("planner", {}), config.get("actor_critic", {}).get("gamma")

    def acting(agent: DMWMAgent, env: EnvBase) -> GradMPCPlanner:
        return GradMPCPlanner.from_config(
            planner, agent.world_model, env, value=agent.value, gamma=gamma
        )

    return acting


def evaluate_run(
    run_dir: str | Path,
    *,
    n_episodes: int = 10,
    horizons: Sequence[int] = DEFAULT_HORIZONS,
    starts_per_episode: int = 10,
    context: int = 5,
    open_loop_horizon: int = 50,
    seed: int | None = None,
    force: bool = False,
) -> dict:
    """Evaluate a run's last checkpoint on held-out episodes; cache the results in the run dir.

    Loads ``checkpoints/last.pt``, rebuilds the agent (:meth:`DMWMAgent.from_checkpoint`) and
    the env (:func:`~torchrl_dmwm.envs.make_env` with the checkpoint's ``env`` entries, seeded
    with ``seed``, default ``config seed + HELD_OUT_SEED_OFFSET``), collects ``n_episodes``
    deterministic episodes and computes :func:`consistency_per_episode`,
    :func:`open_loop_error` (its horizon clipped to the episode length minus ``context``),
    :func:`regulariser_satisfaction`, :func:`global_chain_diagnostic` on the posterior
    features, and :func:`logic_heatmap`. A ``algo=dmwm_gd`` run acts with its planner
    (:func:`checkpoint_planner`). Torch is seeded with ``seed`` for the evaluation's draws (the
    planner's candidates among them); the caller's global generator is left as it was. Results
    go to ``RUN_DIR/evaluation.json`` and ``RUN_DIR/evaluation_heatmap.npy``; a later call
    with the same arguments and an unchanged checkpoint reads them back instead of recomputing
    (``force=True`` recomputes).

    Args:
        run_dir: the run directory.

    Keyword Args:
        n_episodes: held-out episodes (the paper uses 100).
        horizons: imagination horizons of the consistency table.
        starts_per_episode: imagination starts per episode.
        context: filtered steps before the open-loop prediction.
        open_loop_horizon: open-loop prediction steps.
        seed: seed of the evaluation env.
        force: recompute even if a matching cache exists.

    Returns:
        The ``evaluation.json`` dict, plus ``"heatmap"``: the ``[α, α]`` numpy array (or
        ``None`` for a depth-0 LINN).

    Raises:
        FileNotFoundError: if the run has no ``checkpoints/last.pt``.
    """
    run_dir = Path(run_dir)
    checkpoint_path = run_dir / CHECKPOINT_FILE
    if not checkpoint_path.is_file():
        raise FileNotFoundError(f"{run_dir} has no {CHECKPOINT_FILE}.")
    run = load_run(run_dir)
    fields = run_fields(run)
    if seed is None:
        seed = int(fields["seed"] or 0) + HELD_OUT_SEED_OFFSET
    params = {
        "n_episodes": int(n_episodes),
        "horizons": sorted_horizons(horizons),
        "starts_per_episode": int(starts_per_episode),
        "context": int(context),
        "open_loop_horizon": int(open_loop_horizon),
        "seed": int(seed),
    }
    stamp = _stamp(checkpoint_path)
    cached = run["evaluation"]
    if (
        not force
        and cached is not None
        and cached.get("version") == EVALUATION_VERSION
        and cached.get("params") == params
        and cached.get("checkpoint") == stamp
        and (cached.get("heatmap_file") is None or run["heatmap"] is not None)
    ):
        return {**cached, "heatmap": run["heatmap"]}

    start_time = time.perf_counter()
    checkpoint = read_checkpoint(checkpoint_path)
    planner = checkpoint_planner(checkpoint)
    # every draw (a planner's candidates, the metrics) from the seed; the caller's RNG is kept
    # (the agent plays on the CPU: torch.manual_seed would reseed every GPU generator as well)
    with torch.random.fork_rng(devices=[]):
        torch.default_generator.manual_seed(seed)
        agent, episodes = play_checkpoint(checkpoint, n_episodes, seed, acting=planner)
        env_info = dict(checkpoint["env"])

        returns = episode_returns(episodes)
        lengths = episodes.get("mask").sum(-1)
        consistency = consistency_per_episode(
            agent, episodes, params["horizons"], starts_per_episode=starts_per_episode, seed=seed
        )
        result: dict = {
            "version": EVALUATION_VERSION,
            "params": params,
            "checkpoint": stamp,
            **fields,
            "acting": "actor" if planner is None else "planner",
            "env_info": env_info,
            "returns": {
                "mean": float(returns.mean()),
                "std": float(returns.std(unbiased=False)),
                "per_episode": returns.tolist(),
            },
            "episode_length": {"min": int(lengths.min()), "max": int(lengths.max())},
            "consistency_by_horizon": {
                str(h): {
                    "mean": float(v.mean()),
                    "std": float(v.std(unbiased=False)),
                    "per_episode": v.tolist(),
                }
                for h, v in consistency.items()
            },
        }
        horizon = min(int(open_loop_horizon), int(lengths.max()) - int(context))
        if horizon >= 1:
            error = open_loop_error(agent.world_model, episodes, context=context, horizon=horizon)
            result["open_loop"] = {
                k: (v.tolist() if isinstance(v, torch.Tensor) else v) for k, v in error.items()
            }
        else:
            result["open_loop"] = None
        # LINN's laws and discrimination on posterior transitions, which need 2-step episodes
        result["regularisers"] = result["global_chain"] = None
        if int(lengths.min()) >= 2:
            features, actions = posterior_transitions(agent.world_model, episodes)
            result["regularisers"] = regulariser_satisfaction(agent.linn, features, actions)
            result["global_chain"] = global_chain_diagnostic(agent.linn, features, actions)
            window = min(agent.linn.depth + 2, features.shape[1])
            if features.shape[0] * (features.shape[1] - window + 1) >= 2:
                result["logic_discrimination"] = logic_discrimination(
                    agent.linn, features, actions, window=window, seed=seed
                )
        heatmap = None
        if agent.linn.depth >= 1:
            heatmap = logic_heatmap(agent, episodes, seed=seed).numpy()
            result["heatmap_file"] = HEATMAP_FILE
            result["heatmap_source"] = "imagination"
    result["wall_time_s"] = time.perf_counter() - start_time
    # the heatmap, then the json that names it: an interrupted write keeps the old pair's json
    if heatmap is not None:
        with atomic_open(run_dir / HEATMAP_FILE, "wb") as file:
            np.save(file, heatmap)
    write_text_atomic(run_dir / EVALUATION_FILE, json.dumps(result, indent=2))
    if heatmap is None:
        (run_dir / HEATMAP_FILE).unlink(missing_ok=True)
    return {**result, "heatmap": heatmap}
