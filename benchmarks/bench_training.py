"""End-to-end training throughput: env steps per second of one iteration of Algorithm 1.

One iteration = collect one episode with the exploration policy (1000 env steps of
cartpole-swingup at action repeat 8), add it to the replay buffer, then ``C`` gradient steps of
every part. Two loops, same sizes, one after the other in the same run (so run it on a quiet
machine: unlike the update benchmarks, the loops are not interleaved):

- **ours**: ``examples/dreamer_dmwm.py`` itself (a subprocess per algorithm), which logs the
  time of every iteration (``train/iteration_env_steps_per_s``);
- **TorchRL**: the same loop from TorchRL's own parts only, as its sota Dreamer script builds
  it: ``DMControlEnv`` + ``FrameSkipTransform`` + ``ToTensorImage`` + a resize to 64x64
  (``F.interpolate``, bilinear with antialiasing, standing in for TorchRL's ``Resize``, which
  needs torchvision), TorchRL's
  ``Collector`` with the sota real-world policy (encoder → posterior → actor → prior, additive
  Gaussian noise), ``LazyMemmapStorage`` + ``SliceSampler`` replay, and per gradient step
  ``DreamerModelLoss`` + ``DreamerActorLoss`` + ``DreamerValueLoss`` with their Adam optimisers
  (``benchmarks/torchrl_reference.py``).

The script runs ``algo=dreamer`` (same work as TorchRL's loop plus LINN trained on the side) and
``algo=dmwm_ac`` (plus both S2 → S1 feedback terms at the paper's weight 1; the cpu preset has
0.1 / 0); fp32 unless ``--bf16`` (ours only: TorchRL's loop stays fp32). Both sides follow the
random seed episode with ``C`` updates that are not timed (first calls), then time ``N``
iterations. Each iteration is split into its updates (seconds per update) and the rest
(collection and bookkeeping), so the table also gives the ratio at the presets' ``C`` (cpu 30,
paper 100) as derived from the measured parts, without running hundreds of updates.

Our script runs its default ``cpu`` preset under the given sizes (with its entropy bonus, replay
value loss, Adam-trained LINN with 4 negatives and 256 imagination-feedback starts: work that
TorchRL's loop does not do); ``--preset paper`` runs Table 3's settings instead, the comparison
to make at the paper's sizes.

    python benchmarks/bench_training.py --iterations 2 --collect-interval 5 --threads 1 --render-64
    python benchmarks/bench_training.py --batch-size 50 --batch-length 64 --horizon 30 --depth 30 \
        --iterations 1 --collect-interval 5 --threads 1 --render-64 --preset paper
"""

from __future__ import annotations

import argparse
import csv
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import torch  # noqa: E402
from dm_control import suite  # noqa: E402
from torchrl.collectors import Collector  # noqa: E402
from torchrl.data import (  # noqa: E402
    LazyMemmapStorage,
    SliceSampler,
    TensorDictReplayBuffer,
    Unbounded,
)
from torchrl.envs import (  # noqa: E402
    CatTensors,
    Compose,
    DMControlEnv,
    DMControlWrapper,
    DoubleToFloat,
    FrameSkipTransform,
    InitTracker,
    ObservationTransform,
    RewardSum,
    ToTensorImage,
    TransformedEnv,
)
from torchrl.envs.utils import ExplorationType  # noqa: E402

from benchmarks.torchrl_reference import make_dreamer_v1  # noqa: E402
from torchrl_dmwm.hardware import cpu_description  # noqa: E402

ACTION_REPEAT = 8
EPISODE = 1000 // ACTION_REPEAT  # agent steps per episode


class ResizeFloat(ObservationTransform):
    """``[3, H, W]`` float pixels to ``[3, size, size]`` (what TorchRL's ``Resize`` does)."""

    def __init__(self, size: int = 64):
        super().__init__(in_keys=["pixels"], out_keys=["pixels"])
        self.size = size

    def _apply_transform(self, pixels: torch.Tensor) -> torch.Tensor:
        out = torch.nn.functional.interpolate(
            pixels.unsqueeze(0), size=(self.size, self.size), mode="bilinear", antialias=True
        )
        return out.squeeze(0)

    def _reset(self, tensordict, tensordict_reset):
        return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec):
        observation_spec["pixels"] = Unbounded(
            shape=(3, self.size, self.size), device=observation_spec.device
        )
        return observation_spec


