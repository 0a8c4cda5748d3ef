"""Imagination section of the update benchmark: actor + value update on DMWMImaginationEnv.

One update is what Dreamer-v1 / DMWM-AC does per training step (Algorithm 1, "Actor-Critic
Training"): ``DreamerActorLoss`` (imagined rollout of ``H`` steps from every start + λ-returns)
forward, backward, gradient clipping 100, Adam step, then ``DreamerValueLoss`` forward, backward,
clipping, Adam step. At the paper's sizes (3200 starts = a 50×64 replay sample, H 30, belief 200,
state 30, hidden 200, actor 4×200, value 3×200; LINN at its default sizes, depth 30) it times

- ``torchrl``: TorchRL's own ``DreamerEnv`` on TorchRL's own modules
  (:mod:`torchrl_reference`, built the way TorchRL's sota script builds it);
- ``dmwm``: :class:`~torchrl_dmwm.envs.DMWMImaginationEnv` with :func:`make_actor` /
  :func:`make_value`;
- ``dmwm+logic``: the same env with :class:`~torchrl_dmwm.envs.LogicConsistency` appended
  (consistency at every imagined step, no reward shaping),

each in fp32 and under ``torch.autocast(<device type>, torch.bfloat16)`` (forward passes;
backward and optimiser steps outside), with the ratio to TorchRL fp32. Targets: the transform
adds at most 10 % to ``dmwm`` (same dtype); ``dmwm`` bf16 is at least 1.5x faster than TorchRL
fp32.

Other processes share this machine's two cores, so the variants are run in turn within each
repeat (rotating the order) and every time is a median over the repeats, with the phases of
the update (rollout = ``DreamerActorLoss`` forward, actor backward, value loss forward +
backward, optimiser steps) medians too. Ratios are medians of the per-repeat ratios, measured in
the same run, under the same load.
The "in LC" column is the direct measure of the transform's cost: the share of each
``dmwm+logic`` update spent inside ``LogicConsistency``'s steps (median over the repeats). The
paired ratio of two ~2.5 s updates moves by ±5-10 % between repeats on a shared machine; the
share does not, and ``share / (1 - share)`` is what the transform adds.

Where the transform's time goes (seventh session; 3200 starts, H 30, α 30, 2 threads,
``OMP_WAIT_POLICY=ACTIVE``, quiet). Its steps run through
:class:`~torchrl_dmwm.envs.fused_consistency.FusedConsistency`, LINN's operators with
consecutive linear maps folded into one matrix each: a 30-step rollout of the transform alone
costs about 0.19 s in bf16 and 0.35 s in fp32 (``bench_consistency_steps.py``; LINN's own
operators 0.49 / 0.76 s, the sixth session's fused chain 0.31 / 0.58 s). About half
is the chain (Σ_t min(t, α) = 435 sequential depth steps, each one ``[3200, 72] x [72, 72]``
GEMM with a per-sample bias plus a ReLU and a product, ~0.2 ms), a fifth the two embedding
GEMMs (230 → 400 and 200 → 144 per step, ~1 TFLOPS with AMX), the rest IMPLY + Sim and the
E_a / AND bookkeeping. Inside the actor loss's rollout the same steps cost ~0.24 s (bf16): the
ring of the window's x-side terms (15 MB at these sizes) and the world model's activations
compete for the caches. TorchRL's per-step overhead of a transformed env is nil here: with a
no-op transform a no-grad rollout takes as long as without one (0.65 s). A/B of the
transform's rollout (medians of 10-14 paired repeats): chain views made once with ping-pong
outputs 0.94x (kept; the ping-pong outputs alone 1.00x); not kept: reusing the rings across
rollouts (0.99x), no ring of compositions (0.98x, but then a switch of path mid-rollout could
not rebuild the window), ``torch.compile`` of a depth step (0.33 vs 0.23 ms per call),
oneDNN's fused ``_linear_pointwise`` binary add (0.98x of ``addmm``).

Run: ``python benchmarks/bench_imagination.py`` (or ``python -m benchmarks.bench_imagination``);
``run(args)`` returns the table rows. ``--threads 1 --clock cpu`` gives steadier ratios on a
loaded machine. ``--device cuda`` runs every variant on a GPU (wall clock, synchronised at each
phase; the "in LC" share is not measured there: timing inside the transform's steps would
add two synchronisations to each of them, which the other variants do not pay).
"""

