"""LINN-S2 section of the update benchmark: batched chain vs a per-t loop, and S2's share.

At the paper's sizes (B 50, T 64, depth 30, d 64, features 230 = belief 200 + state 30, all
depths summed, the 14 regularisers on 256 vectors) and for every ``cross`` variant, it times

- ``batched``: :meth:`LINN.loss` forward + backward (the α batched calls of DESIGN §4);
- ``loop``: the same maths written the way the authors' code does it, a Python loop over time
  steps ``t`` and depths ``k`` (``loop_loss`` below; same embeddings, same regulariser set),
  with the speed-up ``loop / batched`` (target >= 10x);
- ``s2_update``: a full System 2 step (loss, backward, gradient clipping 100, SGD lr 1e-2) and
  ``s2+feedback``: that step plus the S2 → S1 posterior feedback ``-mean ln C(φ)`` backward into the
  features (LINN frozen), each as a share of TorchRL's own Dreamer-v1 update at the same sizes
  (world model 50×64 state + actor / value from 3200 starts, H 30; :mod:`torchrl_reference`),
  target <= 10 %.

All numbers are medians after a warm-up, in fp32 on torch's current threads (``--bf16`` adds
autocast rows). Other processes share this machine's two cores, so absolute times are noisy:
the timed calls are interleaved round by round (batched, loop, ... then again), and every ratio
is the median over rounds of the ratio within a round, so both sides see the same load. With
``--threads 1 --clock cpu`` the times are process CPU seconds, which excludes the time other
processes hold the cores (the most robust setting on a busy machine).

Measured (quiet machine, ``OMP_WAIT_POLICY=ACTIVE python benchmarks/bench_linn.py --threads 2``):
lowrank 13.4x the loop (0.282 vs 3.79 s), none 11.8x, bilinear 5.1x; the S2 update is 9.4 % of
TorchRL's update (9.9 % with the posterior feedback). The passive waits set below for shared
machines make 2-thread runs of small ops slow on both sides; give ``ACTIVE`` on a quiet machine.

Run: ``python benchmarks/bench_linn.py`` (or ``python -m benchmarks.bench_linn``); ``run(args)``
returns the table rows for the combined update benchmark.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

# Before torch starts OpenMP: idle threads must not spin on a shared 2-core machine.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import torch  # noqa: E402
from torch import nn  # noqa: E402

from torchrl_dmwm.evaluation.metrics import auc  # noqa: E402
from torchrl_dmwm.hardware import cpu_description  # noqa: E402
from torchrl_dmwm.modules.logic import LINN  # noqa: E402

try:  # run as ``python -m benchmarks.bench_linn`` or imported by the combined benchmark
    from benchmarks.torchrl_reference import (
        interleaved_times,
        make_dreamer_v1,
        make_imagination_starts,
        make_replay_batch,
    )
except ImportError:  # run as ``python benchmarks/bench_linn.py``
    from torchrl_reference import (
        interleaved_times,
        make_dreamer_v1,
        make_imagination_starts,
        make_replay_batch,
    )

__all__ = ["add_arguments", "loop_loss", "run", "main"]

VARIANTS = ("lowrank", "bilinear", "none")


def add_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Adds this section's options (all optional) to ``parser``."""
    group = parser.add_argument_group("LINN-S2")
    group.add_argument("--batch", type=int, default=50)
    group.add_argument("--steps", type=int, default=64)
    group.add_argument("--depth", type=int, default=30)
    group.add_argument("--horizon", type=int, default=30)
    group.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=VARIANTS)
    group.add_argument("--repeats", type=int, default=5, help="timed rounds (S2 vs TorchRL)")
    group.add_argument("--loop-repeats", type=int, default=3, help="timed rounds (loop)")
    group.add_argument("--no-loop", action="store_true", help="skip the per-t loop reference")
    group.add_argument("--no-torchrl", action="store_true", help="skip the TorchRL reference")
    group.add_argument("--bf16", action="store_true", help="add bf16 autocast rows")
    group.add_argument(
        "--quality",
        action="store_true",
        help="also train each variant on the synthetic system: AUC and regulariser excess",
    )
    group.add_argument("--quality-seeds", type=int, default=3)
    group.add_argument("--quality-steps", type=int, default=300)
    group.add_argument("--threads", type=int, default=None, help="torch threads (default: as is)")
    group.add_argument(
        "--clock",
        choices=("wall", "cpu"),
        default="wall",
        help="cpu: process CPU time, robust to other processes' load; use with --threads 1",
    )
    return parser


