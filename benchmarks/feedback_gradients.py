"""How hard does System 2 pull on System 1 in a finished run? Gradient norms of the feedback.

DMWM's S2 → S1 feedback (Eq. 15-16; ``DMWMLoss``'s ``loss_feedback_posterior`` and
``loss_feedback_imagination``) reaches System 1 only through the gradient of LINN's consistency
``C = σ(κ cos(φ, T))``. Once LINN scores a trajectory at its ceiling (``cos = 1``, so
``C = σ(κ)``, 0.731 at κ = 1) that gradient vanishes, whatever the loss's weight. This script
loads a run's last checkpoint (its trained world model, LINN and actor) and replay slices, and
prints, for each loss term at weight 1, the norm of its gradient on the world model's
parameters next to that of System 1's own loss (KL + reconstruction + reward), their ratio and
the cosine between the feedback's gradient and System 1's, and the consistencies the feedback
sees. A ratio near 0 means the feedback at the run's weight (``feedback.posterior`` /
``feedback.imagination`` in its config) barely moves System 1: ``algo=dmwm_ac`` then trains
like ``algo=dreamer``.

LINN runs in training mode (random AND / OR input swap), as ``DMWMLoss`` uses it in the
training script; ``--linn-mode eval`` keeps the operators' input order, which is how runs made
from commit 5a1ef00 to 8710f07 trained it (TorchRL's ``TransformedEnv`` had put it in eval mode).
``--retrain-linn SETTING`` swaps the run's LINN for a fresh one trained on the run's posterior
features with a setting of ``benchmarks/linn_on_replay.py`` (e.g. ``"adam 1e-3, neg 4, κ 5"``):
how hard would a LINN with another setting pull on the same System 1?

    python benchmarks/feedback_gradients.py runs/ci100/cartpole-swingup_dmwm_ac_s2 --slices 16
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import torch  # noqa: E402
from omegaconf import OmegaConf  # noqa: E402

from benchmarks.linn_on_replay import (  # noqa: E402
    SETTINGS,
    posterior_slices,
    replay_slices,
    train_linn,
)
from torchrl_dmwm import DMWMLoss  # noqa: E402

#: System 1's own loss terms (``DMWMLoss``; the continuation term only with that head)
S1_TERMS = ("loss_model_dyn", "loss_model_rep", "loss_model_reco", "loss_model_reward")
FEEDBACK_TERMS = ("loss_feedback_posterior", "loss_feedback_imagination")


def feedback_loss(agent, config, *, starts: int | None) -> DMWMLoss:
    """``DMWMLoss`` of the run's world model and LINN with both feedback weights at 1."""
    return DMWMLoss(
        agent.world_model,
        agent.linn,
        free_nats=config.world_model.free_nats,
        dyn_weight=config.world_model.dyn_weight,
        rep_weight=config.world_model.rep_weight,
        feedback_posterior_weight=1.0,
        feedback_imagination_weight=1.0,
        feedback_posterior_depth=config.feedback.posterior_depth,
        imagination_horizon=config.imagination_horizon,
        imagination_starts=starts,
        actor=agent.actor,
    )


def gradient_norms(loss: DMWMLoss, batch) -> dict[str, float]:
    """Gradient norms on the world model of S1's loss and of each feedback term, and more.

    Returns the norms (``s1``, one per feedback term), each term's ratio to ``s1`` and cosine
    with S1's gradient, the loss values and the consistencies the feedback terms see.
    """
    params = [p for p in loss.world_model.parameters() if p.requires_grad]
    losses = loss(batch)
    terms = {"s1": sum(losses[k] for k in S1_TERMS + ("loss_model_continue",) if k in losses)}
    terms.update({k: losses[k] for k in FEEDBACK_TERMS})
    flat = {}
    for name, value in terms.items():
        grads = torch.autograd.grad(value, params, retain_graph=True, allow_unused=True)
        grads = [
            g if g is not None else torch.zeros_like(p) for g, p in zip(grads, params, strict=True)
        ]
        flat[name] = torch.cat([g.flatten() for g in grads])
    out = {"s1_norm": flat["s1"].norm().item(), "s1_loss": terms["s1"].item()}
    for name in FEEDBACK_TERMS:
        norm = flat[name].norm().item()
        out[f"{name}_norm"] = norm
        out[f"{name}_ratio"] = norm / out["s1_norm"]
        cosine = torch.nn.functional.cosine_similarity(flat[name], flat["s1"], dim=0)
        out[f"{name}_cosine"] = cosine.item()
        out[f"{name}_loss"] = terms[name].item()
    out["consistency_posterior"] = losses["consistency_posterior"].item()
    out["consistency_imagination"] = losses["consistency_imagination"].item()
    out["ceiling"] = torch.sigmoid(torch.tensor(float(loss.linn.kappa))).item()
    return out


