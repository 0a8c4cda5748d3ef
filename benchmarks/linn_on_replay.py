"""LINN trained on a finished run's real posterior features: which settings avoid the collapse?

With the paper's settings (SGD lr 1e-2, no negatives, κ = 1) the learning runs' consistency sat
at σ(1) = 0.731 at every horizon: LINN had collapsed to ``IMPLY ≡ T``. This script isolates
System 2 from the rest of training: it loads a run's last checkpoint and replay buffer, filters
replay slices through the frozen world model (posterior features, exactly what ``DMWMLoss``
trains LINN on), then trains a fresh LINN per setting for the same number of steps and scores
it on slices of held-out episodes (every third; none of their transitions is trained on) with
:func:`~torchrl_dmwm.evaluation.logic_discrimination` (AUC of the true last transition against
a mismatched next state; 0.5 = collapsed) and the regulariser excess (mean ``r_i - σ(-κ)``,
0 = every law holds). Two AUCs: against another slice's state (``AUC batch``) and against an
earlier state of the same slice (``AUC traj``, told apart only by the dynamics);
``linn.negatives_from="trajectory"`` trains on the second kind. Numbers measured before the
forty-sixth session scored slices drawn from the training episodes (in-sample).

    python benchmarks/linn_on_replay.py /tmp/runs/swingup_dreamer_s0 --steps 1000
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
from torchrl.data import LazyMemmapStorage, SliceSampler, TensorDictReplayBuffer  # noqa: E402

from torchrl_dmwm import LINN, DMWMAgent  # noqa: E402
from torchrl_dmwm.evaluation import (  # noqa: E402
    filter_posterior,
    logic_discrimination,
    regulariser_satisfaction,
)

_PAPER = dict(
    optimizer="sgd", lr=1e-2, negatives=0, negatives_from="batch", kappa=1.0, embed_hidden=200
)
#: name -> LINN training setting; the first one is the paper's.
SETTINGS = {
    "paper: sgd 1e-2": _PAPER,
    "sgd 1e-2, neg 4": {**_PAPER, "negatives": 4},
    "adam 1e-3": {**_PAPER, "optimizer": "adam", "lr": 1e-3},
    "adam 1e-3, neg 4": {**_PAPER, "optimizer": "adam", "lr": 1e-3, "negatives": 4},
    "adam 1e-3, neg 4 traj": {
        **_PAPER,
        "optimizer": "adam",
        "lr": 1e-3,
        "negatives": 4,
        "negatives_from": "trajectory",
    },
    "adam 1e-3, neg 4, κ 5": {
        **_PAPER,
        "optimizer": "adam",
        "lr": 1e-3,
        "negatives": 4,
        "kappa": 5.0,
    },
    "adam 1e-3, neg 4, emb 64": {
        **_PAPER,
        "optimizer": "adam",
        "lr": 1e-3,
        "negatives": 4,
        "embed_hidden": 64,
    },
}


#: every HELD_OUT_EVERY-th episode (by trajectory id) is held out of LINN's training slices
HELD_OUT_EVERY = 3
EPISODES = ("all", "train", "test")


def replay_slices(run_dir: Path, count: int, length: int, seed: int, episodes: str = "all"):
    """The run's trained agent and ``count`` replay slices of ``length`` steps, ``[count, length]``.

    ``episodes="test"`` draws the slices from every :data:`HELD_OUT_EVERY`-th episode only (by
    trajectory id), ``"train"`` from the others: the two never share a transition. The replay
    files are read into a scratch copy: the run's own stay untouched.
    """
    if episodes not in EPISODES:
        raise ValueError(f"episodes must be one of {EPISODES}, got {episodes!r}.")
    checkpoint = torch.load(
        run_dir / "checkpoints" / "last.pt", map_location="cpu", weights_only=False
    )
    agent = DMWMAgent.from_checkpoint(checkpoint["agent"])
    capacity = int(checkpoint["config"]["replay_size"])  # loads() needs the run's capacity
    with tempfile.TemporaryDirectory() as scratch:
        buffer = TensorDictReplayBuffer(
            storage=LazyMemmapStorage(capacity, scratch_dir=scratch),
            sampler=SliceSampler(slice_len=length, end_key=("next", "done"), strict_length=True),
            batch_size=count * length,
        )
        buffer.loads(run_dir / "replay")
        torch.manual_seed(seed)
        picked, found = [], 0
        for _ in range(100):  # slices of the other episodes are drawn and dropped
            batch = buffer.sample(count * length).reshape(count, length)
            held_out = batch["collector", "traj_ids"][:, 0] % HELD_OUT_EVERY == 0
            keep = {"all": slice(None), "test": held_out, "train": ~held_out}[episodes]
            picked.append(batch[keep].clone())
            found += picked[-1].shape[0]
            if found >= count:
                break
        else:
            raise ValueError(f"{run_dir}: too few {episodes} episodes for {count} slices.")
    batch = torch.cat(picked)[:count]
    batch.set("is_init", torch.zeros(count, length, 1, dtype=torch.bool))
    return agent, batch


def posterior_slices(run_dir: Path, count: int, length: int, seed: int, episodes: str = "all"):
    """``count`` replay slices of ``length`` steps as posterior features and actions."""
    agent, batch = replay_slices(run_dir, count, length, seed, episodes)
    features = filter_posterior(agent.world_model, batch).get(("next", "features"))
    return agent, features, batch.get("action")[:, 1:]


def train_linn(agent, features, actions, setting: dict, steps: int, batch: int, seed: int) -> LINN:
    """A fresh LINN of the run's size, trained with ``setting`` for ``steps`` steps."""
    torch.manual_seed(seed)
    linn = agent.linn
    fresh = LINN(
        linn.feature_dim,
        linn.action_dim,
        logic_dim=linn.logic_dim,
        depth=linn.depth,
        cross=linn.cross_type,
        negatives=setting["negatives"],
        negatives_from=setting["negatives_from"],
        kappa=setting["kappa"],
        embed_hidden=setting["embed_hidden"],
    )
    cls = torch.optim.SGD if setting["optimizer"] == "sgd" else torch.optim.Adam
    optim = cls(fresh.parameters(), lr=setting["lr"], weight_decay=1e-5)
    for _ in range(steps):
        index = torch.randint(features.shape[0], (batch,))
        loss = fresh.loss(features[index], actions[index])["loss_s2"]
        optim.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(fresh.parameters(), 100.0)
        optim.step()
    return fresh


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("run", type=Path, help="a run directory of examples/dreamer_dmwm.py")
    parser.add_argument("--steps", type=int, default=1000, help="LINN updates per setting")
    parser.add_argument("--batch", type=int, default=16, help="slices per update")
    parser.add_argument("--length", type=int, default=50, help="slice length")
    parser.add_argument("--train-slices", type=int, default=512)
    parser.add_argument("--test-slices", type=int, default=256)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument(
        "--settings", nargs="+", choices=list(SETTINGS), default=list(SETTINGS), metavar="NAME"
    )
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    agent, *train = posterior_slices(
        args.run, args.train_slices, args.length, args.seed, episodes="train"
    )
    _, *test = posterior_slices(
        args.run, args.test_slices, args.length, args.seed + 1, episodes="test"
    )
    print(
        f"run {args.run}: {args.train_slices} training slices, {args.test_slices} held-out ones "
        f"(every {HELD_OUT_EVERY}rd episode) of {args.length}, depth {agent.linn.depth}"
    )
    header = (
        f"{'setting':<24} {'AUC batch':>9} {'AUC traj':>8} {'C true':>7} {'C wrong':>8} "
        f"{'sat.':>5} {'reg ex.':>8} {'s':>6}"
    )
    print(header)
    print("-" * len(header))
    rows = [("trained in the run", agent.linn, 0.0)]
    for name in args.settings:
        start = time.perf_counter()
        linn = train_linn(agent, *train, SETTINGS[name], args.steps, args.batch, args.seed)
        rows.append((name, linn, time.perf_counter() - start))
    for name, linn, seconds in rows:
        score = logic_discrimination(linn, *test, seed=args.seed)
        own = logic_discrimination(linn, *test, mismatch="trajectory", seed=args.seed)
        floor = float(torch.sigmoid(torch.tensor(-float(linn.kappa))))
        excess = regulariser_satisfaction(linn, *test)["mean"] - floor
        print(
            f"{name:<24} {score['auc']:9.3f} {own['auc']:8.3f} {score['true']:7.3f} "
            f"{score['mismatched']:8.3f} {score['saturated']:5.2f} {excess:8.3f} {seconds:6.0f}"
        )


if __name__ == "__main__":
    main()
