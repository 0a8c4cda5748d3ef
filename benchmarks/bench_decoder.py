"""Pixel decoder forward + backward: TorchRL's ``ObsDecoder`` against ``PixelDecoder``, same run.

``PixelDecoder`` wraps TorchRL's Dreamer-v1 ``ObsDecoder`` with its parameters and rewrites two
kinds of layer exactly (``torchrl_dmwm/modules/observation.py``): the first transposed
convolution (on a 1x1 map) as a GEMM, and with ``subpixel`` the 6x6 stride-2 ones as a
convolution and a pixel shuffle. One call = decode ``B x T`` latents, the squared error to a
target, backward. The variants are timed round by round (interleaved), medians over
``--repeats`` rounds:

- ``torchrl``: ``ObsDecoder`` as TorchRL runs it (NCHW, transposed convolutions throughout);
- ``ours, no sub-pixel``: ``PixelDecoder(subpixel=False)`` (GEMM first layer, channels-last);
- ``ours``: ``PixelDecoder()``, the default.

    python benchmarks/bench_decoder.py --threads 1
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # idle OpenMP threads must not spin
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402
from torchrl.modules import ObsDecoder  # noqa: E402

from benchmarks.torchrl_reference import interleaved_times  # noqa: E402
from torchrl_dmwm.hardware import cpu_description  # noqa: E402
from torchrl_dmwm.modules.observation import PixelDecoder  # noqa: E402

STATE_DIM, BELIEF_DIM = 30, 200  # Dreamer-v1 / Table 3


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--batch-length", type=int, default=50)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    decoder = PixelDecoder(latent_dim=STATE_DIM + BELIEF_DIM)
    plain = PixelDecoder(latent_dim=STATE_DIM + BELIEF_DIM, subpixel=False)
    plain.load_state_dict(decoder.state_dict())
    torchrl = ObsDecoder(channels=32, latent_dim=STATE_DIM + BELIEF_DIM)  # its own ReLUs
    torchrl.load_state_dict(decoder.decoder.state_dict())
    lead = (args.batch_size, args.batch_length)
    state, belief = torch.randn(*lead, STATE_DIM), torch.randn(*lead, BELIEF_DIM)
    target = torch.rand(*lead, 3, 64, 64) - 0.5
    variants = {
        "torchrl ObsDecoder": lambda: torchrl(state, belief),
        "ours, no sub-pixel": lambda: plain(state, belief),
        "ours": lambda: decoder(state, belief),
    }
    reference = variants["torchrl ObsDecoder"]().detach()
    for name, fn in variants.items():  # the same values, or the timings mean nothing
        torch.testing.assert_close(fn().detach(), reference, atol=1e-4, rtol=1e-4, msg=name)

    def update(fn):
        def call():
            F.mse_loss(fn(), target).backward()
            for module in (torchrl, plain, decoder):
                module.zero_grad(set_to_none=True)

        return call

    times = interleaved_times({n: update(fn) for n, fn in variants.items()}, args.repeats)
    print(f"{cpu_description()}; {args.threads} threads, {lead[0]}x{lead[1]} frames")
    print("| variant | s / forward + backward | speed-up vs TorchRL |")
    print("|---|---|---|")
    base = statistics.median(times["torchrl ObsDecoder"])
    for name, values in times.items():
        median = statistics.median(values)
        print(f"| {name} | {median:.3f} | {base / median:.2f}x |")


if __name__ == "__main__":
    main()
