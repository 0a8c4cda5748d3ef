# @package _global_
# The default: state observations, 1380 gradient updates of ~0.95 s on 2 CPU cores (the README
# has the measured returns and wall times).
obs: state
total_env_steps: 50000
seed_episodes: 5
collect_interval: 30
batch_size: 16
batch_length: 50
imagination_horizon: 15
replay_size: 100000
eval_every: 5
eval_episodes: 3
checkpoint_every: 10
consistency_horizons: [10, 30, 50, 100]
world_model:
  # Not the paper's 3: with 5-dim state observations the KL sits at ~2.3 nats, under the clamp,
  # so the prior got no gradient and open-loop predictions drifted (docs/results/README.md).
  free_nats: 0.3
actor_critic:
  # Not in the paper (DreamerV2/V3): keeps the tanh actor off its bounds, where it had no
  # gradient left (benchmarks/imagined_vs_real.py).
  entropy_weight: 1.0
  # Not in the paper (DreamerV3's replay critic loss) and a faster value (paper: 1e-4): a value
  # trained on imagined states alone was arbitrary off them and locked the actor in; with both,
  # dreamer ends at 554.5 (balance) and 493.9 (swingup) at 50k env steps, mean of seeds 0 and 1,
  # against 298.2 / 191.3 before (docs/results/README.md).
  replay_value_weight: 0.3
  value_lr: 8.0e-4
linn:
  depth: 10
feedback:
  # Not the paper's (1, 1): on these state tasks the S2 -> S1 feedback cost return at every weight
  # tried, the imagination term most. Mean of the last five evals (30k-50k), seeds 0 and 1,
  # swingup / balance: weights (1, 1) 335 / 381, (0.1, 0.1) 348 / 457, (0.1, 0) 377 / 513;
  # dreamer (0, 0) 435 / 559 (docs/results/README.md).
  posterior: 0.1
  imagination: 0.0
  imagination_starts: 256
