# @package _global_
# The cpu preset with the paper's collect interval 100: 4600 gradient updates in 50k env steps
# instead of 1380 (about 3x the run time). On state cartpole-balance at 50k, dmwm_ac runs of this
# algorithm ended between 581.5 and 987.2 (seeds 0-2; two runs of one seed 273 apart), dreamer
# at 577.6-693.3 (final evals); the cpu preset's final evals were 471.7 and 554.5 (README
# "Results", docs/results/README.md).
defaults:
  - cpu

collect_interval: 100