from __future__ import annotations

import os

# With other processes on the cores, OpenMP's spinning waits make every small op of a 2-thread
# run 10-50x slower (measured: 30 LINN AND calls on 3200 rows, 3.8 s against 73 ms passive).
# It only takes effect if torch is not imported yet (standalone runs).
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse  # noqa: E402
import contextlib  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402
from dataclasses import dataclass  # noqa: E402

import torch  # noqa: E402
from torch import nn  # noqa: E402
from torchrl.data import Bounded  # noqa: E402
from torchrl.envs import TransformedEnv  # noqa: E402
from torchrl.objectives import DreamerActorLoss, DreamerValueLoss  # noqa: E402

from torchrl_dmwm.envs import DMWMImaginationEnv, LogicConsistency  # noqa: E402
from torchrl_dmwm.hardware import cpu_has_native_bf16  # noqa: E402
from torchrl_dmwm.modules.actor_critic import make_actor, make_value  # noqa: E402
from torchrl_dmwm.modules.logic import LINN  # noqa: E402
from torchrl_dmwm.modules.world_model import DMWMWorldModel  # noqa: E402

try:  # run as ``python -m benchmarks.bench_imagination`` or imported by the combined benchmark
    from benchmarks.torchrl_reference import (
        device_description,
        make_dreamer_v1,
        make_imagination_starts,
        synced_clock,
    )
except ImportError:  # run as ``python benchmarks/bench_imagination.py``
    from torchrl_reference import (
        device_description,
        make_dreamer_v1,
        make_imagination_starts,
        synced_clock,
    )

__all__ = ["add_arguments", "run", "format_table", "main"]

VARIANTS = ("torchrl", "dmwm", "dmwm+logic")
PHASES = ("rollout", "actor_backward", "value", "optim")


def add_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Adds this section's options (all optional) to ``parser``."""
    group = parser.add_argument_group("imagination")
    group.add_argument("--starts", type=int, default=3200, help="imagination starts (B*T)")
    group.add_argument("--horizon", type=int, default=30)
    group.add_argument("--action-dim", type=int, default=1)
    group.add_argument("--depth", type=int, default=30, help="LINN depth (alpha)")
    group.add_argument("--repeats", type=int, default=5, help="timed repeats per variant")
    group.add_argument("--threads", type=int, default=None, help="torch.set_num_threads")
    group.add_argument(
        "--clock",
        choices=("wall", "cpu"),
        default="wall",
        help="cpu: process CPU time, robust to other processes' load; use with --threads 1",
    )
    group.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=VARIANTS)
    group.add_argument("--dtypes", nargs="+", default=["fp32", "bf16"], choices=["fp32", "bf16"])
    group.add_argument("--device", default="cpu", help="cpu, cuda, cuda:N (wall clock only)")
    return parser


@dataclass
class _Setup:
    """What one actor + value update needs."""

    actor_loss: DreamerActorLoss
    value_loss: DreamerValueLoss
    actor: nn.Module
    value: nn.Module
    actor_opt: torch.optim.Optimizer
    value_opt: torch.optim.Optimizer
    grad_clip: float = 100.0
    transform: _TimedLogicConsistency | None = None


class _TimedLogicConsistency(LogicConsistency):
    """``LogicConsistency`` that adds the ``timer`` seconds spent in its steps to ``seconds``."""

    timer = staticmethod(time.perf_counter)
    seconds = 0.0

    def _step(self, tensordict, next_tensordict):
        start = self.timer()
        try:
            return super()._step(tensordict, next_tensordict)
        finally:
            self.seconds += self.timer() - start


def _no_clock() -> float:
    return 0.0


def _torchrl(args) -> _Setup:
    model = make_dreamer_v1(action_dim=args.action_dim, horizon=args.horizon, device=args.device)
    return _Setup(
        model.actor_loss,
        model.value_loss,
        model.actor,
        model.value,
        model.actor_opt,
        model.value_opt,
    )