def torchrl_env(reference, *, state: bool, render_64: bool, seed: int = 0) -> TransformedEnv:
    """cartpole-swingup the TorchRL sota way: frame skip, then ToTensorImage + resize (pixels).

    With ``render_64`` dm_control renders at 64x64 (``DMControlWrapper``'s ``render_kwargs``;
    ``DMControlEnv`` would pass them to the task) instead of its default 240x320.
    """
    if render_64 and not state:
        size = {"height": 64, "width": 64}
        base = DMControlWrapper(
            suite.load("cartpole", "swingup"),
            from_pixels=True,
            pixels_only=True,
            render_kwargs=size,
        )
    else:
        base = DMControlEnv("cartpole", "swingup", from_pixels=not state, pixels_only=True)
    transforms = [FrameSkipTransform(ACTION_REPEAT)]
    if not state:
        transforms += [ToTensorImage()] + ([] if render_64 else [ResizeFloat(64)])
    env = TransformedEnv(base, Compose(*transforms, InitTracker(), RewardSum(), reference.primer()))
    if state:
        env.append_transform(DoubleToFloat())
        env.append_transform(CatTensors(["position", "velocity"], "observation", sort=False))
    env.set_seed(seed)
    return env


def torchrl_loop(args: argparse.Namespace, scratch: Path) -> dict[str, list[float]]:
    """Seconds of each iteration of the TorchRL-only loop: whole, collection, per update.

    As the script does, the random seed episode is followed by ``C`` updates; that first
    iteration (first calls, random actions) is not timed, on either side.
    """
    reference = make_dreamer_v1(pixels=not args.state, horizon=args.horizon)
    env = torchrl_env(reference, state=args.state, render_64=args.render_64)
    collector = Collector(
        env,
        reference.acting_policy(),
        frames_per_batch=EPISODE,
        total_frames=EPISODE * (args.iterations + 1),
        init_random_frames=EPISODE,
        exploration_type=ExplorationType.RANDOM,
    )
    buffer = TensorDictReplayBuffer(
        storage=LazyMemmapStorage(100_000, scratch_dir=scratch),
        sampler=SliceSampler(
            slice_len=args.batch_length, end_key=("next", "done"), strict_length=True
        ),
        batch_size=args.batch_size * args.batch_length,
    )
    times = {"iteration": [], "collection": [], "update": []}
    start = time.perf_counter()
    for index, data in enumerate(collector):
        buffer.extend(data)
        update_start = time.perf_counter()
        for _ in range(args.collect_interval):  # the losses set their own exploration types
            batch = buffer.sample().reshape(args.batch_size, args.batch_length)
            reference.full_update(batch)
        collector.update_policy_weights_()
        end = time.perf_counter()
        if index > 0:  # the first episode is the random seed episode
            times["iteration"].append(end - start)
            times["collection"].append(update_start - start)
            times["update"].append((end - update_start) / args.collect_interval)
        start = time.perf_counter()
    collector.shutdown()
    return times


