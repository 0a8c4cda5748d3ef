"""Update-cost benchmark of DMWM against TorchRL's Dreamer-v1, every section in one run.

Sections (each also runs standalone, with its own options):

- ``world_model`` (``bench_world_model.py``): System 1 forward + backward + Adam, 16x50 and
  50x64, state and pixels, fp32 and bf16, against TorchRL's ``DreamerModelLoss``;
- ``linn`` (``bench_linn.py``): LINN-S2 loss forward + backward at paper sizes for each cross
  variant, against a per-t loop of the same maths and against TorchRL's Dreamer-v1 update;
- ``imagination`` (``bench_imagination.py``): actor + value update from 3200 starts, H = 30, on
  ``DMWMImaginationEnv`` with and without ``LogicConsistency``, against TorchRL's ``DreamerEnv``.

    python benchmarks/bench_update.py                        # all sections, default options
    python benchmarks/bench_update.py --sections world_model --quick
    python benchmarks/bench_update.py --sections world_model imagination --device cuda
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
# Idle OpenMP threads must not spin: on a shared 2-core machine they slow small ops many-fold.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks import bench_imagination, bench_linn, bench_world_model  # noqa: E402
from benchmarks.torchrl_reference import device_description  # noqa: E402

SECTIONS = {
    "world_model": bench_world_model,
    "linn": bench_linn,
    "imagination": bench_imagination,
}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sections", nargs="+", default=list(SECTIONS), choices=SECTIONS)
    parser.add_argument("--quick", action="store_true", help="world model: 16x50 only")
    parser.add_argument(
        "--device", default="cpu", help="world model and imagination: cpu, cuda, cuda:N"
    )
    args = parser.parse_args(argv)
    print(device_description(args.device))
    for name in args.sections:
        module = SECTIONS[name]
        section_args = module.add_arguments(argparse.ArgumentParser()).parse_args([])
        if name == "world_model":
            section_args.quick = args.quick
        if hasattr(section_args, "device"):  # the LINN section runs on the CPU
            section_args.device = args.device
        rows = module.run(section_args)
        print(f"\n## {name}\n")
        print(module.format_table(rows))


if __name__ == "__main__":
    main()
