# @package _global_
# Table 3 of the paper (PlaNet / Dreamer-v1 configuration): pixels, B 50, L 64, H 30, alpha 30.
obs: pixels
total_env_steps: 1000000
seed_episodes: 5
collect_interval: 100
batch_size: 50
batch_length: 64
imagination_horizon: 30
exploration_noise: 0.3
replay_size: 1000000
eval_every: 10
eval_episodes: 10
checkpoint_every: 10
linn:
  depth: 30
