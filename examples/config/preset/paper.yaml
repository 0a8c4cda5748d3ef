# @package _global_
# Table 3 of the paper (PlaNet / Dreamer-v1 configuration), every value spelled out: pixels,
# B 50, L 64, H 30, alpha 30, S 5, C 100, exploration noise 0.3, replay 1e6, grad clip 100.
obs: pixels
total_env_steps: 1000000
seed_episodes: 5
collect_interval: 100
batch_size: 50
batch_length: 64
imagination_horizon: 30
exploration_noise: 0.3
replay_size: 1000000
grad_clip: 100.0
eval_every: 10
eval_episodes: 10
checkpoint_every: 10
world_model:
  free_nats: 3.0
  dyn_weight: 1.0
  rep_weight: 1.0
  lr: 1.0e-3
  eps: 1.0e-4
linn:
  depth: 30
  logic_dim: 64
  weight_decay: 1.0e-5
  # The paper's SGD 1e-2 without negatives. On a run's posterior features LINN then collapsed to
  # IMPLY = T (AUC 0.48 after 500 steps, benchmarks/linn_on_replay.py); the schema's default,
  # Adam 1e-3 with 4 negatives (AUC 0.94), is the override to use instead:
  # `linn.optimizer=adam linn.lr=1e-3 linn.negatives=4` (this preset pins lr 1e-2).
  optimizer: sgd
  lr: 1.0e-2
  negatives: 0
actor_critic:
  gamma: 0.99
  lmbda: 0.95
  actor_lr: 1.0e-4
  value_lr: 1.0e-4
  eps: 1.0e-4
  entropy_weight: 0.0
  replay_value_weight: 0.0
feedback:
  posterior: 1.0
  imagination: 1.0
planner:
  horizon: 12
  candidates: 1000
  iterations: 40
  init_std: 0.3  # not given in the paper (candidates ~ N(mu_t, sigma_t^2))
  value_bootstrap: false  # Algorithm 2 scores the H imagined rewards only
  # Algorithm 2's plain gradient step; the schema's Adam steps with the best iterate kept
  # (`planner.optimizer=adam planner.keep_best=true`) plan better (README, benchmarks/plan_checkpoint.py).
  optimizer: sgd
  keep_best: false
