# @package _global_
# The cpu preset with the paper's collect interval 100: 4600 gradient updates in 50k env steps
# instead of 1380 (about 3x the run time). On state cartpole-balance at 50k (seeds 0-2, final
# evals, λ-returns) dmwm_ac ended at 638.8-837.1 (660.1-991.1 with linn.kappa=5), dreamer at
# 836.1-973.8; the cpu preset's runs at 529.6-638.1 (seeds 0 and 1; README "Results",
# docs/results/README.md).
defaults:
  - cpu

collect_interval: 100
