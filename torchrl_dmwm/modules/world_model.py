"""DMWMWorldModel: System 1 of DMWM as a TorchRL world model (paper §2.1, Eq. 1–2, Table 3).

Encoder → RSSM posterior rollout → decoder, plus reward (and optional continuation) heads, on a
``[..., T]`` replay slice with TorchRL's Dreamer keys. It subclasses TorchRL's
``WorldModelWrapper`` with the same two-part layout as TorchRL's Dreamer world model
(``[0]`` = transition model ending with the decoder, ``[1]`` = reward model), so TorchRL's
``DreamerModelLoss`` runs on it once its keys point at the model's targets:
``loss.set_keys(pixels=f"{obs_key}_target", reco_pixels=f"reco_{obs_key}")`` (its defaults
compare the raw uint8 pixels with the decoder's [-0.5, 0.5] output). It also writes
``("next", "features") = cat(belief, state)``, the input of System 2 (LINN).
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.data import Unbounded
from torchrl.envs import EnvBase
from torchrl.modules import MLP, RSSMPosterior, RSSMPrior, WorldModelWrapper

from torchrl_dmwm.modules.observation import (
    PixelDecoder,
    PixelEncoder,
    VectorDecoder,
    VectorEncoder,
)
from torchrl_dmwm.modules.rssm import RSSMPosteriorRollout, RSSMPriorStep


class _Concat(nn.Module):
    def forward(self, *tensors: torch.Tensor) -> torch.Tensor:
        return torch.cat(tensors, -1)


def env_observation(env: EnvBase, obs_key=None) -> tuple:
    """``(obs_key, per-step shape)`` of the observation a world model of ``env`` reads.

    ``obs_key=None`` takes ``"pixels"`` if the env has it, else ``"observation"``.

    Raises:
        KeyError: the env has no such observation.
    """
    observation_spec = env.observation_spec
    if obs_key is None:
        obs_key = "pixels" if "pixels" in observation_spec.keys() else "observation"
    if obs_key not in observation_spec.keys():
        raise KeyError(
            f"the env has no observation {obs_key!r}; it has {list(observation_spec.keys())}."
        )
    return obs_key, observation_spec[obs_key].shape[len(env.batch_size) :]


class DMWMWorldModel(WorldModelWrapper):
    """RSSM-S1 world model with TorchRL's Dreamer keys.

    Reads ``"action"``, ``("next", obs_key)`` (``uint8`` ``[3, H, W]`` pixels or a float vector)
    and optionally ``"is_init"``; writes ``("next", "encoded_latents")``, the prior and posterior
    ``("next", "prior_mean" | "prior_std" | "posterior_mean" | "posterior_std")``,
    ``("next", "state" | "belief" | "features")``, the reconstruction
    ``("next", "reco_<obs_key>")``, its target ``("next", "<obs_key>_target")``
    (bit-depth-preprocessed pixels, or the vector itself), the predicted
    ``("next", "reward")`` and, with ``continuation=True``, ``("next", "continue_logits")``.
    Like TorchRL's Dreamer world model it overwrites ``("next", "reward")``; losses call it on
    a shallow copy holding the true reward elsewhere.

    Args:
        obs_shape: observation shape, ``(3, 64, 64)`` for pixels or ``(obs_dim,)``.
        action_dim: size of the (continuous) action vector.

    Keyword Args:
        belief_dim: GRU belief size (Table 3: 200); must equal ``hidden_dim`` (TorchRL's
            ``RSSMPrior`` assumes it).
        state_dim: stochastic state size (Table 3: 30).
        hidden_dim: width of the RSSM, encoder, decoder and head MLPs (Table 3: 200).
        embedding_dim: observation embedding size (Table 3: 1024; for pixels it must be
            ``32 * cnn_channels``).
        cnn_channels: first conv width of the pixel encoder / last of the decoder.
        min_std: lower bound of the prior / posterior std.
        bit_depth: pixel bit depth (PlaNet: 5).
        continuation: add a continuation (discount) head for terminating tasks.
        start: ``"zeros"`` or ``"stored"``, see :class:`RSSMPosteriorRollout`.
        obs_key: observation key; defaults to ``"pixels"`` for images, ``"observation"`` else.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> wm = DMWMWorldModel((5,), 1, belief_dim=16, state_dim=4, hidden_dim=16,
        ...                     embedding_dim=16)
        >>> td = TensorDict({"action": torch.zeros(2, 8, 1),
        ...                  ("next", "observation"): torch.randn(2, 8, 5)}, [2, 8])
        >>> wm(td)["next", "features"].shape
        torch.Size([2, 8, 20])
    """

    def __init__(
        self,
        obs_shape,
        action_dim: int,
        *,
        belief_dim: int = 200,
        state_dim: int = 30,
        hidden_dim: int = 200,
        embedding_dim: int = 1024,
        cnn_channels: int = 32,
        min_std: float = 0.1,
        bit_depth: int = 5,
        continuation: bool = False,
        start: str = "zeros",
        obs_key: str | None = None,
    ):
        obs_shape = torch.Size(obs_shape)
        if len(obs_shape) not in (1, 3) or min(obs_shape, default=0) < 1:
            raise ValueError(f"obs_shape must be (obs_dim,) or (C, H, W), got {tuple(obs_shape)}.")
        sizes = dict(action_dim=action_dim, belief_dim=belief_dim, state_dim=state_dim)
        sizes.update(hidden_dim=hidden_dim, embedding_dim=embedding_dim, cnn_channels=cnn_channels)
        if bad := [f"{name}={value}" for name, value in sizes.items() if value < 1]:
            raise ValueError(f"{', '.join(bad)}: the sizes must be >= 1.")
        if not 1 <= bit_depth <= 8:
            raise ValueError(
                f"bit_depth must be in [1, 8] (bits kept of uint8 pixels), got {bit_depth}."
            )
        if not min_std >= 0:
            raise ValueError(f"min_std must be >= 0, got {min_std}.")
        if belief_dim != hidden_dim:
            # TorchRL's RSSMPrior maps the belief with Linear(hidden_dim, ...): the two must match.
            raise ValueError(
                f"belief_dim ({belief_dim}) must equal hidden_dim ({hidden_dim}): TorchRL's "
                "RSSMPrior feeds the belief to a Linear(hidden_dim, ...) layer."
            )
        pixels = len(obs_shape) == 3
        if pixels and embedding_dim != 32 * cnn_channels:
            raise ValueError(
                f"the pixel encoder's embedding is 32 * cnn_channels = {32 * cnn_channels}, "
                f"but embedding_dim={embedding_dim}; change one of them."
            )
        if pixels and tuple(obs_shape[:2]) == (64, 64) and obs_shape[2] in (1, 3):
            raise ValueError(
                f"the pixel observation has shape {tuple(obs_shape)}, channels last: the conv "
                f"encoder/decoder needs [C, 64, 64] (TorchRL's ToTensorImage transform permutes "
                f"them)."
            )
        if pixels and tuple(obs_shape[1:]) != (64, 64):
            raise ValueError(
                f"the Dreamer-v1 conv encoder/decoder needs 64x64 images, got {tuple(obs_shape)}."
            )
        obs_key = obs_key or ("pixels" if pixels else "observation")
        latent_dim = belief_dim + state_dim
        if pixels:
            encoder = PixelEncoder(
                bit_depth=bit_depth, channels=cnn_channels, in_channels=obs_shape[0]
            )
            decoder = PixelDecoder(
                latent_dim=latent_dim, channels=cnn_channels, out_channels=obs_shape[0]
            )
        else:
            encoder = VectorEncoder(
                obs_shape[0], embedding_dim=embedding_dim, hidden_dim=hidden_dim
            )
            decoder = VectorDecoder(obs_shape[0], latent_dim=latent_dim, hidden_dim=hidden_dim)
        prior = RSSMPrior(
            action_spec=Unbounded((action_dim,)),
            hidden_dim=hidden_dim,
            rnn_hidden_dim=belief_dim,
            state_dim=state_dim,
            scale_lb=min_std,
            action_dim=action_dim,
        )
        posterior = RSSMPosterior(
            hidden_dim=hidden_dim,
            state_dim=state_dim,
            scale_lb=min_std,
            rnn_hidden_dim=belief_dim,
            obs_embed_dim=embedding_dim,
        )
        reward_net = MLP(
            in_features=latent_dim,
            out_features=1,
            depth=2,
            num_cells=hidden_dim,
            activation_class=nn.ELU,
        )
        latent_keys = [("next", "state"), ("next", "belief")]
        heads = [TensorDictModule(reward_net, in_keys=latent_keys, out_keys=[("next", "reward")])]
        continue_net = None
        if continuation:
            continue_net = MLP(
                in_features=latent_dim,
                out_features=1,
                depth=2,
                num_cells=hidden_dim,
                activation_class=nn.ELU,
            )
            heads.append(
                TensorDictModule(
                    continue_net, in_keys=latent_keys, out_keys=[("next", "continue_logits")]
                )
            )
        transition_model = TensorDictSequential(
            TensorDictModule(
                encoder,
                in_keys=[("next", obs_key)],
                out_keys=[("next", "encoded_latents"), ("next", f"{obs_key}_target")],
            ),
            RSSMPosteriorRollout(prior, posterior, start=start),
            TensorDictModule(
                _Concat(),
                in_keys=[("next", "belief"), ("next", "state")],
                out_keys=[("next", "features")],
            ),
            TensorDictModule(decoder, in_keys=latent_keys, out_keys=[("next", f"reco_{obs_key}")]),
        )
        super().__init__(transition_model, TensorDictSequential(*heads))
        self.obs_shape = obs_shape
        self.obs_key = obs_key
        self.action_dim = action_dim
        self.belief_dim = belief_dim
        self.state_dim = state_dim
        self.from_pixels = pixels
        self.bit_depth = bit_depth
        self.encoder = encoder
        self.prior = prior
        self.posterior = posterior
        self.decoder = decoder
        self.reward_net = reward_net
        self.continue_net = continue_net

    @classmethod
    def from_env(cls, env: EnvBase, **kwargs) -> DMWMWorldModel:
        """Build a world model whose observation and action sizes are read from ``env``'s specs.

        Uses ``"pixels"`` if the env has it, else ``"observation"``; other keyword arguments are
        passed to the constructor.
        """
        obs_key, obs_shape = env_observation(env, kwargs.pop("obs_key", None))
        action_dim = env.action_spec.shape[-1]
        return cls(obs_shape, action_dim, obs_key=obs_key, **kwargs)

    @property
    def feature_dim(self) -> int:
        """Size of ``features = cat(belief, state)`` (LINN's input)."""
        return self.belief_dim + self.state_dim

    def transition_parameters(self):
        """Parameters of the transition model (prior MLPs and GRU), the target of Eq. 15."""
        return self.prior.parameters()

    def forward(self, tensordict: TensorDictBase, **kwargs) -> TensorDictBase:
        """Check the batch, then encode, filter, decode and predict rewards in place."""
        self.check_input(tensordict)
        return super().forward(tensordict, **kwargs)

    def check_input(self, tensordict: TensorDictBase) -> None:
        """Check a ``[..., T]`` input: ``action`` and ``("next", obs_key)``, shapes, dtypes.

        Raises:
            KeyError: an entry is missing.
            ValueError: a per-step shape differs from the model's, or there is no time dim.
            TypeError: an entry's dtype is not the model's parameters'.
        """
        name = type(self).__name__
        obs_key = ("next", self.obs_key)
        for key in ("action", obs_key):
            if tensordict.get(key, None) is None:
                raise KeyError(f"{name}: the input TensorDict has no entry {key!r}.")
        if tensordict.ndim < 1:
            raise ValueError(f"{name}: expected a [..., T] batch with a time dimension, got [].")
        obs = tensordict.get(obs_key)
        if obs.shape[tensordict.ndim :] != self.obs_shape:
            raise ValueError(
                f"{name}: {obs_key!r} has shape {tuple(obs.shape[tensordict.ndim :])} per step, "
                f"expected {tuple(self.obs_shape)}."
            )
        action = tensordict.get("action")
        if action.shape[tensordict.ndim :] != (self.action_dim,):
            raise ValueError(
                f"{name}: 'action' has shape {tuple(action.shape[tensordict.ndim :])} per step, "
                f"expected ({self.action_dim},)."
            )
        dtype = self.reward_net[0].weight.dtype
        entries = {"action": action} if self.from_pixels else {"action": action, obs_key: obs}
        for key, value in entries.items():
            if value.dtype != dtype:
                raise TypeError(
                    f"{name}: {key!r} is {value.dtype}, the model's parameters {dtype} (a gym env "
                    f"with float64 observations needs TorchRL's DoubleToFloat transform)."
                )

    def prior_step(self, *, out_prefix: tuple = (), sample: bool = True) -> RSSMPriorStep:
        """The prior-only transition sharing this model's parameters."""
        return RSSMPriorStep(self.prior, out_prefix=out_prefix, sample=sample)

    def reward_module(self, *, prefix: tuple = ()) -> TensorDictModule:
        """Reward head reading ``state`` / ``belief`` under ``prefix`` and writing ``reward``."""
        return TensorDictModule(
            self.reward_net,
            in_keys=[prefix + ("state",), prefix + ("belief",)],
            out_keys=[prefix + ("reward",)],
        )

    def continuation_module(self, *, prefix: tuple = ()) -> TensorDictModule | None:
        """Continuation head (logits) under ``prefix``, or ``None`` without one."""
        if self.continue_net is None:
            return None
        return TensorDictModule(
            self.continue_net,
            in_keys=[prefix + ("state",), prefix + ("belief",)],
            out_keys=[prefix + ("continue_logits",)],
        )

    def decoder_module(self, *, prefix: tuple = ()) -> TensorDictModule:
        """Observation decoder reading ``state`` / ``belief`` under ``prefix``."""
        return TensorDictModule(
            self.decoder,
            in_keys=[prefix + ("state",), prefix + ("belief",)],
            out_keys=[prefix + (f"reco_{self.obs_key}",)],
        )
