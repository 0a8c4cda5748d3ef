"""DMWMImaginationEnv: imagined rollouts on the prior of RSSM-S1 (paper §2.1 Eq. 1, Algorithm 1).

Algorithm 1's "Imagine ``{(z_τ, a_τ)}`` from each ``z_t``" as a TorchRL environment: it resets to
given posterior latents ``(state, belief)`` and steps with the prior only, ``h_{t+1} =
f(h_t, z_t, a_t)``, ``ẑ_{t+1} ~ p(z_{t+1} | h_{t+1})``, predicting the reward (and, where the world
model has a continuation head, the continuation probability). It subclasses TorchRL's
``DreamerEnv``, so it is a drop-in ``model_based_env`` for ``DreamerActorLoss``; TorchRL's
``DreamerDecoder`` transform works on it too. :func:`decode_imagination` turns an imagined
rollout into observations (``uint8`` frames for pixel models), for videos of what the model
imagines.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictSequential
from torchrl.data import Bounded, Categorical, Composite, TensorSpec, Unbounded
from torchrl.data.utils import DEVICE_TYPING
from torchrl.envs import EnvBase
from torchrl.envs.model_based.dreamer import DreamerEnv
from torchrl.modules import WorldModelWrapper

from torchrl_dmwm.modules.observation import postprocess_pixels
from torchrl_dmwm.modules.rssm import prior_step
from torchrl_dmwm.modules.world_model import DMWMWorldModel

__all__ = ["DMWMImaginationEnv", "decode_imagination"]


def _require(tensordict: TensorDictBase, key, owner: str, what: str) -> torch.Tensor:
    value = tensordict.get(key, None)
    if value is None:
        raise KeyError(
            f"{owner}: the {what} TensorDict has no entry {key!r}; imagination starts from "
            f"posterior latents, so it needs both 'state' and 'belief' (got keys "
            f"{sorted(map(str, tensordict.keys(True, True)))})."
        )
    return value


def decode_imagination(
    world_model: DMWMWorldModel | DMWMImaginationEnv,
    rollout: TensorDictBase,
    *,
    include_start: bool = False,
    chunk: int | None = 4096,
) -> torch.Tensor:
    """Decode the imagined latents of a rollout into observations (for videos).

    Args:
        world_model: the :class:`DMWMWorldModel` whose decoder is used (or a
            :class:`DMWMImaginationEnv` built on it).
        rollout: an imagined rollout ``[..., T]`` with ``("next", "state" | "belief")`` (and root
            ``"state"`` / ``"belief"`` if ``include_start``).
        include_start: prepend the start latents, giving ``T + 1`` frames.
        chunk: decode at most this many frames per decoder call (bounds memory); ``None``
            decodes all at once.

    Returns:
        Without gradients: for pixel models ``uint8`` frames ``[..., T, 3, 64, 64]`` (the
        decoder's output in PlaNet's [-0.5, 0.5] space mapped back with ``postprocess_pixels``),
        else the decoded float vectors ``[..., T, obs_dim]``.
    """
    name = "decode_imagination"
    if chunk is not None and (isinstance(chunk, bool) or not isinstance(chunk, int) or chunk < 1):
        raise ValueError(f"{name}: chunk must be an int >= 1 or None, got {chunk!r}.")
    if rollout.ndim < 1:
        raise ValueError(f"{name}: expected a [..., T] rollout, got batch size [].")
    state = _require(rollout, ("next", "state"), name, "rollout")
    belief = _require(rollout, ("next", "belief"), name, "rollout")
    if include_start:
        state = torch.cat([_require(rollout, "state", name, "rollout")[..., :1, :], state], -2)
        belief = torch.cat([_require(rollout, "belief", name, "rollout")[..., :1, :], belief], -2)
    lead = state.shape[:-1]
    state, belief = state.reshape(-1, state.shape[-1]), belief.reshape(-1, belief.shape[-1])
    step = chunk or max(state.shape[0], 1)
    with torch.no_grad():
        frames = [
            world_model.decoder(state[i : i + step], belief[i : i + step])
            for i in range(0, state.shape[0], step)
        ]
    out = torch.cat(frames) if frames else state.new_zeros(0, *world_model.obs_shape)
    out = out.reshape(*lead, *out.shape[1:])
    if world_model.from_pixels:
        return postprocess_pixels(out, world_model.bit_depth)
    return out.float()


class DMWMImaginationEnv(DreamerEnv):
    """Imagination environment on the prior of a :class:`DMWMWorldModel` (Eq. 1).

    ``reset(td)`` starts from ``td``'s posterior ``"state"`` / ``"belief"`` (any batch shape:
    ``[N]`` starts or a whole ``[B, T]`` replay slice); ``step`` takes ``"action"`` and writes the
    prior's next ``"state"`` (sampled, or the prior mean with ``sample=False``) and
    ``"belief"`` and the predicted ``"reward"`` under ``"next"``. Actions outside a bounded action
    spec are clipped to its bounds, as :func:`~torchrl_dmwm.envs.make_env`'s real envs clip them
    (the step input keeps the action as given). With a continuation head the
    continuation probability ``"continuation"`` (TorchRL DreamerV3's key) is an observation;
    imagination never terminates unless ``terminate=True`` (then ``terminated`` is
    ``continuation < 0.5``). Keep ``terminate=False`` for ``DreamerActorLoss``: TorchRL's
    ``rollout`` stops the whole batch at the first done entry, and the loss ignores done flags
    anyway (use the continuation as a discount instead, as TorchRL's DreamerV3 does).

    The step runs the world model's modules on plain tensors (the same computation as
    ``self.world_model``, TorchRL's ``WorldModelWrapper`` of
    :meth:`DMWMWorldModel.prior_step` and the heads, without its per-module TensorDict traffic).
    Outputs are float32 as the specs say, also under ``torch.autocast``.

    Args:
        world_model: the trained System 1; its prior, heads and decoder are shared, not copied.

    Keyword Args:
        action_spec: the (bounded) action spec; defaults to ``Bounded(-1, 1, (action_dim,))``
            (DMC); :meth:`set_specs_from_env` takes it from a real env instead.
        device: device of the env; the world model's (the default) or an error, since the
            prior and heads are shared with the world model, not copied.
        batch_size: batch size of the specs. Leave it ``None`` for starts of any batch shape
            (the specs are then unbatched); a set batch size accepts starts of that shape only.
        decode: also write the decoded observation (``world_model.obs_key``: ``uint8`` pixels via
            ``postprocess_pixels``, or the float vector) at every step, e.g. for TorchRL's
            ``VideoRecorder``. Costly for pixels; off for training.
        sample: sample the prior state (Dreamer) or take its mean.
        terminate: mark ``terminated`` where the continuation probability is below 0.5 (models
            with a continuation head only).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> wm = DMWMWorldModel((5,), 2, belief_dim=16, state_dim=4, hidden_dim=16,
        ...                     embedding_dim=16)
        >>> env = DMWMImaginationEnv(wm)
        >>> starts = TensorDict({"state": torch.randn(8, 4), "belief": torch.randn(8, 16)}, [8])
        >>> rollout = env.rollout(5, auto_reset=False, tensordict=env.reset(starts))
        >>> rollout["next", "reward"].shape
        torch.Size([8, 5, 1])
    """

    def __init__(
        self,
        world_model: DMWMWorldModel,
        *,
        action_spec: TensorSpec | None = None,
        device: DEVICE_TYPING | None = None,
        batch_size: torch.Size | None = None,
        decode: bool = False,
        sample: bool = True,
        terminate: bool = False,
    ):
        if not isinstance(world_model, DMWMWorldModel):
            raise TypeError(
                f"DMWMImaginationEnv needs a DMWMWorldModel, got {type(world_model).__name__}; "
                "for other world models use TorchRL's DreamerEnv."
            )
        model_device = next(world_model.parameters()).device
        requested = torch.device(device) if device is not None else model_device
        same_index = requested.type == "cpu" or requested.index in (None, model_device.index)
        if requested.type != model_device.type or not same_index:
            # TorchRL's ModelBasedEnvBase would move the shared prior and heads in place
            raise ValueError(
                f"DMWMImaginationEnv: device {device} is not the world model's "
                f"({model_device}); move the world model there first."
            )
        device = model_device
        if terminate and world_model.continue_net is None:
            raise ValueError(
                "terminate=True needs a world model with a continuation head (continuation=True)."
            )
        heads = [world_model.reward_module()]
        continuation = world_model.continuation_module()
        if continuation is not None:
            heads.append(continuation)
        wrapper = WorldModelWrapper(
            world_model.prior_step(out_prefix=(), sample=sample), TensorDictSequential(*heads)
        )
        super().__init__(
            wrapper,
            prior_shape=torch.Size([world_model.state_dim]),
            belief_shape=torch.Size([world_model.belief_dim]),
            obs_decoder=world_model.decoder_module(),
            device=device,
            batch_size=batch_size,
        )
        # The modules the fast step calls (shared with world_model and self.world_model).
        self.prior = world_model.prior
        self.reward_net = world_model.reward_net
        self.continue_net = world_model.continue_net
        self.decoder = world_model.decoder
        self.state_dim, self.belief_dim = world_model.state_dim, world_model.belief_dim
        self.action_dim = world_model.action_dim
        self.obs_key, self.obs_shape = world_model.obs_key, world_model.obs_shape
        self.from_pixels, self.bit_depth = world_model.from_pixels, world_model.bit_depth
        self.sample, self.decode_obs_in_step, self.terminate = sample, decode, terminate
        if action_spec is None:
            action_spec = Bounded(-1.0, 1.0, (world_model.action_dim,), device=self.device)
        self._set_specs(action_spec)

    @classmethod
    def from_world_model(
        cls, world_model: DMWMWorldModel, env: EnvBase | None = None, **kwargs
    ) -> DMWMImaginationEnv:
        """Build the imagination env of ``world_model``, taking the action spec from ``env``."""
        out = cls(world_model, **kwargs)
        if env is not None:
            out.set_specs_from_env(env)
        return out

    # ------------------------------------------------------------------ specs
    def _set_specs(self, action_spec: TensorSpec) -> None:
        shape, device = self.batch_size, self.device
        if action_spec.shape[-1:] != (self.action_dim,):
            raise ValueError(
                f"action spec has shape {tuple(action_spec.shape)}, but the world model takes "
                f"{self.action_dim}-dim actions."
            )
        # the model's dtype: float64 bounds (an env without DoubleToFloat) would promote the
        # clipped actions, and the planner's candidates, past the float32 prior
        action_spec = action_spec.to(next(self.prior.parameters()).dtype)
        latents = {
            "state": Unbounded((*shape, self.state_dim), device=device),
            "belief": Unbounded((*shape, self.belief_dim), device=device),
        }
        observations = dict(latents)
        if self.continue_net is not None:
            observations["continuation"] = Bounded(0.0, 1.0, (*shape, 1), device=device)
        if self.decode_obs_in_step:
            obs_shape = (*shape, *self.obs_shape)
            observations[self.obs_key] = (
                Bounded(0, 255, obs_shape, dtype=torch.uint8, device=device)
                if self.from_pixels
                else Unbounded(obs_shape, device=device)
            )
        self.action_spec = action_spec.expand(*shape, *action_spec.shape[-1:]).to(device)
        bounded = isinstance(action_spec, Bounded)
        # buffers, so that .to(device) moves them with the specs; broadcast over any batch
        self.register_buffer("_action_low", action_spec.space.low.to(device) if bounded else None)
        self.register_buffer("_action_high", action_spec.space.high.to(device) if bounded else None)
        self.observation_spec = Composite(observations, shape=shape, device=device)
        self.state_spec = Composite(latents, shape=shape, device=device)
        self.reward_spec = Unbounded((*shape, 1), device=device)
        self.full_done_spec = Composite(
            done=Categorical(2, (*shape, 1), dtype=torch.bool, device=device),
            terminated=Categorical(2, (*shape, 1), dtype=torch.bool, device=device),
            shape=shape,
            device=device,
        )

    def set_specs_from_env(self, env: EnvBase) -> None:
        """Take the action spec of a real env (its other specs are observations, not latents)."""
        self._set_specs(env.action_spec_unbatched.clone())

    # ------------------------------------------------------------------ reset / step
    def _check_latents(self, tensordict: TensorDictBase, what: str):
        name = type(self).__name__
        state = _require(tensordict, "state", name, what)
        belief = _require(tensordict, "belief", name, what)
        batch = tensordict.batch_size
        for key, value, size in (
            ("state", state, self.state_dim),
            ("belief", belief, self.belief_dim),
        ):
            if value.shape != (*batch, size):
                raise ValueError(
                    f"{name}: {key!r} has shape {tuple(value.shape)}, expected "
                    f"{(*batch, size)} (the TensorDict's batch size {tuple(batch)} + ({size},))."
                )
        return state, belief

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        if tensordict is None:  # the world model's episode start: zero belief and state
            batch = self.batch_size
            state = torch.zeros(*batch, self.state_dim, device=self.device)
            belief = torch.zeros(*batch, self.belief_dim, device=self.device)
        else:
            if "_reset" in tensordict.keys() and "state" not in tensordict.keys():
                raise NotImplementedError(
                    f"{type(self).__name__}: a partial reset (the '_reset' mask of a rollout "
                    f"that goes on past a termination) has no start to imagine from: roll out "
                    f"with break_when_any_done=True, or build the env with terminate=False."
                )
            batch = tensordict.batch_size
            state, belief = self._check_latents(tensordict, "start")
        return self._latent_td(state, belief, batch)

    def maybe_reset(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Complete raw starts as :meth:`reset` would (imagination never resets mid-rollout).

        ``rollout(..., auto_reset=False, tensordict=starts)`` calls this on the first input: starts
        holding only ``"state"`` / ``"belief"`` get the done flags (and continuation) that a reset
        writes, so every step of the rollout has the same keys. Inputs that already carry
        ``"done"`` are returned as they are (no partial resets, as in TorchRL's ``DreamerEnv``).
        This env's own ``rollout`` only: a ``TransformedEnv`` around it (``LogicConsistency``)
        calls ``EnvBase.maybe_reset``, so pass it ``env.reset(starts)``, as TorchRL's
        ``DreamerActorLoss`` does.
        """
        if tensordict.get("done", None) is None:
            return self.reset(tensordict)
        return tensordict

    def clip_action(self, action: torch.Tensor) -> torch.Tensor:
        """The action that acts: clipped to the action spec's bounds, as the real envs clip it."""
        if self._action_low is None:
            return action
        return action.clamp(self._action_low, self._action_high)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        state, belief = self._check_latents(tensordict, "step input")
        action = tensordict.get("action", None)
        if action is None:
            raise KeyError(f"{type(self).__name__}: the step input has no 'action'.")
        batch = tensordict.batch_size
        if action.shape != (*batch, self.action_dim):
            raise ValueError(
                f"{type(self).__name__}: 'action' has shape {tuple(action.shape)}, expected "
                f"{(*batch, self.action_dim)} (the batch size + the world model's action dim)."
            )
        action = self.clip_action(action)
        prior_mean, _, prior_state, belief = prior_step(self.prior, state, belief, action)
        state = prior_state if self.sample else prior_mean
        out = self._latent_td(state, belief, batch)
        out.set("reward", self.reward_net(state, belief).float())
        if self.terminate:
            terminated = out.get("continuation") < 0.5
            done = tensordict.get("done", None)
            if done is not None:  # a terminated imagined episode stays terminated
                terminated = terminated | done
            out.set("terminated", terminated)
            out.set("done", terminated.clone())
        return out

    def _latent_td(self, state, belief, batch) -> TensorDictBase:
        out = {"state": state.float(), "belief": belief.float()}
        if self.continue_net is not None:
            out["continuation"] = torch.sigmoid(self.continue_net(state, belief).float())
        if self.decode_obs_in_step:
            with torch.no_grad():
                decoded = self.decoder(state, belief)
            out[self.obs_key] = (
                postprocess_pixels(decoded, self.bit_depth) if self.from_pixels else decoded.float()
            )
        return TensorDict(out, batch_size=batch, device=self.device)

    # ------------------------------------------------------------------ decoding
    def decode(self, rollout: TensorDictBase, *, include_start: bool = False) -> torch.Tensor:
        """Decoded observations of an imagined rollout; see :func:`decode_imagination`."""
        return decode_imagination(self, rollout, include_start=include_start)
