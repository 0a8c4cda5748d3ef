"""The training script's presets compose to the values they promise (no run)."""

import sys
from pathlib import Path

from hydra import compose, initialize_config_dir

EXAMPLES = Path(__file__).parent.parent / "examples"
sys.path.insert(0, str(EXAMPLES))

from dmwm_config import register_configs  # noqa: E402

register_configs()


def composed(*overrides):
    with initialize_config_dir(str(EXAMPLES / "config"), version_base=None):
        return compose("config", overrides=list(overrides))


def test_paper_preset_is_table_3():
    cfg = composed("preset=paper")
    general = {
        "obs": "pixels",
        "replay_size": 1_000_000,
        "batch_size": 50,
        "batch_length": 64,
        "seed_episodes": 5,
        "collect_interval": 100,
        "exploration_noise": 0.3,
        "imagination_horizon": 30,
        "grad_clip": 100.0,
    }
    assert {k: cfg[k] for k in general} == general
    wm, linn, ac = cfg.world_model, cfg.linn, cfg.actor_critic
    assert (wm.free_nats, wm.lr, wm.eps, wm.dyn_weight, wm.rep_weight) == (3.0, 1e-3, 1e-4, 1, 1)
    assert (linn.depth, linn.logic_dim, linn.weight_decay) == (30, 64, 1e-5)
    assert (linn.optimizer, linn.lr, linn.negatives) == ("sgd", 1e-2, 0)
    assert (ac.actor_lr, ac.value_lr, ac.eps, ac.gamma, ac.lmbda) == (1e-4, 1e-4, 1e-4, 0.99, 0.95)
    assert (ac.entropy_weight, ac.replay_value_weight) == (0.0, 0.0)
    assert (cfg.feedback.posterior, cfg.feedback.imagination) == (1.0, 1.0)
    planner = cfg.planner
    assert (planner.horizon, planner.candidates, planner.iterations) == (12, 1000, 40)
    assert (planner.optimizer, planner.keep_best, planner.value_bootstrap) == ("sgd", False, False)
    assert (composed().planner.optimizer, composed().planner.keep_best) == ("adam", True)


def test_cpu_preset_is_the_default_and_overrides_apply():
    cfg = composed()
    assert (cfg.obs, cfg.total_env_steps, cfg.collect_interval, cfg.linn.depth) == (
        "state",
        50_000,
        30,
        10,
    )
    assert composed("collect_interval=100", "preset=cpu").collect_interval == 100


def test_cpu_long_preset_is_the_cpu_preset_with_collect_interval_100():
    cpu, long = composed("preset=cpu"), composed("preset=cpu_long")
    assert long.collect_interval == 100 and cpu.collect_interval == 30
    long.collect_interval = 30
    assert long == cpu


def test_every_planner_entry_reaches_the_planner():
    from torchrl_dmwm import DMWMWorldModel
    from torchrl_dmwm.planners import GradMPCPlanner

    overrides = ["planner.horizon=4", "planner.candidates=7", "planner.iterations=3"]
    overrides += ["planner.init_std=0.2", "planner.optimizer=sgd", "planner.keep_best=false"]
    cfg = composed(
        "algo=dmwm_gd", "planner.value_bootstrap=false", "actor_critic.gamma=0.9", *overrides
    )
    world_model = DMWMWorldModel((5,), 1, belief_dim=8, state_dim=4, hidden_dim=8)
    planner = GradMPCPlanner.from_config(cfg.planner, world_model, gamma=cfg.actor_critic.gamma)
    got = (planner.planning_horizon, planner.num_candidates, planner.optim_steps, planner.init_std)
    assert got + (planner.optimizer, planner.keep_best) == (4, 7, 3, 0.2, "sgd", False)
    assert planner.gamma == 0.9 and planner.value is None
