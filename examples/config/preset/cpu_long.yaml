# @package _global_
# The cpu preset with the paper's collect interval 100: 4600 gradient updates in 50k env steps
# instead of 1380 (about 3x the run time). On state cartpole-balance, seeds 0 and 1, the final
# policies scored 983.5 ± 2.5 (dmwm_ac) and 628.6 ± 56.6 (dreamer) over 10 held-out episodes;
# final evals of 471.7 and 554.5 with the cpu preset (README "Results", docs/results/README.md).
defaults:
  - cpu

collect_interval: 100
