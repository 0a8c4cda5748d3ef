# @package _global_
# The default: state observations, sized for about 30-50 minutes on 2 CPU cores (see the README for
# the measured returns and wall times).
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
linn:
  depth: 10
feedback:
  imagination_starts: 256
actor_critic:
  # Table 3's 1e-4 saturates the actor at +1 within ~5 trained episodes at this update budget
  # (TorchRL's own Dreamer-v1 does the same); 3e-5 (DreamerV3's actor rate) does not.
  actor_lr: 3.0e-5
