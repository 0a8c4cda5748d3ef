"""TorchRL's own Dreamer-v1 on the cpu preset's schedule: does it learn where ours does not?

The reference for the learning benchmark: the same loop as ``examples/dreamer_dmwm.py`` (seed
episodes with random actions, then C gradient steps and one collected episode per iteration)
built only from TorchRL's parts (``benchmarks/torchrl_reference.py``: RSSM modules,
``DreamerModelLoss``, ``DreamerActorLoss``, ``DreamerValueLoss``, its sota acting policy with
additive Gaussian noise, ``Collector``, ``SliceSampler`` replay) on state cartpole-swingup.
Prints every episode's training return and the mean action, and an evaluation without
exploration noise every ``--eval-every`` episodes (it still acts from a posterior sample:
TorchRL's ``RSSMPosterior`` always samples).

TorchRL 0.15's ``DreamerModelLoss`` sums the reconstruction error over the last three dims,
which for a ``[B, T, obs]`` vector observation are batch, time and observation: its
``lambda_reco`` is set to ``1 / (B T)`` here, so that the term is a per-step sum over the
observation as in ``DMWMLoss`` (runs before that fix weighed it B·T = 800 times more).

    python benchmarks/torchrl_learning.py --episodes 20
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import torch  # noqa: E402
from torchrl.collectors import Collector  # noqa: E402
from torchrl.data import LazyMemmapStorage, SliceSampler, TensorDictReplayBuffer  # noqa: E402
from torchrl.envs.utils import ExplorationType, set_exploration_type  # noqa: E402

from benchmarks.bench_training import EPISODE, torchrl_env  # noqa: E402
from benchmarks.torchrl_reference import make_dreamer_v1  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=20, help="episodes, seed ones included")
    parser.add_argument("--seed-episodes", type=int, default=5)
    parser.add_argument("--collect-interval", type=int, default=30, help="updates C per episode")
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--batch-length", type=int, default=50)
    parser.add_argument("--horizon", type=int, default=15)
    parser.add_argument("--eval-every", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    reference = make_dreamer_v1(pixels=False, horizon=args.horizon)
    reference.model_loss.lambda_reco = 1.0 / (args.batch_size * args.batch_length)
    env = torchrl_env(reference, state=True, seed=args.seed)
    eval_env = torchrl_env(reference, state=True, seed=args.seed + 1000)
    policy = reference.acting_policy(0.3)
    collector = Collector(
        env,
        policy,
        frames_per_batch=EPISODE,
        total_frames=EPISODE * args.episodes,
        init_random_frames=EPISODE * args.seed_episodes,
        exploration_type=ExplorationType.RANDOM,
    )
    start = time.perf_counter()
    with tempfile.TemporaryDirectory() as scratch:
        buffer = TensorDictReplayBuffer(
            storage=LazyMemmapStorage(100_000, scratch_dir=scratch),
            sampler=SliceSampler(
                slice_len=args.batch_length, end_key=("next", "done"), strict_length=True
            ),
            batch_size=args.batch_size * args.batch_length,
        )
        for index, data in enumerate(collector):
            buffer.extend(data)
            episode = index + 1
            if episode >= args.seed_episodes:
                with set_exploration_type(ExplorationType.RANDOM):
                    for _ in range(args.collect_interval):
                        batch = buffer.sample().reshape(args.batch_size, args.batch_length)
                        reference.full_update(batch)
                collector.update_policy_weights_()
            line = (
                f"episode {episode:3d}  train return {float(data['next', 'reward'].sum()):6.1f}"
                f"  action mean {float(data['action'].mean()):+.2f}"
            )
            if episode % args.eval_every == 0:
                with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
                    rollout = eval_env.rollout(EPISODE, policy)
                line += (
                    f"  | eval return {float(rollout['next', 'reward'].sum()):6.1f}"
                    f"  action mean {float(rollout['action'].mean()):+.2f}"
                )
            print(f"{line}  ({time.perf_counter() - start:.0f} s)", flush=True)
    collector.shutdown()


if __name__ == "__main__":
    main()