def loop_loss(linn: LINN, features: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
    """``loss_s2`` computed the authors' way: Python loops over time steps ``t`` and depths ``k``.

    Same maths as :meth:`LINN.loss` with ``negatives=0`` and ``sum_depths=True``: per step, embed
    ``v_t``, ``m_t`` and ``c_t``; for every depth extend the conjunction backwards in time, imply
    the next state and accumulate ``(1 - Sim(φ, T)) + Sim(φ, F)``; the regulariser set is drawn
    from the same groups (states, actions, distinct conjunctions) with the same sampler.
    """
    steps, depth, d = features.shape[-2], linn.depth, linn.logic_dim
    true, false = linn.true_vector, linn.false_vector
    v = [linn.embed_state(features[..., t, :]) for t in range(steps)]
    m, c = [], []
    for t in range(steps - 1):
        m.append(linn.embed_action(features[..., t, :], actions[..., t, :]))
        c.append(linn.logic_and(v[t], m[t]))
    per_depth = [0.0] * (depth + 1)
    chains = [[None] * (steps - 1) for _ in range(depth + 1)]
    for t in range(steps - 1):
        chain = c[t]
        for k in range(depth + 1):
            if k > 0 and t - k >= 0:
                chain = linn.logic_and(c[t - k], chain)
            chains[k][t] = chain
            phi = linn.logic_imply(chain, v[t + 1])
            term = (1 - linn.sim(phi, true)) + linn.sim(phi, false)
            per_depth[k] = per_depth[k] + term.mean() / (steps - 1)
    loss_logic = sum(per_depth)
    distinct = [  # every distinct conjunction once: chain^k_t for t >= k (as LINN packs them)
        torch.stack(chains[k][k:], -2) for k in range(min(depth, steps - 2) + 1)
    ]
    groups = [torch.stack(v, -2), torch.stack(m, -2), torch.cat(distinct, -2)]
    regs = linn.regularisers(linn._regulariser_set(groups))
    l_reg = torch.stack(list(regs.values())).mean()
    l2 = torch.cat([groups[0].reshape(-1, d), groups[1].reshape(-1, d)]).square().sum(-1).mean()
    return loss_logic + linn.beta_reg * l_reg + linn.beta_l2 * l2


def _check_same_maths(linn: LINN, features, actions) -> float:
    """Relative difference of ``loop_loss`` and ``LINN.loss`` in eval mode, same RNG state."""
    linn.eval()
    with torch.no_grad():
        torch.manual_seed(1)
        batched = linn.loss(features, actions)["loss_s2"]
        torch.manual_seed(1)
        loop = loop_loss(linn, features, actions)
    linn.train()
    return (abs(batched - loop) / abs(batched)).item()


def synthetic_system(n: int, steps: int, generator: torch.Generator, obs: int = 6, act: int = 2):
    """Trajectories of ``z_{t+1} = tanh(A z_t + B a_t)`` (fixed random A with spectral norm 1.2)."""
    g = torch.Generator().manual_seed(1234)
    a_mat = torch.randn(obs, obs, generator=g)
    a_mat = 1.2 * a_mat / torch.linalg.matrix_norm(a_mat, 2)
    b_mat = torch.randn(obs, act, generator=g)
    z = torch.randn(n, obs, generator=generator)
    actions = torch.rand(n, steps - 1, act, generator=generator) * 2 - 1
    states = [z]
    for t in range(steps - 1):
        z = torch.tanh(z @ a_mat.T + actions[:, t] @ b_mat.T)
        states.append(z)
    return torch.stack(states, 1), actions


def synthetic_quality(cross: str, negatives: int, *, steps: int = 300, seed: int = 0, **sizes):
    """Trains a default-size LINN with depth 3 (Adam 1e-3, batch 32 × T 8) on the system.

    Returns ``(auc, reg_excess)``: the AUC of the last-step consistency of 512 true transitions
    against the same transitions with another trajectory's final state, and the mean over r1..r14
    of ``r_i - sigmoid(-kappa)`` (0 = every rule satisfied) on held-out trajectories.
    """
    torch.manual_seed(seed)
    sizes = {"depth": 3, **sizes}  # LINN defaults otherwise (d 64, hidden 200 / 64)
    linn = LINN(6, 2, cross=cross, negatives=negatives, **sizes)
    optimiser = torch.optim.Adam(linn.parameters(), lr=1e-3)
    data = torch.Generator().manual_seed(100 + seed)
    for _ in range(steps):
        features, actions = synthetic_system(32, 8, data)
        loss = linn.loss(features, actions)["loss_s2"]
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    features, actions = synthetic_system(512, 8, torch.Generator().manual_seed(7))
    mismatched = features.clone()
    mismatched[:, -1] = features.roll(1, 0)[:, -1]
    linn.eval()
    with torch.no_grad():
        pos = linn.consistency(features, actions)[:, -1]
        neg = linn.consistency(mismatched, actions)[:, -1]
        out = linn.loss(features, actions)
    score = auc(pos, neg)
    floor = torch.sigmoid(torch.tensor(-linn.kappa)).item()
    excess = sum(out[f"r{i}"].item() - floor for i in range(1, 15)) / 14
    return score, excess


def quality_rows(args: argparse.Namespace) -> list[dict]:
    """AUC and regulariser excess per variant, negatives 2 and 0, over seeds (mean, min)."""
    rows = []
    for cross in args.variants:
        for negatives in (2, 0):
            runs = [
                synthetic_quality(cross, negatives, steps=args.quality_steps, seed=seed)
                for seed in range(args.quality_seeds)
            ]
            aucs = [r[0] for r in runs]
            excess = statistics.mean(r[1] for r in runs)
            rows.append(
                dict(
                    section="LINN-S2 quality",
                    case=f"synthetic AUC, negatives={negatives}",
                    cross=cross,
                    auc_mean=statistics.mean(aucs),
                    auc_min=min(aucs),
                    aucs=aucs,
                    reg_excess=excess,
                )
            )
    return rows


def run(args: argparse.Namespace | None = None) -> list[dict]:
    """Runs the LINN section; returns table rows.

    Each row: ``section`` ("LINN-S2"), ``case``, ``cross``, ``median_s``, ``reference``,
    ``reference_s`` (median), ``ratio`` (median over rounds of the per-round ratio; the speed-up
    for ``loop`` rows), ``target`` and ``ok``. Timed calls are interleaved round by round.
    """
    defaults = add_arguments(argparse.ArgumentParser()).parse_args([])
    args = argparse.Namespace(**{**vars(defaults), **vars(args or argparse.Namespace())})
    if args.threads:
        torch.set_num_threads(args.threads)
    batch, steps, depth = args.batch, args.steps, args.depth
    feature_dim, action_dim = 230, 1
    gen = torch.Generator().manual_seed(0)
    features = torch.randn(batch, steps, feature_dim, generator=gen)
    actions = torch.rand(batch, steps, action_dim, generator=gen) * 2 - 1
    med = statistics.median
    clock = time.process_time if args.clock == "cpu" else time.perf_counter

    torchrl = {}
    if not args.no_torchrl:
        model = make_dreamer_v1(obs_dim=5, action_dim=action_dim, horizon=args.horizon)
        data = make_replay_batch(batch, steps, obs_dim=5, action_dim=action_dim)
        starts = make_imagination_starts(batch * steps)
        torchrl = {
            "torchrl world model": lambda: model.world_model_update(data),
            "torchrl actor+value": lambda: model.actor_value_update(starts),
        }
    rows = []

    for cross in args.variants:
        torch.manual_seed(0)
        linn = LINN(feature_dim, action_dim, depth=depth, cross=cross)
        optimiser = torch.optim.SGD(linn.parameters(), lr=1e-2)
        posterior = features.clone().requires_grad_(True)

        def loss_backward(linn=linn):
            linn.zero_grad(set_to_none=True)
            linn.loss(features, actions)["loss_s2"].backward()

        def loop_backward(linn=linn):
            linn.zero_grad(set_to_none=True)
            loop_loss(linn, features, actions).backward()

        def bf16_backward(linn=linn):
            linn.zero_grad(set_to_none=True)
            with torch.autocast("cpu", torch.bfloat16):
                out = linn.loss(features, actions)
            out["loss_s2"].backward()

        def s2_update(linn=linn, optimiser=optimiser):
            optimiser.zero_grad(set_to_none=True)
            linn.loss(features, actions)["loss_s2"].backward()
            nn.utils.clip_grad_norm_(linn.parameters(), 100.0)
            optimiser.step()

        def s2_with_feedback(linn=linn, posterior=posterior, s2_update=s2_update):
            s2_update()
            linn.requires_grad_(False)
            (-torch.log(linn.consistency(posterior, actions)).mean()).backward()
            linn.requires_grad_(True)
            posterior.grad = None

        fns = {"batched": loss_backward}
        if not args.no_loop:
            fns["loop"] = loop_backward
        if args.bf16:
            fns["bf16"] = bf16_backward
        t = interleaved_times(
            fns, args.loop_repeats if not args.no_loop else args.repeats, clock=clock
        )
        rows.append(_row("batched loss fwd+bwd", cross, med(t["batched"]), None, None, None, None))
        if not args.no_loop:
            diff = _check_same_maths(linn, features, actions)
            speedup = med([lo / ba for lo, ba in zip(t["loop"], t["batched"], strict=True)])
            rows.append(
                _row(
                    f"loop loss fwd+bwd (rel. diff {diff:.0e})",
                    cross,
                    med(t["loop"]),
                    "batched",
                    med(t["batched"]),
                    speedup,
                    ">= 10x",
                )
            )
        if args.bf16:
            ratio = med([b / f for b, f in zip(t["bf16"], t["batched"], strict=True)])
            rows.append(
                _row(
                    "batched loss fwd+bwd bf16",
                    cross,
                    med(t["bf16"]),
                    "batched fp32",
                    med(t["batched"]),
                    ratio,
                    None,
                )
            )

        fns = {"s2 update": s2_update, "s2 update + posterior feedback": s2_with_feedback}
        t = interleaved_times({**fns, **torchrl}, args.repeats, clock=clock)
        if torchrl:
            total = [a + b for a, b in zip(*(t[k] for k in torchrl), strict=True)]
            for k in torchrl:
                rows.append(_row(k, f"({cross} run)", med(t[k]), None, None, None, None))
        for case in fns:
            ratio = med([a / b for a, b in zip(t[case], total, strict=True)]) if torchrl else None
            rows.append(
                _row(
                    case,
                    cross,
                    med(t[case]),
                    "torchrl update" if torchrl else None,
                    med(total) if torchrl else None,
                    ratio,
                    "<= 10%",
                )
            )
    if args.quality:
        rows += quality_rows(args)
    return rows


def _row(case, cross, median_s, reference, reference_s, ratio, target) -> dict:
    ok = None
    if ratio is not None and target == ">= 10x":
        ok = ratio >= 10
    elif ratio is not None and target == "<= 10%":
        ok = ratio <= 0.10
    return dict(
        section="LINN-S2",
        case=case,
        cross=cross,
        median_s=median_s,
        reference=reference,
        reference_s=reference_s,
        ratio=ratio,
        target=target,
        ok=ok,
    )


def format_table(rows: list[dict]) -> str:
    """Renders rows as a fixed-width text table."""
    lines = [f"{'case':44s} {'cross':9s} {'median s':>9s} {'ratio':>8s}  target   ok"]
    for r in rows:
        if "auc_mean" in r:
            aucs = " ".join(f"{a:.3f}" for a in r["aucs"])
            lines.append(
                f"{r['case']:44s} {r['cross']:9s} AUC mean {r['auc_mean']:.3f} min "
                f"{r['auc_min']:.3f} ({aucs}); regulariser excess {r['reg_excess']:.3f}"
            )
            continue
        if r["ratio"] is None:
            ratio = ""
        elif r["target"] == ">= 10x" or r["case"].startswith("loop"):
            ratio = f"{r['ratio']:.1f}x"
        else:
            ratio = f"{100 * r['ratio']:.1f}%"
        ok = "" if r["ok"] is None else ("yes" if r["ok"] else "NO")
        lines.append(
            f"{r['case']:44s} {r['cross']:9s} {r['median_s']:9.3f} {ratio:>8s}  "
            f"{r['target'] or '':7s}  {ok}"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    """Standalone entry point: prints the LINN-S2 table."""
    parser = add_arguments(argparse.ArgumentParser(description=__doc__.splitlines()[0]))
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    print(
        f"torch {torch.__version__}, {torch.get_num_threads()} threads, {args.clock} clock; "
        f"medians (shared cores: noisy); B {args.batch}, T {args.steps}, depth {args.depth}, "
        f"H {args.horizon}"
    )
    print(cpu_description())
    print(format_table(run(args)))


if __name__ == "__main__":
    main()
