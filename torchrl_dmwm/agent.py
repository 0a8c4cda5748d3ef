"""DMWMAgent: the networks of one DMWM (or Dreamer baseline) agent, rebuildable from a checkpoint.

A training run owns a world model, a LINN, an actor and a value network. ``DMWMAgent`` keeps them
together with the keyword arguments that built them, so a checkpoint written by the example
script can be turned back into working modules by any tool (evaluation, report, a user's
notebook) without the script's configuration system.
"""

from __future__ import annotations

import copy
import math
import zipfile
from pathlib import Path

import torch
from torch import nn
from torchrl.data import Bounded
from torchrl.envs import EnvBase

from torchrl_dmwm.modules.actor_critic import make_actor, make_value
from torchrl_dmwm.modules.logic import LINN
from torchrl_dmwm.modules.world_model import DMWMWorldModel, env_observation

CHECKPOINT_VERSION = 1


def read_checkpoint(path: str | Path) -> dict:
    """Load a checkpoint file (``torch.save`` of a dict) onto the CPU, or say why it is not one.

    Raises:
        FileNotFoundError: no such file; for a directory, the run's ``checkpoints/last.pt`` is
            suggested.
        ValueError: the file is not a readable ``torch.save`` file, or holds no dict.
    """
    path = Path(path)
    if path.is_dir():
        raise FileNotFoundError(
            f"{path} is a directory, not a checkpoint file; a run's is {path}/checkpoints/last.pt."
        )
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint file {path}.")
    try:
        # torch.load does not check the CRC-32 that torch.save's zip records for each tensor:
        # without this, flipped bytes (a damaged copy) would load as other weights
        if zipfile.is_zipfile(path):
            with zipfile.ZipFile(path) as archive:
                damaged = archive.testzip()
            if damaged is not None:
                raise ValueError(f"its entry {damaged} fails its CRC-32 check")
        content = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as error:
        raise ValueError(
            f"{path} is not a readable checkpoint (damaged, truncated, or not written by "
            f"torch.save): {type(error).__name__}: {error}"
        ) from error
    if not isinstance(content, dict):
        raise ValueError(f"{path} holds a {type(content).__name__}, not a checkpoint dict.")
    return content


class DMWMAgent(nn.Module):
    """World model, LINN, actor and value network, with the arguments that built them.

    Args:
        obs_shape: observation shape (``(3, 64, 64)`` or ``(obs_dim,)``).
        action_low: lower bounds of the action spec (a list, one per action dim).
        action_high: upper bounds of the action spec.

    Keyword Args:
        world_model: keyword arguments of :class:`DMWMWorldModel`.
        linn: keyword arguments of :class:`LINN`.
        actor: keyword arguments of :func:`make_actor` (sizes only).
        value: keyword arguments of :func:`make_value` (sizes only).
    """

    def __init__(
        self,
        obs_shape,
        action_low,
        action_high,
        *,
        world_model: dict | None = None,
        linn: dict | None = None,
        actor: dict | None = None,
        value: dict | None = None,
    ):
        super().__init__()
        obs_shape = [int(s) for s in obs_shape]
        action_low = [float(x) for x in torch.as_tensor(action_low).flatten()]
        action_high = [float(x) for x in torch.as_tensor(action_high).flatten()]
        if len(action_low) != len(action_high) or not action_low:
            raise ValueError(
                f"action_low and action_high must have the same length >= 1, got "
                f"{len(action_low)} and {len(action_high)}."
            )
        if not all(math.isfinite(x) for x in action_low + action_high) or any(
            lo >= hi for lo, hi in zip(action_low, action_high, strict=True)
        ):
            raise ValueError(
                f"the action bounds must be finite with low < high, got low {action_low}, "
                f"high {action_high}."
            )
        self.init_kwargs = copy.deepcopy(
            {
                "obs_shape": obs_shape,
                "action_low": action_low,
                "action_high": action_high,
                "world_model": dict(world_model or {}),
                "linn": dict(linn or {}),
                "actor": dict(actor or {}),
                "value": dict(value or {}),
            }
        )
        action_dim = len(action_low)
        self.action_spec = Bounded(
            torch.tensor(action_low), torch.tensor(action_high), (action_dim,)
        )
        self.world_model = DMWMWorldModel(obs_shape, action_dim, **self.init_kwargs["world_model"])
        sizes = {"state_dim": self.world_model.state_dim, "belief_dim": self.world_model.belief_dim}
        self.linn = LINN(self.world_model.feature_dim, action_dim, **self.init_kwargs["linn"])
        self.actor = make_actor(self.action_spec, **sizes, **self.init_kwargs["actor"])
        self.value = make_value(**sizes, **self.init_kwargs["value"])

    @classmethod
    def from_env(cls, env: EnvBase, **kwargs) -> DMWMAgent:
        """Build an agent whose observation and action sizes are read from ``env``'s specs."""
        _, obs_shape = env_observation(env, (kwargs.get("world_model") or {}).get("obs_key"))
        spec = env.action_spec
        if not isinstance(spec, Bounded):
            raise TypeError(f"DMWM needs a bounded continuous action spec, got {type(spec)}.")
        low = spec.space.low.reshape(-1, spec.shape[-1])[0]
        high = spec.space.high.reshape(-1, spec.shape[-1])[0]
        return cls(obs_shape, low, high, **kwargs)

    def checkpoint(self) -> dict:
        """Constructor arguments and weights, as a plain dict for ``torch.save``."""
        return {
            "version": CHECKPOINT_VERSION,
            "init_kwargs": copy.deepcopy(self.init_kwargs),
            "state_dict": self.state_dict(),
        }

    @classmethod
    def from_checkpoint(cls, checkpoint: dict | str | Path) -> DMWMAgent:
        """Rebuild an agent from :meth:`checkpoint`'s dict or a file holding it.

        The file (or the dict loaded from it) is ``torch.save(agent.checkpoint(), path)`` or the
        training script's ``checkpoints/last.pt`` or ``best.pt`` (the agent under key ``"agent"``).

        Raises:
            FileNotFoundError: no such file (see :func:`read_checkpoint`).
            ValueError: if the checkpoint was written by an incompatible version, or the file
                is no checkpoint or holds no agent.
        """
        source = "the checkpoint dict"
        if not isinstance(checkpoint, dict):
            source = checkpoint
            checkpoint = read_checkpoint(source)
        checkpoint = checkpoint.get("agent", checkpoint)
        if not isinstance(checkpoint, dict):
            raise ValueError(f"{source} holds no DMWMAgent checkpoint.")
        if "init_kwargs" not in checkpoint:
            raise ValueError(f"{source} holds no DMWMAgent checkpoint.")
        if checkpoint.get("version") != CHECKPOINT_VERSION:
            raise ValueError(
                f"agent checkpoint version {checkpoint.get('version')!r} is not supported "
                f"(expected {CHECKPOINT_VERSION})."
            )
        kwargs = copy.deepcopy(checkpoint["init_kwargs"])
        agent = cls(
            kwargs.pop("obs_shape"), kwargs.pop("action_low"), kwargs.pop("action_high"), **kwargs
        )
        agent.load_state_dict(checkpoint["state_dict"])
        return agent
