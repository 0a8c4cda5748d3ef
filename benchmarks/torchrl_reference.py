"""TorchRL's own Dreamer-v1 at the paper's sizes, as the reference for update-cost benchmarks.

Everything here is assembled from TorchRL 0.15 components, the way the TorchRL sota script
(``sota-implementations/dreamer/dreamer_utils.py``) assembles them, with explicit input sizes so
that no lazy module needs a warm-up: ``RSSMPrior``, ``RSSMPosterior``, ``RSSMRollout``,
``ObsEncoder`` / ``ObsDecoder`` (pixels) or ``MLP`` encoder / decoder (state vectors),
``WorldModelWrapper``, ``DreamerEnv``, ``DreamerActor`` and the losses ``DreamerModelLoss``,
``DreamerActorLoss``, ``DreamerValueLoss``.

Sizes (paper Table 3, Dreamer-v1): belief 200, state 30, hidden 200, embedding 1024, ELU MLPs;
actor 4×200 ELU with a tanh-normal head, value 3×200 ELU; Adam lr 1e-3 eps 1e-4 for the world
model and 1e-4 eps 1e-4 for actor and value, gradient clipping 100, λ 0.95, γ 0.99.

Two TorchRL traps worth knowing (DESIGN §7): ``DreamerModelLoss`` sums the reconstruction error
over the last three dims, so on a ``[B, T, obs]`` vector observation it also sums over batch and
time (irrelevant for timing, relevant for training); and its losses return ``(td, data)`` tuples.

Usage from another benchmark::

    from benchmarks.torchrl_reference import time_world_model_update, time_actor_value_update
    wm = time_world_model_update(50, 64, pixels=False)   # Timing(median=..., runs=[...])
    ac = time_actor_value_update(n_starts=3200, horizon=30)
    print(float(wm) + float(ac))

Timings use torch's current thread count and the default fp32; the helpers warm up first and
report the median of the repeats, since other processes may share the cores.

Run standalone (``python -m benchmarks.torchrl_reference``) to print the reference timings.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import torch
from tensordict import TensorDict
from tensordict.nn import (
    InteractionType,
    ProbabilisticTensorDictModule,
    ProbabilisticTensorDictSequential,
    TensorDictModule,
    TensorDictSequential,
)
from torch import nn
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import DreamerEnv, TensorDictPrimer
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import (
    MLP,
    AdditiveGaussianModule,
    DreamerActor,
    IndependentNormal,
    ObsDecoder,
    ObsEncoder,
    RSSMPosterior,
    RSSMPrior,
    RSSMRollout,
    SafeModule,
    SafeProbabilisticModule,
    SafeProbabilisticTensorDictSequential,
    TanhNormal,
    WorldModelWrapper,
)
from torchrl.objectives import DreamerActorLoss, DreamerModelLoss, DreamerValueLoss

from torchrl_dmwm.hardware import cpu_description

__all__ = [
    "PAPER_SIZES",
    "DreamerV1",
    "Timing",
    "device_description",
    "make_dreamer_v1",
    "make_replay_batch",
    "make_imagination_starts",
    "median_time",
    "synced_clock",
    "time_world_model_update",
    "time_actor_value_update",
]

#: Dreamer-v1 sizes of the paper's Table 3 (and TorchRL's defaults for the RSSM).
PAPER_SIZES = dict(belief_dim=200, state_dim=30, hidden_dim=200, embedding_dim=1024)


@dataclass
class DreamerV1:
    """A TorchRL Dreamer-v1: modules, losses and optimisers, ready for an update step."""

    world_model: WorldModelWrapper
    model_based_env: DreamerEnv
    actor: SafeProbabilisticTensorDictSequential
    value: ProbabilisticTensorDictSequential
    model_loss: DreamerModelLoss
    actor_loss: DreamerActorLoss
    value_loss: DreamerValueLoss
    world_model_opt: torch.optim.Optimizer
    actor_opt: torch.optim.Optimizer
    value_opt: torch.optim.Optimizer
    obs_dim: int
    action_dim: int
    pixels: bool
    sizes: dict = field(default_factory=lambda: dict(PAPER_SIZES))
    grad_clip: float = 100.0
    #: the plain modules (``encoder``, ``prior``, ``posterior``), for an acting policy
    parts: dict = field(default_factory=dict)

    def acting_policy(self, exploration_noise: float = 0.3) -> TensorDictSequential:
        """The real-world policy of TorchRL's sota script (``_dreamer_make_actor_real``).

        Encoder → posterior (from the carried belief) → actor → prior for the next belief, then
        TorchRL's ``AdditiveGaussianModule`` exploration noise; the env needs a
        ``TensorDictPrimer`` for ``state`` / ``belief`` (:meth:`primer`).
        """
        obs_key = "pixels" if self.pixels else "observation"
        return TensorDictSequential(
            SafeModule(self.parts["encoder"], in_keys=[obs_key], out_keys=["encoded_latents"]),
            SafeModule(
                self.parts["posterior"],
                in_keys=["belief", "encoded_latents"],
                out_keys=["_", "_", "state"],
            ),
            self.actor,
            SafeModule(
                self.parts["prior"],
                in_keys=["state", "belief", "action"],
                out_keys=["_", "_", "_", ("next", "belief")],
            ),
            AdditiveGaussianModule(
                spec=self.actor[-1].spec["action"],
                sigma_init=exploration_noise,
                sigma_end=exploration_noise,
            ),
        )

    def primer(self) -> TensorDictPrimer:
        """Declares the recurrent ``state`` / ``belief`` of :meth:`acting_policy`."""
        return TensorDictPrimer(
            state=Unbounded((self.sizes["state_dim"],)),
            belief=Unbounded((self.sizes["belief_dim"],)),
            reset_key="_reset",
        )

    def _world_model_step(self, batch: TensorDict) -> tuple[TensorDict, TensorDict]:
        losses, data = self.model_loss(batch)
        total = losses["loss_model_kl"] + losses["loss_model_reco"] + losses["loss_model_reward"]
        self.world_model_opt.zero_grad(set_to_none=True)
        total.sum().backward()
        nn.utils.clip_grad_norm_(self.world_model.parameters(), self.grad_clip)
        self.world_model_opt.step()
        return losses.detach(), data

    def world_model_update(self, batch: TensorDict) -> TensorDict:
        """One world-model step: DreamerModelLoss forward, backward, clip, Adam step."""
        return self._world_model_step(batch)[0]

    def full_update(self, batch: TensorDict) -> None:
        """One gradient step of every part, as TorchRL's sota loop.

        World model first, then actor and value imagined from the batch's detached posteriors.
        """
        _, data = self._world_model_step(batch)
        starts = data.get("next").select("state", "belief").reshape(-1).detach()
        self.actor_value_update(starts)

    def actor_value_update(self, starts: TensorDict) -> tuple[TensorDict, TensorDict]:
        """One actor step (imagination + λ-returns) and one value step on its imagined data."""
        actor_td, fake_data = self.actor_loss(starts)
        self.actor_opt.zero_grad(set_to_none=True)
        actor_td["loss_actor"].backward()
        nn.utils.clip_grad_norm_(self.actor.parameters(), self.grad_clip)
        self.actor_opt.step()
        value_td, _ = self.value_loss(fake_data)
        self.value_opt.zero_grad(set_to_none=True)
        value_td["loss_value"].backward()
        nn.utils.clip_grad_norm_(self.value.parameters(), self.grad_clip)
        self.value_opt.step()
        return actor_td.detach(), value_td.detach()


def _elu_mlp(in_features: int, out_features: int, depth: int, cells: int) -> MLP:
    return MLP(
        in_features=in_features,
        out_features=out_features,
        depth=depth,
        num_cells=cells,
        activation_class=nn.ELU,
    )


def make_dreamer_v1(
    obs_dim: int = 5,
    action_dim: int = 1,
    *,
    pixels: bool = False,
    belief_dim: int = 200,
    state_dim: int = 30,
    hidden_dim: int = 200,
    embedding_dim: int = 1024,
    horizon: int = 30,
    gamma: float = 0.99,
    lmbda: float = 0.95,
    device: torch.device | str = "cpu",
) -> DreamerV1:
    """Builds TorchRL's Dreamer-v1 (world model, imagination env, actor, value, losses, optimisers).

    Args:
        obs_dim: size of a vector observation (ignored with ``pixels``; cartpole has 5).
        action_dim: action size; actions live in ``[-1, 1]``.
        pixels: ``3×64×64`` pixel observations with the conv encoder / decoder (embedding
            ``256·2·2 = 1024``) instead of vector observations with 2-layer MLPs.
        belief_dim: GRU belief size.
        state_dim: stochastic state size.
        hidden_dim: hidden width of the RSSM, encoder / decoder, reward, actor and value MLPs.
        embedding_dim: observation embedding size of the vector encoder.
        horizon: imagination horizon of ``DreamerActorLoss``.
        gamma: discount.
        lmbda: λ of the λ-returns.
        device: where the modules (and the imagination env's specs) live.

    Returns:
        A :class:`DreamerV1`.
    """
    latent = belief_dim + state_dim
    action_spec = Bounded(-1.0, 1.0, shape=(action_dim,))
    if pixels:
        encoder = ObsEncoder(in_channels=3)
        decoder = ObsDecoder(latent_dim=latent)
        obs_key, reco_key, embedding_dim = "pixels", "reco_pixels", 1024
    else:
        encoder = _elu_mlp(obs_dim, embedding_dim, 2, hidden_dim)
        decoder = _elu_mlp(latent, obs_dim, 2, hidden_dim)
        obs_key, reco_key = "observation", "reco_observation"
    prior = RSSMPrior(
        action_spec,
        hidden_dim=hidden_dim,
        rnn_hidden_dim=belief_dim,
        state_dim=state_dim,
        action_dim=action_dim,
    )
    posterior = RSSMPosterior(
        hidden_dim=hidden_dim,
        state_dim=state_dim,
        rnn_hidden_dim=belief_dim,
        obs_embed_dim=embedding_dim,
    )
    reward_mlp = _elu_mlp(latent, 1, 2, hidden_dim)

    rollout = RSSMRollout(
        TensorDictModule(
            prior,
            in_keys=["state", "belief", "action"],
            out_keys=[("next", "prior_mean"), ("next", "prior_std"), "_", ("next", "belief")],
        ),
        TensorDictModule(
            posterior,
            in_keys=[("next", "belief"), ("next", "encoded_latents")],
            out_keys=[("next", "posterior_mean"), ("next", "posterior_std"), ("next", "state")],
        ),
    )
    obs_decoder = ProbabilisticTensorDictSequential(
        TensorDictModule(
            decoder, in_keys=[("next", "state"), ("next", "belief")], out_keys=["loc"]
        ),
        ProbabilisticTensorDictModule(
            in_keys=["loc"],
            out_keys=[("next", reco_key)],
            distribution_class=IndependentNormal,
            distribution_kwargs={"scale": 1.0, "event_dim": 3 if pixels else 1},
        ),
    )
    world_model = WorldModelWrapper(
        TensorDictSequential(
            TensorDictModule(
                encoder, in_keys=[("next", obs_key)], out_keys=[("next", "encoded_latents")]
            ),
            rollout,
            obs_decoder,
        ),
        ProbabilisticTensorDictSequential(
            TensorDictModule(
                reward_mlp,
                in_keys=[("next", "state"), ("next", "belief")],
                out_keys=[("next", "loc")],
            ),
            ProbabilisticTensorDictModule(
                in_keys=[("next", "loc")],
                out_keys=[("next", "reward")],
                distribution_class=IndependentNormal,
                distribution_kwargs={"scale": 1.0, "event_dim": 1},
            ),
        ),
    )

    # imagination env over the prior, as _dreamer_make_mbenv of the sota script
    model_based_env = DreamerEnv(
        world_model=WorldModelWrapper(
            TensorDictModule(
                prior, in_keys=["state", "belief", "action"], out_keys=["_", "_", "state", "belief"]
            ),
            ProbabilisticTensorDictSequential(
                TensorDictModule(reward_mlp, in_keys=["state", "belief"], out_keys=["loc"]),
                ProbabilisticTensorDictModule(
                    in_keys=["loc"],
                    out_keys=["reward"],
                    distribution_class=IndependentNormal,
                    distribution_kwargs={"scale": 1.0, "event_dim": 1},
                ),
            ),
        ),
        prior_shape=torch.Size([state_dim]),
        belief_shape=torch.Size([belief_dim]),
    )
    latent_spec = Composite(state=Unbounded((state_dim,)), belief=Unbounded((belief_dim,)))
    model_based_env.action_spec = action_spec
    model_based_env.observation_spec = latent_spec.clone()
    model_based_env.state_spec = latent_spec.clone()
    model_based_env.reward_spec = Unbounded((1,))

    actor = SafeProbabilisticTensorDictSequential(
        SafeModule(
            DreamerActor(action_dim, depth=4, num_cells=hidden_dim, activation_class=nn.ELU),
            in_keys=["state", "belief"],
            out_keys=["loc", "scale"],
        ),
        SafeProbabilisticModule(
            in_keys=["loc", "scale"],
            out_keys=["action"],
            default_interaction_type=InteractionType.RANDOM,
            distribution_class=TanhNormal,
            distribution_kwargs={"tanh_loc": True},
            spec=Composite(action=action_spec),
        ),
    )
    value = ProbabilisticTensorDictSequential(
        TensorDictModule(
            _elu_mlp(latent, 1, 3, hidden_dim), in_keys=["state", "belief"], out_keys=["loc"]
        ),
        ProbabilisticTensorDictModule(
            in_keys=["loc"],
            out_keys=["state_value"],
            distribution_class=IndependentNormal,
            distribution_kwargs={"scale": 1.0, "event_dim": 1},
        ),
    )
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):  # DreamerActor is lazy
        actor(TensorDict(state=torch.zeros(1, state_dim), belief=torch.zeros(1, belief_dim)))
    for module in (world_model, model_based_env, actor, value):  # before the optimisers
        module.to(device)

    model_loss = DreamerModelLoss(world_model)
    if not pixels:
        model_loss.set_keys(pixels="observation", reco_pixels="reco_observation")
    actor_loss = DreamerActorLoss(
        actor, value, model_based_env, imagination_horizon=horizon, discount_loss=True
    )
    # TorchRL's default time dim: in 0.15 these targets are r_t + γ v(s_t+1) whatever λ (the
    # training script passes time_dim=-2); kept, as this is the loop TorchRL's parts give
    actor_loss.make_value_estimator(gamma=gamma, lmbda=lmbda)
    value_loss = DreamerValueLoss(value, discount_loss=True, gamma=gamma)
    return DreamerV1(
        world_model=world_model,
        model_based_env=model_based_env,
        actor=actor,
        value=value,
        model_loss=model_loss,
        actor_loss=actor_loss,
        value_loss=value_loss,
        world_model_opt=torch.optim.Adam(world_model.parameters(), lr=1e-3, eps=1e-4),
        actor_opt=torch.optim.Adam(actor.parameters(), lr=1e-4, eps=1e-4),
        value_opt=torch.optim.Adam(value.parameters(), lr=1e-4, eps=1e-4),
        obs_dim=obs_dim,
        action_dim=action_dim,
        pixels=pixels,
        sizes=dict(
            belief_dim=belief_dim,
            state_dim=state_dim,
            hidden_dim=hidden_dim,
            embedding_dim=embedding_dim,
        ),
        parts=dict(encoder=encoder, prior=prior, posterior=posterior),
    )


def make_replay_batch(
    batch: int,
    steps: int,
    *,
    obs_dim: int = 5,
    action_dim: int = 1,
    pixels: bool = False,
    belief_dim: int = 200,
    state_dim: int = 30,
    generator: torch.Generator | None = None,
) -> TensorDict:
    """A synthetic replay sample ``[batch, steps]`` with TorchRL's Dreamer keys.

    Root: ``"state"``, ``"belief"`` (zeros, as TorchRL's ``TensorDictPrimer`` leaves them),
    ``"action"`` in ``[-1, 1]``, the observation (``"observation"`` or uint8-range float
    ``"pixels"`` in ``[0, 1]``); ``"next"``: the next observation, ``"reward"``, ``"done"``,
    ``"terminated"``.
    """
    shape = (batch, steps)
    obs_shape = (3, 64, 64) if pixels else (obs_dim,)
    obs_key = "pixels" if pixels else "observation"

    def obs():
        return torch.rand(*shape, *obs_shape, generator=generator)

    return TensorDict(
        {
            "state": torch.zeros(*shape, state_dim),
            "belief": torch.zeros(*shape, belief_dim),
            "action": torch.rand(*shape, action_dim, generator=generator) * 2 - 1,
            obs_key: obs(),
            "next": {
                obs_key: obs(),
                "reward": torch.randn(*shape, 1, generator=generator),
                "done": torch.zeros(*shape, 1, dtype=torch.bool),
                "terminated": torch.zeros(*shape, 1, dtype=torch.bool),
            },
        },
        batch_size=shape,
    )


def make_imagination_starts(
    n_starts: int, *, belief_dim: int = 200, state_dim: int = 30, generator=None
) -> TensorDict:
    """``n_starts`` random (state, belief) pairs, the starts ``DreamerActorLoss`` imagines from."""
    return TensorDict(
        state=torch.randn(n_starts, state_dim, generator=generator),
        belief=torch.randn(n_starts, belief_dim, generator=generator).tanh(),
        batch_size=(n_starts,),
    )


@dataclass
class Timing:
    """Median and individual wall-clock seconds of a repeated call (``float(t)`` is the median)."""

    median: float
    runs: list[float]

    def __float__(self) -> float:
        return self.median


def median_time(fn: Callable[[], object], *, repeats: int = 5, warmup: int = 1) -> Timing:
    """Calls ``fn`` ``warmup`` times, then times ``repeats`` calls; returns their median."""
    for _ in range(warmup):
        fn()
    runs = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        runs.append(time.perf_counter() - start)
    return Timing(statistics.median(runs), runs)


def device_description(device: torch.device | str) -> str:
    """The CPU's description, or the GPU's name and torch's CUDA version on a CUDA device."""
    device = torch.device(device)
    if device.type == "cuda":
        return f"{torch.cuda.get_device_name(device)}, torch {torch.__version__}"
    return cpu_description()


def synced_clock(device: torch.device | str) -> Callable[[], float]:
    """``time.perf_counter`` that first waits for ``device``'s queued kernels (CUDA is async)."""
    device = torch.device(device)
    if device.type != "cuda":
        return time.perf_counter

    def clock() -> float:
        torch.cuda.synchronize(device)
        return time.perf_counter()

    return clock


def interleaved_times(
    fns: dict[str, Callable[[], object]],
    rounds: int,
    warmup: int = 1,
    clock: Callable[[], float] = time.perf_counter,
) -> dict[str, list[float]]:
    """Times every callable once per round, interleaved, so that all see the same load."""
    for fn in fns.values():
        for _ in range(warmup):
            fn()
    times = {name: [] for name in fns}
    for _ in range(rounds):
        for name, fn in fns.items():
            start = clock()
            fn()
            times[name].append(clock() - start)
    return times


def time_world_model_update(
    batch: int = 50,
    steps: int = 64,
    pixels: bool = False,
    *,
    obs_dim: int = 5,
    action_dim: int = 1,
    repeats: int = 5,
    warmup: int = 1,
    model: DreamerV1 | None = None,
) -> Timing:
    """Median seconds of one TorchRL Dreamer-v1 world-model update on a ``[batch, steps]`` sample.

    DESIGN §7 reference on this machine (fp32, 2 threads): 16×50 state 0.08 s, 50×64 state
    0.19 s, 16×50 pixels 2.45 s, 50×64 pixels 9.8 s.
    """
    model = model or make_dreamer_v1(obs_dim, action_dim, pixels=pixels)
    data = make_replay_batch(
        batch, steps, obs_dim=model.obs_dim, action_dim=model.action_dim, pixels=model.pixels
    )
    return median_time(lambda: model.world_model_update(data), repeats=repeats, warmup=warmup)


def time_actor_value_update(
    n_starts: int = 3200,
    horizon: int = 30,
    *,
    action_dim: int = 1,
    repeats: int = 3,
    warmup: int = 1,
    model: DreamerV1 | None = None,
) -> Timing:
    """Median seconds of one TorchRL actor + value update from ``n_starts`` imagination starts.

    ``n_starts = B·T`` of the replay sample (3200 for the paper's 50×64). DESIGN §7 reference
    on this machine: 3.05 s for 3200 starts and H = 30.
    """
    model = model or make_dreamer_v1(action_dim=action_dim, horizon=horizon)
    model.actor_loss.imagination_horizon = horizon
    starts = make_imagination_starts(
        n_starts, **{k: model.sizes[k] for k in ("belief_dim", "state_dim")}
    )
    return median_time(lambda: model.actor_value_update(starts), repeats=repeats, warmup=warmup)


def main(argv: list[str] | None = None) -> None:
    """Prints the TorchRL Dreamer-v1 reference update timings."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=50)
    parser.add_argument("--steps", type=int, default=64)
    parser.add_argument("--horizon", type=int, default=30)
    parser.add_argument("--pixels", action="store_true", help="also time the pixel world model")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args(argv)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, fp32; medians")
    wm = time_world_model_update(args.batch, args.steps, repeats=args.repeats)
    print(f"world model update {args.batch}x{args.steps} state : {wm.median:.3f} s")
    if args.pixels:
        wmp = time_world_model_update(args.batch, args.steps, pixels=True, repeats=args.repeats)
        print(f"world model update {args.batch}x{args.steps} pixels: {wmp.median:.3f} s")
    ac = time_actor_value_update(args.batch * args.steps, args.horizon, repeats=args.repeats)
    print(
        f"actor+value update {args.batch * args.steps} starts H {args.horizon}: {ac.median:.3f} s"
    )


if __name__ == "__main__":
    main()
