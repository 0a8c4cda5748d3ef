"""Smoke runs of examples/dreamer_dmwm.py (TorchRL's sota-implementation style)."""

import importlib.util
import json
import math
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from omegaconf import OmegaConf
from tensordict import TensorDict

from torchrl_dmwm import DMWMAgent
from torchrl_dmwm.hardware import cpu_has_native_bf16
from torchrl_dmwm.modules.actor_critic import TruncatedNormalParams

SCRIPT = Path(__file__).parent.parent / "examples" / "dreamer_dmwm.py"
TINY = [
    "seed_episodes=1",
    "collect_interval=1",
    "max_updates=2",
    "total_env_steps=100000",
    "max_episode_steps=12",
    "batch_size=2",
    "batch_length=8",
    "imagination_horizon=4",
    "eval_every=2",
    "eval_episodes=1",
    "checkpoint_every=1",
    "consistency_horizons=[3,6]",
    "world_model.belief_dim=16",
    "world_model.hidden_dim=16",
    "world_model.state_dim=4",
    "world_model.embedding_dim=16",
    "linn.depth=2",
    "linn.logic_dim=8",
    "actor_critic.num_cells=16",
    "replay_size=1000",
    "progress=false",
    "logger=csv",
]


@pytest.fixture(scope="module")
def script():
    """The training script as a module (its functions, without running it)."""
    spec = importlib.util.spec_from_file_location("dreamer_dmwm", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def run(args, cwd):
    out = subprocess.run(
        [sys.executable, str(SCRIPT), *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


def run_failing(args, cwd) -> str:
    """Runs the script expecting it to refuse ``args``; returns its stderr."""
    out = subprocess.run(
        [sys.executable, str(SCRIPT), *args], cwd=cwd, capture_output=True, text=True, timeout=240
    )
    assert out.returncode != 0
    return out.stderr


def check_run_dir(run_dir: Path, algo: str):
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["algo"] == algo
    assert summary["updates"] == 2
    assert math.isfinite(summary["final_return"])
    assert all(math.isfinite(v) for v in summary["consistency_by_horizon"].values())
    assert set(summary["consistency_by_horizon"]) == {"3", "6"}
    ckpt = torch.load(run_dir / "checkpoints" / "last.pt", weights_only=False)
    assert ckpt["counters"]["updates"] == 2
    for tensor in ckpt["agent"]["state_dict"].values():
        assert torch.isfinite(tensor).all()
    scalars = run_dir / "logs" / "scalars"
    # train/actor_entropy: the cpu preset's entropy bonus (actor_critic.entropy_weight)
    logged = ["loss_model_reco", "loss_logic", "actor_entropy", "consistency_imagined"]
    for name in [*(f"train/{n}" for n in logged), "eval/return"]:
        lines = (scalars / f"{name}.csv").read_text().strip().splitlines()
        assert lines and all(math.isfinite(float(line.split(",")[-1])) for line in lines)
    assert (run_dir / "eval_return.png").stat().st_size > 0
    return summary, ckpt


@pytest.mark.parametrize("algo", ["dmwm_ac", "dreamer"])
def test_state_smoke_run_and_resume(tmp_path, algo, script):
    run_dir = tmp_path / "run"
    # the baseline run also covers DreamerV2's truncated-Normal actor option
    actor = ["actor_critic.distribution=trunc_normal"] if algo == "dreamer" else []
    # the imagination feedback on (the cpu preset has it off): algo=dreamer must still zero it
    feedback = ["feedback.imagination=0.5"]
    run([f"algo={algo}", f"hydra.run.dir={run_dir}", *TINY, *actor, *feedback], tmp_path)
    summary, ckpt = check_run_dir(run_dir, algo)
    scalars = run_dir / "logs" / "scalars" / "train"
    lines = (scalars / "loss_feedback_posterior.csv").read_text().splitlines()
    values = [float(line.split(",")[-1]) for line in lines]
    assert values and (all(v == 0 for v in values)) == (algo == "dreamer")
    imagination = scalars / "loss_feedback_imagination.csv"
    if algo == "dreamer":  # not computed at all
        assert not imagination.exists()
    else:
        values = [float(line.split(",")[-1]) for line in imagination.read_text().splitlines()]
        assert values and all(v > 0 for v in values)
    # the cpu preset's replay value loss (actor_critic.replay_value_weight=0.3)
    lines = (scalars / "loss_value_replay.csv").read_text().strip().splitlines()
    assert lines and all(math.isfinite(float(line.split(",")[-1])) for line in lines)
    distribution = ckpt["agent"]["init_kwargs"]["actor"]["distribution"]
    assert distribution == ("trunc_normal" if algo == "dreamer" else "tanh_normal")
    rebuilt = DMWMAgent.from_checkpoint(run_dir / "checkpoints" / "last.pt")
    assert isinstance(rebuilt.actor.module[0].module, TruncatedNormalParams) == (algo == "dreamer")
    # best.pt: the agent of the best evaluation, also kept in last.pt for a resume
    best_path = run_dir / "checkpoints" / "best.pt"
    best = torch.load(best_path, weights_only=False)
    returns = [e["return_mean"] for e in summary["eval_history"]]
    best_eval = summary["eval_history"][returns.index(max(returns))]
    assert best["eval"]["return_mean"] == summary["best_return"] == max(returns)
    assert best["eval"]["env_steps"] == best_eval["env_steps"]
    assert ckpt["best"]["eval"] == best["eval"] and "optimizers" not in best
    best_weights, last_weights = best["agent"]["state_dict"], ckpt["agent"]["state_dict"]
    same = all(torch.equal(best_weights[k], last_weights[k]) for k in last_weights)
    assert best_weights.keys() == last_weights.keys() and DMWMAgent.from_checkpoint(best_path)
    assert same == (best_eval["env_steps"] == summary["env_steps"])
    if algo == "dreamer":
        return
    # as if the run had been killed after an evaluation wrote best.pt, before its checkpoint
    later_best = dict(best, eval={**best["eval"], "env_steps": summary["env_steps"] + 10_000})
    torch.save(later_best, best_path)
    # as if the run had been killed after logging past its last checkpoint
    kl_log = scalars / "kl.csv"
    rows_before = len(kl_log.read_text().splitlines())
    with kl_log.open("a") as file:
        file.write(f"{summary['env_steps'] + 10_000},123.0\n")
    # ... and while TorchRL rewrote the replay buffer's metadata (last.pt keeps a copy)
    (run_dir / "replay" / "storage" / "storage_metadata.json").write_text('{"_len"')
    # ... by a version of the script without a config field added since (schema default on resume)
    ckpt_path = run_dir / "checkpoints" / "last.pt"
    old = torch.load(ckpt_path, weights_only=False)
    del old["config"]["actor_critic"]["logic_reward_shaping"]
    torch.save(old, ckpt_path)
    # a twin of the run whose checkpoint holds another torch RNG state (to see it restored)
    twin = tmp_path / "twin"
    shutil.copytree(run_dir, twin)
    twin_ckpt = torch.load(twin / "checkpoints" / "last.pt", weights_only=False)
    twin_ckpt["rng"]["torch"] = torch.Generator().manual_seed(123).get_state()
    torch.save(twin_ckpt, twin / "checkpoints" / "last.pt")
    # resume: one more iteration, counters continue, replay data reattached; the device may change
    run([f"resume={run_dir}", "max_updates=3", "progress=false", "device=cpu"], tmp_path)
    resumed = json.loads((run_dir / "summary.json").read_text())
    steps = [int(line.split(",")[0]) for line in kl_log.read_text().splitlines()]
    assert steps == sorted(steps) and len(steps) > rows_before  # no row of the discarded step
    aside = run_dir / "logs" / f"after_checkpoint_{summary['env_steps']}" / "scalars" / "train"
    assert (aside / "kl.csv").read_text() == f"{summary['env_steps'] + 10_000},123.0\n"
    assert resumed["updates"] == 3
    # a budget not passed again is the run's own (TINY's), not the preset's default
    after = torch.load(ckpt_path, weights_only=False)
    resumed_config = after["config"]
    # the networks and optimisers were reloaded, not rebuilt: Adam counts on from 2 to 3, and
    # one update moves System 1 by about its learning rate (1e-3), not a fresh init's distance
    optimizers = after["optimizers"]
    states = {name: optimizers[name]["state"] for name in ("actor", "value")}
    states |= {group: optimizers["model"][group]["state"] for group in optimizers["model"]}
    assert sorted(states) == ["actor", "logic", "model", "transition", "value"]
    for name, state in states.items():
        assert state and all(s["step"] == 3 for s in state.values()), name
    assert after["counters"]["wall_time_s"] > ckpt["counters"]["wall_time_s"]
    before_weights, after_weights = ckpt["agent"]["state_dict"], after["agent"]["state_dict"]
    moved = [
        (after_weights[k] - before_weights[k]).abs().max().item()
        for k in before_weights
        if k.startswith("world_model.") and before_weights[k].is_floating_point()
    ]
    assert 0 < max(moved) < 0.01
    assert resumed_config["total_env_steps"] == 100000 and resumed_config["max_updates"] == 3
    assert (ckpt["config"]["device"], resumed_config["device"]) == ("auto", "cpu")
    # Hydra's record of the resume is kept in the run, not in a new run dir under the cwd
    assert not (tmp_path / "runs").exists()
    assert len(list((run_dir / "resumes").glob("*/.hydra/overrides.yaml"))) == 1
    assert resumed["episodes"] == summary["episodes"] + 1
    assert resumed["env_steps"] > summary["env_steps"]
    assert resumed["replay_transitions"] == summary["replay_transitions"] + 12
    evals = len(summary["eval_history"])  # kept, and the resumed episode's eval added
    assert resumed["eval_history"][:evals] == summary["eval_history"]
    assert len(resumed["eval_history"]) == evals + 1
    # the later best.pt set aside, not lost; best.pt is again the best of the run's history
    aside_best = run_dir / "checkpoints" / f"best_after_checkpoint_{summary['env_steps']}.pt"
    assert torch.load(aside_best, weights_only=False)["eval"] == later_best["eval"]
    best = torch.load(best_path, weights_only=False)
    assert best["eval"]["return_mean"] == max(e["return_mean"] for e in resumed["eval_history"])
    assert best["eval"]["env_steps"] <= resumed["env_steps"]
    assert torch.load(ckpt_path, weights_only=False)["best"]["eval"] == best["eval"]
    # the resumed collector's trajectory ids (from 0 again) were shifted past the stored ones
    buffer = script.build_replay_buffer(OmegaConf.create(resumed_config), run_dir)
    buffer.loads(run_dir / "replay")
    ids = buffer.storage[: len(buffer)]["collector", "traj_ids"]
    assert ids[-12:].unique().numel() == 1 and ids[-12:].min() > ids[:-12].max()
    # the RNG states are the checkpoint's: the twin's other torch state samples other batches
    run([f"resume={twin}", "max_updates=3", "progress=false", "device=cpu"], tmp_path)
    reco = [
        (d / "logs" / "scalars" / "train" / "loss_model_reco.csv").read_text().splitlines()[-1]
        for d in (run_dir, twin)
    ]
    assert reco[0] != reco[1]


def test_bf16_smoke_run_warns_without_native_bf16(tmp_path):
    run_dir = tmp_path / "run"
    out = subprocess.run(
        [sys.executable, str(SCRIPT), f"hydra.run.dir={run_dir}", *TINY, "bf16=true"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    check_run_dir(run_dir, "dmwm_ac")
    warned = "this CPU has no bf16 instructions" in out.stderr
    assert warned == (not cpu_has_native_bf16())


def test_feedback_starts_after_start_env_steps(tmp_path):
    run_dir = tmp_path / "run"
    # seed episode of 12 x 8 = 96 env steps, one update; a second episode (192), one update
    args = [f"hydra.run.dir={run_dir}", *TINY, "feedback.imagination=0.5"]
    # on from the update at exactly 192 env steps on (>=), off at 96
    run([*args, "feedback.start_env_steps=192", "eval_every=100"], tmp_path)
    scalars = run_dir / "logs" / "scalars" / "train"
    for name in ("loss_feedback_posterior", "loss_feedback_imagination"):
        steps = {}
        for line in (scalars / f"{name}.csv").read_text().splitlines():
            step, value = line.split(",")
            steps[int(step)] = float(value)
        assert set(steps) <= {96, 192} and steps[192] > 0, name
        assert steps.get(96, 0.0) == 0, name
    # the logic loss (System 2's own) trains from the start
    assert len((scalars / "loss_logic.csv").read_text().splitlines()) == 2


def first_update(tmp_path, algo: str, override: str) -> dict:
    """The logged train scalars of a run's first update."""
    run_dir = tmp_path / f"{algo}_{override.replace('=', '_')}"
    run([f"algo={algo}", f"hydra.run.dir={run_dir}", *TINY, "max_updates=1", override], tmp_path)
    scalars = run_dir / "logs" / "scalars" / "train"
    return {p.stem: float(p.read_text().split(",")[-1]) for p in scalars.glob("*.csv")}


def test_imagination_sample_false_rolls_the_prior_mean(tmp_path):
    """Same seed and first batch: the model loss is equal, the imagined actor loss is not."""
    sampled = first_update(tmp_path, "dreamer", "actor_critic.imagination_sample=true")
    mean = first_update(tmp_path, "dreamer", "actor_critic.imagination_sample=false")
    assert sampled["loss_model_reco"] == mean["loss_model_reco"]
    assert math.isfinite(mean["loss_actor"]) and mean["loss_actor"] != sampled["loss_actor"]


def test_sample_posterior_false_collects_from_the_posterior_mean(tmp_path):
    """Same seed: the random seed episode is equal, the policy's episode after it is not."""
    returns = {}
    for sample in ("true", "false"):
        run_dir = tmp_path / f"sample_{sample}"
        args = [
            f"hydra.run.dir={run_dir}",
            *TINY,
            "exploration_noise=0",
            f"sample_posterior={sample}",
        ]
        run(["algo=dreamer", *args], tmp_path)
        lines = (run_dir / "logs" / "scalars" / "train" / "episode_return.csv").read_text()
        returns[sample] = [float(line.split(",")[-1]) for line in lines.split()]
        config = torch.load(run_dir / "checkpoints" / "last.pt", weights_only=False)["config"]
        assert config["sample_posterior"] == (sample == "true")
    assert len(returns["true"]) == len(returns["false"]) == 2
    assert returns["true"][0] == returns["false"][0]
    assert returns["true"][1] != returns["false"][1]


@pytest.mark.parametrize("algo", ["dmwm_ac", "dreamer"])
def test_logic_reward_shaping_changes_the_actor_loss_of_dmwm_ac_only(tmp_path, algo):
    plain = first_update(tmp_path, algo, "actor_critic.logic_reward_shaping=0")
    shaped = first_update(tmp_path, algo, "actor_critic.logic_reward_shaping=1")
    assert shaped["loss_model_reco"] == plain["loss_model_reco"]
    assert shaped["consistency_imagined"] == plain["consistency_imagined"]
    assert 0 < plain["consistency_imagined"] < 1
    # the shaped imagined reward r + ln C is lower (ln C < 0): a larger actor loss, -λ-return
    assert (shaped["loss_actor"] > plain["loss_actor"]) == (algo == "dmwm_ac")
    if algo == "dreamer":  # the baseline has no S2 feedback of any kind
        assert shaped["loss_actor"] == plain["loss_actor"]


def test_dmwm_gd_smoke_run(tmp_path):
    run_dir = tmp_path / "run"
    planner = ["planner.horizon=3", "planner.candidates=8", "planner.iterations=2"]
    paper_value = "actor_critic.replay_value_weight=0"  # the paper's value loss only
    run(["algo=dmwm_gd", f"hydra.run.dir={run_dir}", *TINY, *planner, paper_value], tmp_path)
    summary, ckpt = check_run_dir(run_dir, "dmwm_gd")
    assert ckpt["config"]["planner"]["candidates"] == 8
    scalars = run_dir / "logs" / "scalars" / "train"
    assert not (scalars / "loss_value_replay.csv").exists()
    # trained as DMWM-AC: the feedback is on and the actor (used by that feedback) learns
    for name in ("loss_feedback_posterior", "grad_norm_actor"):
        values = [float(line.split(",")[-1]) for line in (scalars / f"{name}.csv").open()]
        assert values and all(v > 0 for v in values), name


def test_dmwm_gd_refuses_a_value_trained_on_shaped_rewards(tmp_path):
    run_dir = tmp_path / "run"
    shaping = "actor_critic.logic_reward_shaping=0.1"
    stderr = run_failing(["algo=dmwm_gd", f"hydra.run.dir={run_dir}", *TINY, shaping], tmp_path)
    assert "the value would hold the shaping bonus that the planner's imagined" in stderr
    assert not (run_dir / "checkpoints").exists() and not (run_dir / "replay").exists()


def test_multi_async_collector_smoke_run(tmp_path):
    run_dir = tmp_path / "run"
    workers = ["collector=multi_async", "num_workers=2"]
    run(["algo=dreamer", f"hydra.run.dir={run_dir}", *TINY, *workers], tmp_path)
    summary, _ = check_run_dir(run_dir, "dreamer")
    assert summary["episodes"] == 2 and summary["replay_transitions"] == 2 * 12
    # seed= reproduces the workers' episodes (random actions: each worker's first episode is
    # a seed episode), in whichever order the workers deliver them
    again = tmp_path / "again"
    run(["algo=dreamer", f"hydra.run.dir={again}", *TINY, *workers], tmp_path)

    def episodes(path):
        actions = TensorDict.load_memmap(path / "replay" / "storage")["action"][: 2 * 12]
        return sorted(actions.reshape(2, -1).tolist())

    assert episodes(run_dir) == episodes(again)


def test_pretrain_updates_run_once_after_the_seed_episodes(tmp_path):
    run_dir = tmp_path / "run"
    tiny = [a for a in TINY if not a.startswith("max_updates")]
    args = ["algo=dreamer", f"hydra.run.dir={run_dir}", *tiny, "pretrain_updates=3"]
    # 2 episodes of 12 steps x action repeat 8: after the seed episode 1 + 3 updates, after the
    # second one 1 (the pretraining happens once)
    run([*args, "total_env_steps=192"], tmp_path)
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["episodes"] == 2 and summary["updates"] == (1 + 3) + 1


def test_a_fresh_run_into_a_run_dir_and_a_bad_resume_are_refused(tmp_path, script):
    run_dir = tmp_path / "run"
    run(["algo=dreamer", f"hydra.run.dir={run_dir}", *TINY], tmp_path)
    # the run's Hydra record is the call's: its overrides, the task config without hydra's
    hydra_record = run_dir / ".hydra"
    overrides = OmegaConf.load(hydra_record / "overrides.yaml")
    assert list(overrides) == ["algo=dreamer", *TINY]  # hydra.* ones are in hydra.yaml
    assert OmegaConf.load(hydra_record / "config.yaml").algo == "dreamer"
    hydra_yaml = OmegaConf.load(hydra_record / "hydra.yaml")
    assert hydra_yaml.hydra.runtime.output_dir == str(run_dir)
    kept = [run_dir / "config.yaml", run_dir / "summary.json", run_dir / "dreamer_dmwm.log"]
    written = {p: p.read_bytes() for p in [*kept, *hydra_record.iterdir()]}
    stderr = run_failing(["algo=dmwm_ac", f"hydra.run.dir={run_dir}", *TINY], tmp_path)
    assert f"{run_dir} already holds a run" in stderr
    assert f"continue it with resume={run_dir}" in stderr
    assert sorted(hydra_record.iterdir()) == sorted(p for p in written if p.parent == hydra_record)
    # the resume override may only extend the budgets
    stderr = run_failing([f"resume={run_dir}", "max_updates=3", "batch_size=4"], tmp_path)
    assert "resume: only total_env_steps, max_updates, progress, device can be" in stderr
    assert "batch_size=4" in stderr
    stderr = run_failing([f"resume={run_dir}", "max_updates=2"], tmp_path)
    assert "resume: the run is done (" in stderr and "2 updates" in stderr
    # a mistyped run dir, or the checkpoint file for the dir: refused before Hydra writes
    stderr = run_failing([f"resume={tmp_path / 'typo'}"], tmp_path)
    assert f"resume: no {tmp_path / 'typo' / 'checkpoints' / 'last.pt'}" in stderr
    assert not (tmp_path / "typo").exists()
    stderr = run_failing([f"resume={run_dir / 'checkpoints' / 'last.pt'}"], tmp_path)
    assert "(resume= takes the run dir, not the file)" in stderr
    # a resume while another process trains into the run (here: this one holds it) is refused
    # before the checkpoint is read: not judged done on a state the holder is about to replace
    with script.hold_run_dir(run_dir):
        for budget in ("max_updates=3", "max_updates=2"):
            stderr = run_failing([f"resume={run_dir}", budget], tmp_path)
            assert f"{run_dir} is in use by another process (pid {os.getpid()})" in stderr
            assert "the run is done" not in stderr
    assert all(p.read_bytes() == content for p, content in written.items())
    # a finished run whose checkpoints and replay were deleted is still a run
    cleared = tmp_path / "cleared"
    cleared.mkdir()
    (cleared / "summary.json").write_bytes(written[run_dir / "summary.json"])
    stderr = run_failing(["algo=dreamer", f"hydra.run.dir={cleared}", *TINY], tmp_path)
    assert f"{cleared} already holds a run (summary.json)" in stderr
    assert "it has no checkpoint to resume from (it stopped before its first one)" in stderr
    assert sorted(p.name for p in cleared.iterdir()) == ["dreamer_dmwm.log", "summary.json"]


def test_bad_budgets_and_horizons_are_refused_before_the_run_dir_is_claimed(tmp_path, script):
    refusals = {
        "consistency_horizons=[]": "consistency_horizons=[]: horizons must be positive ints",
        "max_updates=0": "max_updates=0: the budgets must be >= 1",
        "total_env_steps=-5": "total_env_steps=-5, max_updates=2: the budgets must be >= 1",
        "logger=wanbd": "logger must be one of csv, wandb, tensorboard, none, got 'wanbd'",
    }
    for bad, message in refusals.items():
        run_dir = tmp_path / bad.split("=")[0]
        args = [a for a in TINY if a.split("=")[0] != bad.split("=")[0]]
        stderr = run_failing(["algo=dreamer", f"hydra.run.dir={run_dir}", *args, bad], tmp_path)
        assert message in stderr, stderr[-2000:]
        assert not (run_dir / "checkpoints").exists()  # the corrected call may use the dir
    # two fresh runs into one dir: the second to claim it is refused
    script.claim_run_dir(tmp_path)
    with pytest.raises(FileExistsError, match="taken by another run started at the same time"):
        script.claim_run_dir(tmp_path)


def test_a_resume_from_a_checkpoint_that_is_not_the_runs_is_refused_untouched(tmp_path):
    run_dir = tmp_path / "run"
    run(["algo=dreamer", f"hydra.run.dir={run_dir}", *TINY], tmp_path)
    last = run_dir / "checkpoints" / "last.pt"
    kept = [run_dir / "config.yaml", last, *sorted((run_dir / "replay").rglob("*.*"))]
    written = {p: p.read_bytes() for p in kept}

    def refused(message: str) -> None:
        stderr = run_failing([f"resume={run_dir}", "max_updates=3"], tmp_path)
        assert message in stderr, stderr[-2000:]
        unchanged = [p for p in kept if p != last and p.exists()]
        assert unchanged and all(p.read_bytes() == written[p] for p in unchanged)

    # another run's replay: its metadata describes 7-dim observations, the memmaps hold 5
    state = torch.load(last, weights_only=False)
    meta = json.loads(state["replay_metadata"]["storage/next/meta.json"])
    meta["observation"]["shape"][-1] = 7
    other = {**state, "replay_metadata": {**state["replay_metadata"]}}
    other["replay_metadata"]["storage/next/meta.json"] = json.dumps(meta).encode()
    torch.save(other, last)
    refused("replay holds 'observation' of shape [1000, 7]")
    refused("the checkpoint is not this run's")
    # best.pt (an agent, no optimiser or replay state) in last.pt's place
    torch.save(torch.load(run_dir / "checkpoints" / "best.pt", weights_only=False), last)
    refused("has no optimizers, eval_history, rng: not a training checkpoint")
    last.write_bytes(written[last][:100])
    refused("last.pt is not a readable checkpoint")
    last.write_bytes(written[last])
    (run_dir / "replay").rename(tmp_path / "replay_aside")
    refused("has no replay/ directory")


def test_a_non_finite_actor_loss_stops_the_run(tmp_path):
    bad_weight = "actor_critic.entropy_weight=inf"
    stderr = run_failing(
        ["algo=dreamer", f"hydra.run.dir={tmp_path / 'run'}", *TINY, bad_weight], tmp_path
    )
    assert re.search(
        r"non-finite actor loss \((-?inf|nan)\); the run stops before the actor", stderr
    )


def test_unknown_algo_is_refused(tmp_path):
    stderr = run_failing(["algo=ppo", f"hydra.run.dir={tmp_path / 'run'}", *TINY], tmp_path)
    assert "algo must be one of dmwm_ac, dreamer, dmwm_gd, got 'ppo'" in stderr


@pytest.mark.pixels
def test_pixel_smoke_run(tmp_path):
    run_dir = tmp_path / "run"
    pixels = ["obs=pixels", "world_model.cnn_channels=4", "world_model.embedding_dim=128"]
    tiny = [a for a in TINY if not a.startswith("world_model.embedding_dim")]
    run([f"hydra.run.dir={run_dir}", *tiny, *pixels, "video=true"], tmp_path)
    check_run_dir(run_dir, "dmwm_ac")
    # the uint8 frames' replay passes the resume's check of the memmaps and is reattached
    resumed = run([f"resume={run_dir}", "max_updates=3"], tmp_path)
    assert resumed["updates"] == 3 and resumed["replay_transitions"] > 0
    video_dir = run_dir / "logs" / "videos" / "eval"
    if importlib.util.find_spec("torchcodec") is not None:  # the csv logger writes mp4 then
        videos = sorted(video_dir.glob("real_vs_imagined_*.mp4"))
        assert videos and videos[-1].stat().st_size > 0
        return
    videos = sorted(video_dir.glob("real_vs_imagined_*.pt"))
    assert videos, "video=true logs the real and imagined eval episode"
    video = torch.load(videos[-1])
    assert video.dtype == torch.uint8 and video.shape[0] == 1
    assert video.shape[2:] == (3, 64, 128)  # real | imagined, side by side


def test_video_needs_pixels(tmp_path):
    stderr = run_failing(["video=true", f"hydra.run.dir={tmp_path / 'run'}", *TINY], tmp_path)
    assert "video=true needs obs=pixels" in stderr


def test_replay_slices_stay_in_one_trajectory_of_interleaved_workers(tmp_path, script):
    # worker A's episode (id 0) is cut by worker B's batch (id 1): stored A, B, A
    cfg = OmegaConf.create({"replay_size": 100, "batch_length": 4, "batch_size": 16})
    buffer = script.build_replay_buffer(cfg, tmp_path)
    assert script.next_trajectory_id(buffer) == 0
    for ids, done_at_end in (([0] * 6, False), ([1] * 6, True), ([0] * 4, True)):
        done = torch.zeros(len(ids), 1, dtype=torch.bool)
        done[-1] = done_at_end
        batch = {("collector", "traj_ids"): torch.tensor(ids), ("next", "done"): done}
        buffer.extend(TensorDict(batch, [len(ids)]))
    for _ in range(20):
        ids = buffer.sample().reshape(16, 4)["collector", "traj_ids"]
        assert (ids == ids[:, :1]).all()  # never A's first part run on into B's episode
    assert script.next_trajectory_id(buffer) == 2


def test_device_auto_is_cuda_where_there_is_a_gpu_else_the_cpu(script):
    expected = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    assert script.resolve_device("auto") == expected
    assert script.resolve_device("cpu") == torch.device("cpu")
    with pytest.raises(ValueError, match="device='cuda:99' cannot be used here"):
        script.resolve_device("cuda:99")


def test_episode_length_of_a_gym_task_counts_agent_steps(script):
    pytest.importorskip("gymnasium")
    from torchrl_dmwm import make_env

    env = make_env("gym:Pendulum-v1", action_repeat=3)  # gymnasium's limit: 200 env steps
    assert script.episode_length(env, 3) == 67


def pendulum_and_configs(*overrides: list[str]):
    """Gym Pendulum and the script's config composed with each list of ``overrides``."""
    pytest.importorskip("gymnasium")
    from dmwm_config import register_configs
    from hydra import compose, initialize_config_dir

    from torchrl_dmwm import make_env

    register_configs()
    with initialize_config_dir(str(SCRIPT.parent / "config"), version_base=None):
        configs = [compose("config", overrides=o) for o in overrides]
    return make_env("gym:Pendulum-v1"), configs


def test_linn_entries_reach_the_agent(script):
    overrides = ["linn.kappa=5", "linn.input_swap=false", "linn.negatives_from=trajectory"]
    env, (default, changed) = pendulum_and_configs([], overrides)
    linn = script.build_agent(changed, env).linn
    assert (linn.kappa, linn.negatives_from) == (5.0, "trajectory")
    assert linn.and_op.deterministic and linn.or_op.deterministic
    linn = script.build_agent(default, env).linn
    assert (linn.kappa, linn.negatives_from, linn.and_op.deterministic) == (1.0, "batch", False)


def test_dmwm_gd_acts_with_the_configured_planner_and_dmwm_ac_with_the_actor(script):
    from torchrl_dmwm.planners import GradMPCPlanner

    planner_entries = ["planner.horizon=3", "planner.candidates=8", "planner.iterations=2"]
    env, (gd, ac) = pendulum_and_configs(["algo=dmwm_gd", *planner_entries], planner_entries)
    agent = script.build_agent(gd, env)
    planner = script.build_acting(gd, agent, env)
    assert isinstance(planner, GradMPCPlanner)
    assert (planner.planning_horizon, planner.num_candidates, planner.optim_steps) == (3, 8, 2)
    assert planner.gamma == gd.actor_critic.gamma and planner.value is not None
    assert planner.env.prior is agent.world_model.prior  # plans in the agent's world model
    assert script.build_acting(ac, agent, env) is agent.actor


def test_world_model_weights_and_the_feedback_reach_the_loss(script):
    weights = {"free_nats": 0.5, "dyn_weight": 0.5, "rep_weight": 0.1, "reco_weight": 4.0}
    weights["reward_weight"] = 2.0
    overrides = [f"world_model.{k}={v}" for k, v in weights.items()] + ["feedback.posterior=0.7"]
    env, (changed, dreamer) = pendulum_and_configs(overrides, [*overrides, "algo=dreamer"])
    loss = script.build_model_loss(changed, script.build_agent(changed, env))
    assert {k: getattr(loss, k) for k in weights} == weights
    assert loss.feedback_posterior_weight == 0.7
    loss = script.build_model_loss(dreamer, script.build_agent(dreamer, env))
    assert (loss.feedback_posterior_weight, loss.reco_weight) == (0.0, 4.0)


@pytest.mark.parametrize(
    "bad, message",
    [
        (["eval_every=0"], "eval_every=0: must be >= 1"),
        (["collect_interval=0", "checkpoint_every=-1"], "collect_interval=0, checkpoint_every=-1"),
        (["batch_length=13"], "batch_length=13 is longer than an episode (12 agent steps)"),
        (["replay_size=0"], "replay_size=0: must be >= 1"),
        (["grad_clip=0"], "grad_clip=0.0: must be a finite max norm > 0"),
        (["exploration_noise=-0.3"], "exploration_noise=-0.3: must be >= 0"),
        (["collector=async"], "collector must be one of sync, multi_async, got 'async'"),
        (["actor_critic.gamma=1.5"], "actor_critic.gamma=1.5, actor_critic.lmbda=0.95: need"),
        (["device=gpu0"], "device='gpu0' cannot be used here"),
        (["actor_critic.slow_value_decay=1"], "actor_critic.slow_value_decay=1.0: must be in"),
        pytest.param(
            ["device=cuda"],
            "device='cuda' cannot be used here",
            marks=pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA"),
        ),
    ],
)
def test_bad_counts_are_refused_before_anything_runs(tmp_path, bad, message):
    run_dir = tmp_path / "run"
    stderr = run_failing(["algo=dreamer", f"hydra.run.dir={run_dir}", *TINY, *bad], tmp_path)
    assert message in stderr
    assert not (run_dir / "checkpoints").exists() and not (run_dir / "replay").exists()


@pytest.mark.parametrize("logger", ["wandb", "tensorboard"])
def test_a_resumed_run_logs_on_into_the_same_wandb_run_or_tensorboard_dir(tmp_path, logger):
    pytest.importorskip(logger)
    run_dir = tmp_path / "run"
    run(["algo=dreamer", f"hydra.run.dir={run_dir}", *TINY, f"logger={logger}"], tmp_path)
    saved = torch.load(run_dir / "checkpoints" / "last.pt", weights_only=False)["logger"]
    run([f"resume={run_dir}", "max_updates=3", "progress=false"], tmp_path)
    resumed = torch.load(run_dir / "checkpoints" / "last.pt", weights_only=False)["logger"]
    if logger == "wandb":  # offline: one dir per process, both of the same run id
        assert resumed["local"]["id"] == saved["local"]["id"]
        runs = sorted((run_dir / "wandb").glob("offline-run-*"))
        assert len(runs) == 2 and all(r.name.endswith(saved["local"]["id"]) for r in runs)
    else:
        assert len(list((run_dir / "logs").glob("events.out.tfevents.*"))) == 2


@pytest.mark.parametrize("lmbda", [0.5, 0.95, 1.0])
def test_the_actor_loss_bootstraps_td_lambda_returns_along_the_horizon(script, lmbda):
    # TorchRL 0.15's DreamerActorLoss, left to its own time dim, returns r_t + γ v(s_t+1)
    gamma, horizon = 0.9, 4
    env, (cfg,) = pendulum_and_configs(
        [f"actor_critic.lmbda={lmbda}", f"actor_critic.gamma={gamma}"]
    )
    actor_loss, _ = script.build_actor_critic(cfg, script.build_agent(cfg, env), env)
    reward = torch.rand(3, horizon, 1)
    next_value = 10 * torch.rand(3, horizon, 1)  # v(s_t+1) for t = 0 .. H-1
    expected = torch.empty_like(reward)
    expected[:, -1] = reward[:, -1] + gamma * next_value[:, -1]
    for t in reversed(range(horizon - 1)):  # Dreamer-v1 eq. 6, recursively
        bootstrap = (1 - lmbda) * next_value[:, t] + lmbda * expected[:, t + 1]
        expected[:, t] = reward[:, t] + gamma * bootstrap
    torch.testing.assert_close(actor_loss.lambda_target(reward, next_value), expected)


def pendulum_agent_and_losses(script, overrides):
    """A default-config agent on gym Pendulum and the script's actor-critic losses."""
    env, (cfg,) = pendulum_and_configs(overrides)
    agent = script.build_agent(cfg, env)
    return cfg, agent, script.build_actor_critic(cfg, agent, env)


def posterior_batch(cfg, batch=2, length=5):
    """A replay batch as ``DMWMLoss`` leaves it: posterior states, rewards and done flags."""
    state_dim, belief_dim = cfg.world_model.state_dim, cfg.world_model.belief_dim
    return TensorDict(
        {
            "next": {
                "state": torch.randn(batch, length, state_dim),
                "belief": torch.randn(batch, length, belief_dim),
                "reward": torch.rand(batch, length, 1),
                "done": torch.zeros(batch, length, 1, dtype=torch.bool),
                "terminated": torch.zeros(batch, length, 1, dtype=torch.bool),
            }
        },
        [batch, length],
    )


@pytest.mark.parametrize("decay", [0.0, 0.9])
def test_the_lambda_returns_bootstrap_from_the_slow_value_that_trails_the_value(script, decay):
    torch.manual_seed(0)
    cfg, agent, losses = pendulum_agent_and_losses(
        script, [f"actor_critic.slow_value_decay={decay}"]
    )
    slow = script.slow_value_of(losses)
    assert (slow is None) == (decay == 0)
    assert losses[0].value_model is (agent.value if slow is None else slow)
    optimizers = script.build_actor_critic_optimizers(cfg, agent)
    batch = posterior_batch(cfg)
    values = []
    for _ in range(2):
        script.actor_critic_step(cfg, agent, losses, optimizers, batch, torch.device("cpu"))
        values.append([p.detach().clone() for p in agent.value.parameters()])
    if slow is not None:  # copied at the first step, averaged at the second
        assert int(slow.n_averaged) == 2
        for averaged, v1, v2 in zip(slow.module.parameters(), *values, strict=True):
            torch.testing.assert_close(averaged, decay * v1 + (1 - decay) * v2)
    starts = batch.get("next").select("state", "belief").reshape(-1)

    def lambda_target():
        torch.manual_seed(1)
        return losses[0](starts)[1]["lambda_target"]

    before = lambda_target()
    with torch.no_grad():
        agent.value.module[-1].bias.add_(100.0)  # only the value being trained moves
    moved = (lambda_target() - before).abs().min()
    assert moved == 0 if slow is not None else moved > 1.0


def test_the_actor_and_value_steps_minimise_their_losses_with_the_bonus_and_replay_terms(
    script, monkeypatch
):
    # loss_actor - w_H * sum_h H(pi) (mean over starts); loss_value + w_replay * H * replay
    torch.manual_seed(0)
    overrides = [
        "actor_critic.entropy_weight=0.2",
        "actor_critic.replay_value_weight=0.3",
        "actor_critic.slow_value_decay=0.9",
    ]
    cfg, agent, losses = pendulum_agent_and_losses(script, overrides)
    optimizers = script.build_actor_critic_optimizers(cfg, agent)
    stepped, replayed = {}, []
    step, replay = script.optimizer_step, script.replay_value_loss

    def optimizer_spy(loss, optimizer, module, grad_clip, name):
        stepped[name] = loss.item()
        return step(loss, optimizer, module, grad_clip, name)

    def replay_spy(*args, **kwargs):
        replayed.append(kwargs["bootstrap"])
        return replay(*args, **kwargs)

    monkeypatch.setattr(script, "optimizer_step", optimizer_spy)
    monkeypatch.setattr(script, "replay_value_loss", replay_spy)
    monkeypatch.setattr(
        script, "imagined_actor_entropy", lambda actor, rollout: torch.full(rollout.shape, 0.5)
    )
    metrics, _ = script.actor_critic_step(
        cfg, agent, losses, optimizers, posterior_batch(cfg), torch.device("cpu")
    )
    horizon = cfg.imagination_horizon
    expected_actor = metrics["train/loss_actor"] - 0.2 * 0.5 * horizon
    assert stepped["actor"] == pytest.approx(expected_actor, rel=1e-5)
    expected_value = (
        metrics["train/loss_value"] + 0.3 * horizon * metrics["train/loss_value_replay"]
    )
    assert stepped["value"] == pytest.approx(expected_value, rel=1e-5)
    assert replayed == [script.slow_value_of(losses)] and replayed[0] is not None


def test_the_slow_value_is_checkpointed_and_resumed(tmp_path):
    run_dir = tmp_path / "run"
    slow = ["actor_critic.slow_value_decay=0.9"]
    run(["algo=dreamer", f"hydra.run.dir={run_dir}", *TINY, *slow], tmp_path)
    ckpt_path = run_dir / "checkpoints" / "last.pt"
    ckpt = torch.load(ckpt_path, weights_only=False)
    assert int(ckpt["slow_value"]["n_averaged"]) == 2
    weights = ckpt["agent"]["state_dict"]
    slow_weights = {k: v for k, v in ckpt["slow_value"].items() if k.startswith("module.")}
    assert slow_weights and all(
        not torch.equal(v, weights[f"value.{k.removeprefix('module.')}"])
        for k, v in slow_weights.items()
    )
    run([f"resume={run_dir}", "max_updates=3", "progress=false"], tmp_path)
    after = torch.load(ckpt_path, weights_only=False)
    resumed = after["slow_value"]
    assert int(resumed["n_averaged"]) == 3  # it went on from the checkpoint's, not from a copy
    value = after["agent"]["state_dict"]
    for key, previous in slow_weights.items():  # the EMA of the checkpoint's slow weights
        expected = 0.9 * previous + 0.1 * value[f"value.{key.removeprefix('module.')}"]
        torch.testing.assert_close(resumed[key], expected)


def test_evaluation_scores_episodes_that_end_early_in_full(script):
    from torchrl_dmwm import make_env, make_policy
    from torchrl_dmwm.evaluation import collect_episodes, consistency_by_horizon, stack_episodes

    torch.manual_seed(0)
    env = make_env("cartpole-swingup", seed=1, action_repeat=8, max_episode_steps=12)
    sizes = dict(belief_dim=16, hidden_dim=16, state_dim=4, embedding_dim=16)
    agent = DMWMAgent.from_env(env, world_model=sizes, linn=dict(logic_dim=8, depth=3))
    policy = make_policy(agent.world_model, agent.actor, agent.action_spec, exploration_noise=0)
    full = collect_episodes(env, policy, 1)[0]
    episodes = [full, full[:4]]  # the second ended after 4 steps (a gym task's termination)

    class Replay:  # the eval env, giving back those episodes
        def __init__(self):
            self.left = list(episodes)

        def rollout(self, *args, **kwargs):
            return self.left.pop(0)

    cfg = OmegaConf.create({"eval_episodes": 2, "consistency_horizons": [3, 6]})
    metrics, _ = script.evaluate(cfg, agent, policy, Replay(), 12)
    expected = consistency_by_horizon(agent, stack_episodes(episodes), (3, 6))
    assert metrics["consistency"] == {str(h): mean for h, (mean, _) in expected.items()}
    returns = torch.stack([ep["next", "reward"].sum() for ep in episodes])
    assert metrics["return_mean"] == pytest.approx(returns.mean().item())


def test_resumes_of_one_checkpoint_set_each_later_best_aside(tmp_path, script):
    (tmp_path / "checkpoints").mkdir()
    best_path = tmp_path / "checkpoints" / "best.pt"
    at_checkpoint = {"eval": {"env_steps": 100, "return_mean": 1.0}}
    for later in (200, 300):  # each resumed run was killed after a better evaluation
        torch.save({"eval": {"env_steps": later, "return_mean": 2.0}}, best_path)
        script.restore_best_checkpoint(tmp_path, at_checkpoint, 100)
        assert torch.load(best_path, weights_only=False) == at_checkpoint
    asides = sorted((tmp_path / "checkpoints").glob("best_after_checkpoint_100*.pt"))
    steps = [torch.load(p, weights_only=False)["eval"]["env_steps"] for p in asides]
    assert [p.name for p in asides] == [
        "best_after_checkpoint_100.pt",
        "best_after_checkpoint_100_2.pt",
    ]
    assert steps == [200, 300]


def test_a_non_finite_actor_or_value_gradient_stops_before_the_step(script):
    module = torch.nn.Linear(3, 1)
    optimizer = torch.optim.Adam(module.parameters(), lr=0.1)
    before = [p.clone() for p in module.parameters()]
    weight = module.weight
    loss = (weight - weight.detach()).sqrt().sum()  # 0, with an infinite gradient
    with pytest.raises(FloatingPointError, match="non-finite actor gradient norm \\(inf\\)"):
        script.optimizer_step(loss, optimizer, module, 100.0, "actor")
    assert all(torch.equal(a, b) for a, b in zip(before, module.parameters(), strict=True))
    # a finite one is clipped to grad_clip and stepped: SGD at lr 1 moves the parameters by the
    # clipped gradient, of norm grad_clip, where the norm before the clip is returned
    sgd = torch.optim.SGD(module.parameters(), lr=1.0)
    loss = 1e3 * module(torch.ones(1, 3)).sum()  # gradient norm 1e3 * sqrt(3 + 1)
    assert script.optimizer_step(loss, sgd, module, 1.0, "actor") == pytest.approx(2e3)
    params = zip(before, module.parameters(), strict=True)
    moved = torch.cat([(a - b).flatten() for a, b in params])
    assert moved.norm().item() == pytest.approx(1.0, rel=1e-5)