def _dmwm(args, logic: bool) -> _Setup:
    # paper sizes; only prior + reward run
    world_model = DMWMWorldModel((5,), args.action_dim).to(args.device)
    env, transform = DMWMImaginationEnv(world_model), None
    if logic:
        linn = LINN(world_model.feature_dim, args.action_dim, depth=args.depth).to(args.device)
        transform = _TimedLogicConsistency(linn)
        env = TransformedEnv(env, transform)
    actor = make_actor(Bounded(-1.0, 1.0, (args.action_dim,))).to(args.device)
    value = make_value().to(args.device)
    actor_loss = DreamerActorLoss(actor, value, env, imagination_horizon=args.horizon)
    actor_loss.make_value_estimator(gamma=0.99, lmbda=0.95)
    value_loss = DreamerValueLoss(value, discount_loss=True, gamma=0.99)
    return _Setup(
        actor_loss,
        value_loss,
        actor,
        value,
        torch.optim.Adam(actor.parameters(), lr=1e-4, eps=1e-4),
        torch.optim.Adam(value.parameters(), lr=1e-4, eps=1e-4),
        transform=transform,
    )


def _autocast(dtype: str, device: torch.device):
    if dtype == "bf16":
        return torch.autocast(device.type, torch.bfloat16)
    return contextlib.nullcontext()


def _update(setup: _Setup, starts, dtype: str, timer=time.perf_counter) -> dict[str, float]:
    """One actor + value update; returns the seconds of each phase (by ``timer``).

    With a ``LogicConsistency`` env on the CPU, ``"transform"`` is the part of the rollout spent
    in its steps (already inside ``"rollout"``).
    """
    times = {}
    # on a GPU a clock inside the transform's steps would synchronise them: not timed there
    time_transform = setup.transform is not None and starts.device.type == "cpu"
    if setup.transform is not None:
        setup.transform.timer = timer if time_transform else _no_clock
        setup.transform.seconds = 0.0
    clock = timer()

    def lap(name):
        nonlocal clock
        now = timer()
        times[name] = times.get(name, 0.0) + now - clock
        clock = now

    with _autocast(dtype, starts.device):
        actor_td, fake_data = setup.actor_loss(starts)
    lap("rollout")
    setup.actor_opt.zero_grad(set_to_none=True)
    actor_td["loss_actor"].backward()
    lap("actor_backward")
    nn.utils.clip_grad_norm_(setup.actor.parameters(), setup.grad_clip)
    setup.actor_opt.step()
    lap("optim")
    with _autocast(dtype, starts.device):
        value_td, _ = setup.value_loss(fake_data)
    setup.value_opt.zero_grad(set_to_none=True)
    value_td["loss_value"].backward()
    lap("value")
    nn.utils.clip_grad_norm_(setup.value.parameters(), setup.grad_clip)
    setup.value_opt.step()
    lap("optim")
    times["total"] = sum(times.values())
    if time_transform:
        times["transform"] = setup.transform.seconds
    return times