def format_rows(run: Path, weights: dict[str, float], stats: dict[str, float]) -> str:
    """One line per feedback term: norms, ratio, cosine, the run's weight, consistency."""
    consistency = {
        "loss_feedback_posterior": stats["consistency_posterior"],
        "loss_feedback_imagination": stats["consistency_imagination"],
    }
    lines = [
        f"{run}: S1 loss {stats['s1_loss']:.3f}, |grad S1| {stats['s1_norm']:.3g}; "
        f"LINN ceiling σ(κ) = {stats['ceiling']:.3f}",
        "| term (weight 1) | loss | grad norm | / S1's | cosine with S1's | run's weight | "
        "consistency |",
        "|---|---|---|---|---|---|---|",
    ]
    for name in FEEDBACK_TERMS:
        lines.append(
            f"| {name} | {stats[f'{name}_loss']:.4f} | {stats[f'{name}_norm']:.3g} | "
            f"{stats[f'{name}_ratio']:.2e} | {stats[f'{name}_cosine']:+.3f} | "
            f"{weights[name]:g} | {consistency[name]:.4f} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", type=Path, help="run dirs of examples/dreamer_dmwm.py")
    parser.add_argument("--slices", type=int, default=16, help="replay slices (the batch B)")
    parser.add_argument("--length", type=int, default=None, help="slice length (run's L)")
    parser.add_argument("--starts", type=int, default=None, help="imagination starts (run's)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument(
        "--linn-mode", choices=("train", "eval"), default="train", help="LINN's module mode"
    )
    parser.add_argument(
        "--retrain-linn",
        choices=list(SETTINGS),
        default=None,
        metavar="SETTING",
        help="measure with a fresh LINN trained with this linn_on_replay.py setting",
    )
    parser.add_argument("--retrain-steps", type=int, default=500, help="its LINN updates")
    parser.add_argument("--retrain-slices", type=int, default=512, help="its training slices")
    args = parser.parse_args(argv)
    if args.slices < 1 or args.threads < 1 or args.retrain_steps < 0 or args.retrain_slices < 1:
        parser.error("--slices, --threads, --retrain-slices must be >= 1, --retrain-steps >= 0")
    torch.set_num_threads(args.threads)
    for run in args.runs:
        config = OmegaConf.load(run / "config.yaml")
        length = args.length or config.batch_length
        retrain = args.retrain_linn is not None
        # a retrained LINN learns on other episodes than the measured batch's
        agent, batch = replay_slices(
            run, args.slices, length, args.seed, "test" if retrain else "all"
        )
        linn_name = "the run's LINN"
        if retrain:
            _, features, actions = posterior_slices(
                run, args.retrain_slices, length, args.seed + 1, episodes="train"
            )
            setting = SETTINGS[args.retrain_linn]
            agent.linn = train_linn(
                agent, features, actions, setting, args.retrain_steps, args.slices, args.seed
            )
            linn_name = f"a LINN retrained with {args.retrain_linn!r}"
        agent.linn.train(args.linn_mode == "train")
        starts = args.starts if args.starts is not None else config.feedback.imagination_starts
        torch.manual_seed(args.seed)
        stats = gradient_norms(feedback_loss(agent, config, starts=starts), batch)
        dmwm = config.algo != "dreamer"
        weights = {
            "loss_feedback_posterior": config.feedback.posterior if dmwm else 0.0,
            "loss_feedback_imagination": config.feedback.imagination if dmwm else 0.0,
        }
        print(f"{linn_name} in {args.linn_mode} mode")
        print(format_rows(run, weights, stats), end="\n\n")


if __name__ == "__main__":
    main()
