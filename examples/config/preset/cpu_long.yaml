# @package _global_
# The cpu preset with the paper's collect interval 100: 4600 gradient updates in 50k env steps
# instead of 1380 (about 3x the run time). On state cartpole-balance, seeds 0 and 1, it ended at
# a final eval of 930.8 ± 56.3 (dmwm_ac) and 623.3 ± 45.7 (dreamer), against 471.7 and 554.5
# with the cpu preset (README, docs/results/README.md).
defaults:
  - cpu

collect_interval: 100
