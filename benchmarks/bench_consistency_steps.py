"""LogicConsistency's steps alone: the folded operators against LINN's own, per rollout.

Times the transform's ``_step`` over one imagined rollout (``--horizon`` steps from
``--starts`` starts, LINN at its default sizes and ``--depth``) on fixed random latents, so
that nothing but the transform runs: ``fused`` is :class:`FusedConsistency` (the default path),
``linn`` is ``LogicConsistency(fused=False)`` (LINN's operators, ``chain_last`` over a ring
buffer). Variants alternate within each repeat; times are medians, the ratio is the median of
the per-repeat ratios; the largest difference between the two paths' scores is printed too.
Inside a real rollout the steps cost more (caches shared with the world model): see
``bench_imagination.py`` for the share of a whole actor + value update.

    OMP_WAIT_POLICY=ACTIVE python benchmarks/bench_consistency_steps.py --threads 2
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # see bench_imagination.py

import argparse  # noqa: E402
import contextlib  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402

import torch  # noqa: E402
from tensordict import TensorDict  # noqa: E402

from torchrl_dmwm.envs.logic_consistency import STEP_KEY, LogicConsistency  # noqa: E402
from torchrl_dmwm.hardware import cpu_description  # noqa: E402
from torchrl_dmwm.modules.logic import LINN  # noqa: E402

BELIEF, STATE = 200, 30  # the paper's RSSM sizes


def rollout(transform: LogicConsistency, beliefs, states, actions) -> torch.Tensor:
    """Calls ``transform._step`` as ``env.rollout`` would; returns the consistency ``[H, M, 1]``."""
    transform._clear()
    batch, scores = beliefs[0].shape[:1], []
    for t in range(len(actions)):
        root = TensorDict({"belief": beliefs[t], "state": states[t], "action": actions[t]}, batch)
        if t:
            root.set(STEP_KEY, torch.full((*batch, 1), t, dtype=torch.int64))
        following = TensorDict({"belief": beliefs[t + 1], "state": states[t + 1]}, batch)
        transform._step(root, following)
        scores.append(following["logic", "consistency"])
    return torch.stack(scores)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--starts", type=int, default=3200)
    parser.add_argument("--horizon", type=int, default=30)
    parser.add_argument("--depth", type=int, default=30)
    parser.add_argument("--action-dim", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--dtypes", nargs="+", default=["fp32", "bf16"], choices=["fp32", "bf16"])
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    linn = LINN(BELIEF + STATE, args.action_dim, depth=args.depth)
    paths = {"fused": LogicConsistency(linn), "linn": LogicConsistency(linn, fused=False)}
    m, h = args.starts, args.horizon
    beliefs = [torch.randn(m, BELIEF) for _ in range(h + 1)]
    states = [torch.randn(m, STATE) for _ in range(h + 1)]
    actions = [torch.rand(m, args.action_dim) * 2 - 1 for _ in range(h)]
    print(
        f"torch {torch.__version__}, {torch.get_num_threads()} threads "
        f"(OMP_WAIT_POLICY={os.environ['OMP_WAIT_POLICY']}); {m} starts, H {h}, depth "
        f"{args.depth}; seconds per rollout of the transform's steps, medians of {args.repeats}"
    )
    print(cpu_description())
    print(f"{'dtype':6s} {'fused':>8s} {'linn':>8s} {'fused/linn':>11s} {'max |diff|':>11s}")
    for dtype in args.dtypes:
        autocast = (
            torch.autocast("cpu", torch.bfloat16) if dtype == "bf16" else contextlib.nullcontext()
        )
        times = {name: [] for name in paths}
        with torch.no_grad(), autocast:
            scores = {name: rollout(t, beliefs, states, actions) for name, t in paths.items()}
            for repeat in range(args.repeats):
                order = list(paths) if repeat % 2 == 0 else list(reversed(paths))
                for name in order:
                    start = time.perf_counter()
                    rollout(paths[name], beliefs, states, actions)
                    times[name].append(time.perf_counter() - start)
        ratio = statistics.median(f / s for f, s in zip(times["fused"], times["linn"], strict=True))
        diff = (scores["fused"] - scores["linn"]).abs().max().item()
        print(
            f"{dtype:6s} {statistics.median(times['fused']):8.3f} "
            f"{statistics.median(times['linn']):8.3f} {ratio:10.2f}x {diff:11.2e}"
        )


if __name__ == "__main__":
    main()