def run(args: argparse.Namespace | None = None) -> list[dict]:
    """Runs the imagination section; returns table rows.

    Each row: ``section`` ("imagination"), ``variant``, ``dtype``, ``median_s`` (seconds per
    update), the phase medians ``rollout_s``, ``actor_backward_s``, ``value_s``, ``optim_s``,
    ``ratio_torchrl`` (against TorchRL fp32), ``ratio_dmwm`` (``dmwm+logic`` against ``dmwm`` of
    the same dtype), ``transform_share`` (``dmwm+logic`` only: median over repeats of the time
    inside the transform's steps over that update's total), ``target`` and ``ok``. Ratios are
    medians over the repeats of the ratio within a repeat, which cancels load drifts better than
    a ratio of medians.
    """
    defaults = add_arguments(argparse.ArgumentParser()).parse_args([])
    args = argparse.Namespace(**{**vars(defaults), **vars(args or argparse.Namespace())})
    if args.threads:
        torch.set_num_threads(args.threads)
    args.device = torch.device(args.device)
    if args.device.type == "cuda" and args.clock == "cpu":
        raise ValueError("--clock cpu times the host only: use the wall clock on a GPU.")
    torch.manual_seed(0)
    starts = make_imagination_starts(args.starts, generator=torch.Generator().manual_seed(0))
    starts = starts.to(args.device)
    builders = {
        "torchrl": lambda: _torchrl(args),
        "dmwm": lambda: _dmwm(args, logic=False),
        "dmwm+logic": lambda: _dmwm(args, logic=True),
    }
    cases = [(v, d) for v in args.variants for d in args.dtypes]
    setups = {variant: builders[variant]() for variant in args.variants}
    timer = time.process_time if args.clock == "cpu" else synced_clock(args.device)
    for variant, dtype in cases:  # warm-up (allocator, lazy caches)
        _update(setups[variant], starts, dtype)
    samples = {case: [] for case in cases}
    for repeat in range(args.repeats):
        shift = repeat % len(cases)
        for case in cases[shift:] + cases[:shift]:
            samples[case].append(_update(setups[case[0]], starts, case[1], timer))
    medians = {
        case: {k: statistics.median(s[k] for s in runs) for k in (*PHASES, "total")}
        for case, runs in samples.items()
    }

    def paired(case, reference):
        """Median over repeats of the time ratio within a repeat (cancels slow load drifts)."""
        if reference not in samples:
            return None
        pairs = zip(samples[case], samples[reference], strict=True)
        return statistics.median(a["total"] / b["total"] for a, b in pairs)

    rows = []
    for variant, dtype in cases:
        m = medians[(variant, dtype)]
        runs = samples[(variant, dtype)]
        share = (
            statistics.median(r["transform"] / r["total"] for r in runs)
            if setups[variant].transform is not None and args.device.type == "cpu"
            else None
        )
        ratio = paired((variant, dtype), ("torchrl", "fp32"))
        ratio_dmwm, target, ok = None, None, None
        if variant == "dmwm+logic" and ("dmwm", dtype) in samples:
            ratio_dmwm = paired((variant, dtype), ("dmwm", dtype))
            target, ok = "<= 1.10x dmwm", ratio_dmwm <= 1.10
        elif variant == "dmwm" and dtype == "bf16" and ratio is not None:
            target, ok = ">= 1.5x faster than torchrl fp32", ratio <= 1 / 1.5
            if args.device.type == "cpu" and not cpu_has_native_bf16():
                target += " [no native bf16 on this CPU]"
        rows.append(
            dict(
                section="imagination",
                variant=variant,
                dtype=dtype,
                median_s=m["total"],
                **{f"{phase}_s": m[phase] for phase in PHASES},
                ratio_torchrl=ratio,
                ratio_dmwm=ratio_dmwm,
                transform_share=share,
                target=target,
                ok=ok,
                repeats=args.repeats,
            )
        )
    return rows


def format_table(rows: list[dict]) -> str:
    """Renders rows as a fixed-width text table."""
    head = (
        f"{'variant':11s} {'dtype':5s} {'s/update':>9s} {'vs torchrl fp32':>16s} "
        f"{'vs dmwm':>8s} {'in LC':>6s} {'rollout':>8s} {'a.bwd':>7s} {'value':>7s} "
        f"{'optim':>7s}  target"
    )
    lines = [head]
    for r in rows:
        ratio = "" if r["ratio_torchrl"] is None else f"{r['ratio_torchrl']:.2f}x"
        vs = "" if r["ratio_dmwm"] is None else f"{r['ratio_dmwm']:.2f}x"
        share = "" if r["transform_share"] is None else f"{100 * r['transform_share']:.0f} %"
        ok = "" if r["ok"] is None else (" (ok)" if r["ok"] else " (MISSED)")
        lines.append(
            f"{r['variant']:11s} {r['dtype']:5s} {r['median_s']:9.3f} {ratio:>16s} {vs:>8s} "
            f"{share:>6s} {r['rollout_s']:8.3f} {r['actor_backward_s']:7.3f} {r['value_s']:7.3f} "
            f"{r['optim_s']:7.3f}  {r['target'] or ''}{ok}"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    """Standalone entry point: prints the imagination table."""
    parser = add_arguments(argparse.ArgumentParser(description=__doc__.splitlines()[0]))
    args = parser.parse_args(argv)
    print(
        f"torch {torch.__version__}, {args.threads or torch.get_num_threads()} threads "
        f"(OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY')}); {args.starts} starts, "
        f"H {args.horizon}, action dim {args.action_dim}, LINN depth {args.depth}; medians of "
        f"{args.repeats} interleaved repeats, {args.clock} clock"
    )
    print(device_description(args.device))
    print(format_table(run(args)))


if __name__ == "__main__":
    main()