def script_loop(args: argparse.Namespace, algo: str, run_dir: Path) -> dict[str, list[float]]:
    """Seconds of each iteration of ``examples/dreamer_dmwm.py``, read from its csv logs.

    Whole (``iteration_time_s``), per update (``update_time_s``) and the rest, collection and
    bookkeeping; the first iteration (the random seed episode and its updates) is left out.
    """
    overrides = [
        f"preset={args.preset}",
        f"algo={algo}",
        f"obs={'state' if args.state else 'pixels'}",
        f"hydra.run.dir={run_dir}",
        "seed_episodes=1",
        "replay_size=100000",  # the paper preset's 1e6 frames would be a 12 GB memmap
        f"total_env_steps={1000 * (args.iterations + 1)}",
        f"collect_interval={args.collect_interval}",
        f"batch_size={args.batch_size}",
        f"batch_length={args.batch_length}",
        f"imagination_horizon={args.horizon}",
        f"linn.depth={args.depth}",
        "eval_every=1000",
        "checkpoint_every=1000",
        "eval_episodes=1",
        "consistency_horizons=[5]",
        "logger=csv",
        "progress=false",
        f"bf16={str(args.bf16).lower()}",
        "device=cpu",  # TorchRL's loop here is built on the CPU (device=auto would take a GPU)
    ]
    if algo == "dmwm_ac":  # the paper's DMWM-AC: both feedback terms (the cpu preset has 0.1 / 0)
        overrides += ["feedback.posterior=1", "feedback.imagination=1"]
    env = {**os.environ, "OMP_NUM_THREADS": str(torch.get_num_threads())}
    subprocess.run(
        [sys.executable, str(ROOT / "examples" / "dreamer_dmwm.py"), *overrides],
        check=True,
        env=env,
        capture_output=True,
        text=True,
    )
    logs = run_dir / "logs" / "scalars" / "train"
    columns = {}
    for name in ("iteration", "update"):
        with (logs / f"{name}_time_s.csv").open() as f:
            columns[name] = [float(row[1]) for row in csv.reader(f)][1:]
    collection = [
        whole - args.collect_interval * update
        for whole, update in zip(columns["iteration"], columns["update"], strict=True)
    ]
    return {**columns, "collection": collection}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--iterations", type=int, default=3, help="timed iterations per loop")
    parser.add_argument("--collect-interval", type=int, default=5, help="updates C per episode")
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--batch-length", type=int, default=50)
    parser.add_argument("--horizon", type=int, default=15, help="imagination horizon H")
    parser.add_argument("--depth", type=int, default=10, help="LINN depth α")
    parser.add_argument("--state", action="store_true", help="state observations, not pixels")
    parser.add_argument("--bf16", action="store_true", help="bf16 autocast in our script")
    parser.add_argument(
        "--render-64", action="store_true", help="TorchRL's env renders at 64x64, not 240x320"
    )
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument(
        "--preset",
        default="cpu",
        choices=["cpu", "paper"],
        help="our script's preset under the sizes above (paper: Table 3's LINN, KL and "
        "actor-critic settings, the imagination feedback from all B * L starts)",
    )
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory() as scratch:
        scratch = Path(scratch)
        times = {
            "TorchRL Dreamer-v1 loop": torchrl_loop(args, scratch / "torchrl"),
            "dreamer_dmwm.py algo=dreamer": script_loop(args, "dreamer", scratch / "dreamer"),
            "dreamer_dmwm.py algo=dmwm_ac": script_loop(args, "dmwm_ac", scratch / "dmwm_ac"),
        }
    obs = "state" if args.state else "pixels"
    size = "64x64" if args.render_64 else "240x320"
    render = "" if args.state else f", TorchRL renders at {size}"
    print(
        f"cartpole-swingup {obs}, B {args.batch_size} L {args.batch_length} H {args.horizon} "
        f"α {args.depth}, C {args.collect_interval} updates per 1000-step episode, "
        f"{args.threads} threads{', ours bf16' if args.bf16 else ''}, our preset {args.preset}"
        f"{render}; medians of "
        f"{args.iterations} iterations after the seed episode's"
    )
    print(cpu_description())
    medians = {
        name: {part: statistics.median(values) for part, values in parts.items()}
        for name, parts in times.items()
    }
    base = medians["TorchRL Dreamer-v1 loop"]
    derived = [c for c in (30, 100) if c != args.collect_interval]

    def at(m: dict, c: int) -> float:
        """Seconds of an iteration with ``c`` updates, from the measured parts."""
        return m["collection"] + c * m["update"]

    header = ["loop", "s / iteration", "env steps / s", "vs TorchRL", "collection s"]
    header += ["s / update"] + [f"vs TorchRL at C {c} (derived)" for c in derived]
    print("| " + " | ".join(header) + " |")
    print("|" + "---|" * len(header))
    for name, m in medians.items():
        row = [name, f"{m['iteration']:.1f}", f"{1000 / m['iteration']:.1f}"]
        row += [f"{base['iteration'] / m['iteration']:.2f}x", f"{m['collection']:.1f}"]
        row += [f"{m['update']:.2f}"] + [f"{at(base, c) / at(m, c):.2f}x" for c in derived]
        print("| " + " | ".join(row) + " |")


if __name__ == "__main__":
    main()
