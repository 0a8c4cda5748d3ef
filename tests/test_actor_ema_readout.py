"""benchmarks/actor_ema_readout.py evaluates EMAs of the actor beside a run it leaves alone."""

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from benchmarks.actor_ema_readout import ActorEMAReadout, main
from tests.test_example import SCRIPT, TINY
from torchrl_dmwm import DMWMAgent

READOUT = Path(__file__).resolve().parent.parent / "benchmarks" / "actor_ema_readout.py"


def last_checkpoint(run_dir):
    return torch.load(run_dir / "checkpoints" / "last.pt", map_location="cpu", weights_only=False)


#: TINY with an evaluation after every episode and updates after them: the readout's evaluations
#: sit between training steps
CONFIG = [o for o in TINY if not o.startswith(("eval_every=", "max_updates="))]
CONFIG += ["eval_every=1", "max_updates=3"]


def run(tmp, script_args: list[str]) -> Path:
    """A tiny run in ``tmp/run``: the readout with ``script_args``, or the plain script."""
    run_dir = tmp / "run"
    args = [sys.executable, *script_args, f"hydra.run.dir={run_dir}", *CONFIG]
    subprocess.run(args, cwd=tmp, check=True, capture_output=True, timeout=240)
    return run_dir


@pytest.fixture(scope="module")
def readout_run(tmp_path_factory):
    return run(tmp_path_factory.mktemp("readout"), [str(READOUT), "--decays", "0.5", "0.9", "--"])


def test_the_run_trains_as_a_plain_run_does(readout_run, tmp_path):
    plain = run(tmp_path, [str(SCRIPT)])
    for name in ("loss_actor", "loss_value", "loss_model_reco", "episode_return"):
        csv = Path("logs") / "scalars" / "train" / f"{name}.csv"
        assert len((plain / csv).read_text().splitlines()) == 3, name
        assert (readout_run / csv).read_text() == (plain / csv).read_text(), name


def test_every_evaluation_holds_the_raw_and_every_ema_return(readout_run):
    rows = [json.loads(line) for line in (readout_run / "ema_evals.jsonl").read_text().splitlines()]
    history = json.loads((readout_run / "summary.json").read_text())["eval_history"]
    assert len(rows) == len(history)
    assert [row["raw"] for row in rows] == [e["return_mean"] for e in history]
    assert rows[-1]["updates_averaged"] == last_checkpoint(readout_run)["counters"]["updates"]
    assert all(torch.isfinite(torch.tensor([rows[-1]["0.5"], rows[-1]["0.9"]])))


def test_each_ema_is_saved_as_a_playable_copy_of_the_checkpoint(readout_run):
    last = last_checkpoint(readout_run)
    raw = DMWMAgent.from_checkpoint(last["agent"])
    for decay in ("0.5", "0.9"):
        copied = last_checkpoint(Path(f"{readout_run}_ema{decay}"))
        assert copied["counters"] == last["counters"]
        ema = DMWMAgent.from_checkpoint(copied["agent"])
        for part in ("world_model", "linn", "value"):
            pairs = zip(
                getattr(ema, part).parameters(), getattr(raw, part).parameters(), strict=True
            )
            for p, q in pairs:
                assert torch.equal(p, q), f"{part} differs in the ema{decay} copy"
        pairs = zip(ema.actor.parameters(), raw.actor.parameters(), strict=True)
        moved = [not torch.equal(p, q) for p, q in pairs]
        assert any(moved), f"the ema{decay} actor is the raw actor"


def test_bad_decays_and_resume_are_refused(tmp_path, monkeypatch):
    with pytest.raises(ValueError, match="decay"):
        ActorEMAReadout([0.9, 1.0], tmp_path)
    monkeypatch.setattr(sys, "argv", ["readout", "--", f"resume={tmp_path}"])
    with pytest.raises(ValueError, match="resume"):
        main()
