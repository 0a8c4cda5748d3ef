"""World-model update cost: DMWMWorldModel against TorchRL's own Dreamer-v1, same run.

One update = forward on a ``[B, T]`` replay sample, the S1 loss (KL with free nats,
reconstruction, reward), backward, grad clip 100 and an Adam step. TorchRL's side is its
``DreamerModelLoss`` on its ``RSSMRollout`` / ``ObsEncoder`` / ``ObsDecoder`` / ``MLP`` modules
(``benchmarks/torchrl_reference.py``); ours is :class:`~torchrl_dmwm.DMWMLoss` with every logic
weight at 0 (so LINN is not evaluated: the System 1 cost only) on :class:`DMWMWorldModel`, at
the paper's sizes. bf16 runs under ``torch.autocast(<device type>, torch.bfloat16)`` with
channels_last convolutions; its loss values are compared with the fp32 ones on the same batch
and noise.
TorchRL's update is also timed under bf16 autocast (its sota Dreamer config's ``use_autocast``):
the ``speedup`` column is against TorchRL fp32 (issue 6's baseline), the note of our bf16 row
gives the same-precision ratio.

    python benchmarks/bench_world_model.py               # 16x50 and 50x64, state and pixels
    python benchmarks/bench_world_model.py --quick       # 16x50 only
    python benchmarks/bench_world_model.py --obs state --threads 1 --repeats 6
    python benchmarks/bench_world_model.py --obs pixels --device cuda   # on a GPU

The four variants are timed round by round (TorchRL fp32 / bf16, ours fp32 / bf16, then
again), medians over
``--repeats`` rounds (5x that for state, 2x for 16x50 pixels), so all see the same load.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
from functools import partial
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # idle OpenMP threads must not spin
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import torch  # noqa: E402
from tensordict import TensorDict  # noqa: E402

from benchmarks.torchrl_reference import (  # noqa: E402
    device_description,
    interleaved_times,
    make_dreamer_v1,
    make_replay_batch,
    synced_clock,
)
from torchrl_dmwm import LINN, DMWMLoss, DMWMOptimizers, DMWMWorldModel  # noqa: E402

MODEL_TERMS = ("loss_model_dyn", "loss_model_rep", "loss_model_reco", "loss_model_reward")


def add_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    parser.add_argument("--quick", action="store_true", help="16x50 only")
    parser.add_argument("--obs", choices=("both", "state", "pixels"), default="both")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--device", default="cpu", help="cpu, cuda, cuda:N")
    return parser


def our_batch(reference: TensorDict, pixels: bool) -> TensorDict:
    """TorchRL's synthetic batch with pixels as uint8, the way the env and buffer store them."""
    batch = reference.exclude("pixels", "observation", "state", "belief").clone()
    key = ("next", "pixels") if pixels else ("next", "observation")
    value = reference.get(key)
    batch.set(key, (value * 255).to(torch.uint8) if pixels else value)
    return batch


def our_update(pixels: bool, device: torch.device):
    """DMWM System 1 update at paper sizes; returns ``(step_fn(bf16) -> losses, loss)``."""
    world_model = DMWMWorldModel((3, 64, 64) if pixels else (5,), 1).to(device)
    linn = LINN(world_model.feature_dim, 1).to(device)
    loss = DMWMLoss(
        world_model,
        linn,
        logic_weight=0.0,
        feedback_posterior_weight=0.0,
        feedback_imagination_weight=0.0,
    )
    optim = DMWMOptimizers(loss)

    def step(batch: TensorDict, bf16: bool) -> TensorDict:
        with torch.autocast(device.type, torch.bfloat16, enabled=bf16):
            losses = loss(batch)
        optim.step(losses)
        return losses.detach()

    return step, loss


def torchrl_bf16(reference, data: TensorDict) -> TensorDict:
    """TorchRL's world-model update under bf16 autocast (its sota config's ``use_autocast``)."""
    with torch.autocast(data.device.type, torch.bfloat16):
        return reference.world_model_update(data)


def run(args: argparse.Namespace | None = None) -> list[dict]:
    args = args or add_arguments(argparse.ArgumentParser()).parse_args([])
    torch.set_num_threads(args.threads)
    device = torch.device(getattr(args, "device", "cpu"))
    sizes = [(16, 50)] if args.quick else [(16, 50), (50, 64)]
    rows = []
    for pixels in {"both": (False, True), "state": (False,), "pixels": (True,)}[args.obs]:
        reference = make_dreamer_v1(pixels=pixels, device=device)
        step, loss = our_update(pixels, device)
        for batch_size, steps in sizes:
            data = make_replay_batch(batch_size, steps, pixels=pixels).to(device)
            ours = our_batch(data, pixels)
            # cheap cases get more rounds: their ratios are the noisiest
            rounds = args.repeats * (5 if not pixels else 2 if batch_size == 16 else 1)
            times = interleaved_times(
                {
                    "torchrl": partial(reference.world_model_update, data),
                    "torchrl_bf16": partial(torchrl_bf16, reference, data),
                    "fp32": partial(step, ours, False),
                    "bf16": partial(step, ours, True),
                },
                rounds,
                clock=synced_clock(device),
            )
            torchrl_s, torchrl_bf16_s, fp32_s, bf16_s = (
                statistics.median(times[k]) for k in ("torchrl", "torchrl_bf16", "fp32", "bf16")
            )
            # loss agreement: same parameters, batch and noise, with and without bf16
            loss.eval()
            with torch.no_grad():
                torch.manual_seed(0)
                exact = loss(ours)
                torch.manual_seed(0)
                with torch.autocast(device.type, torch.bfloat16):
                    rounded = loss(ours)
            loss.train()
            rel = max(
                abs(rounded[k].item() - exact[k].item()) / max(abs(exact[k].item()), 1e-6)
                for k in MODEL_TERMS
            )
            obs = "pixels" if pixels else "state"
            base = float(torchrl_s)
            same_precision = f"{float(torchrl_bf16_s) / float(bf16_s):.2f}x TorchRL bf16"
            for name, seconds, note in (
                ("TorchRL DreamerModelLoss fp32", base, ""),
                ("TorchRL DreamerModelLoss bf16", float(torchrl_bf16_s), ""),
                ("DMWM S1 fp32", float(fp32_s), ""),
                ("DMWM S1 bf16", float(bf16_s), f"{same_precision}, loss rel. diff {rel:.1e}"),
            ):
                rows.append(
                    {
                        "section": "world model",
                        "case": f"{batch_size}x{steps} {obs}",
                        "variant": name,
                        "seconds": seconds,
                        "speedup_vs_torchrl_fp32": base / seconds,
                        "note": note,
                    }
                )
    return rows


def format_table(rows: list[dict]) -> str:
    lines = [
        "| case | variant | s / update | speed-up vs TorchRL fp32 | note |",
        "|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['case']} | {r['variant']} | {r['seconds']:.3f} | "
            f"{r['speedup_vs_torchrl_fp32']:.2f}x | {r['note']} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    args = add_arguments(argparse.ArgumentParser(description=__doc__.splitlines()[0]))
    args = args.parse_args(argv)
    print(device_description(args.device))
    print(format_table(run(args)))


if __name__ == "__main__":
    main()
