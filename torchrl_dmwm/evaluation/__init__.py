"""Evaluation of trained DMWM / Dreamer agents: metrics, run evaluation, report and figures.

- :func:`collect_episodes`: real episodes of a policy, deterministic by default, ``[E, T]``.
- :func:`consistency_by_horizon`: the paper's logical consistency of imagined rollouts (Table 2).
- :func:`open_loop_error`: open-loop observation and reward error with the real actions.
- :func:`regulariser_satisfaction`, :func:`global_chain_diagnostic`: LINN's logic laws.
- :func:`logic_heatmap`: the data of the paper's Figure 3.
- :func:`logic_discrimination`: AUC of true vs mismatched next states (0.5: collapsed LINN).
- :func:`imagination_video`: a real pixel episode next to the model's open-loop imagination.
- :func:`evaluate_run`: all of the above for a training run directory, cached on disk.
- ``python -m torchrl_dmwm.evaluation.report RUN_DIR ... --out DIR``: markdown report and
  figures (:func:`~torchrl_dmwm.evaluation.report.build_report`; needs matplotlib).
"""

from torchrl_dmwm.evaluation.episodes import (
    MASK_KEY,
    collect_episodes,
    episode_returns,
    stack_episodes,
)
from torchrl_dmwm.evaluation.metrics import (
    DEFAULT_HORIZONS,
    consistency_by_horizon,
    consistency_per_episode,
    filter_posterior,
    global_chain_diagnostic,
    imagine,
    logic_discrimination,
    logic_heatmap,
    observation_target,
    open_loop_error,
    posterior_transitions,
    regulariser_satisfaction,
)
from torchrl_dmwm.evaluation.runs import (
    EVALUATION_FILE,
    HEATMAP_FILE,
    HELD_OUT_SEED_OFFSET,
    evaluate_run,
    find_runs,
    load_evaluation,
    load_run,
    run_fields,
)
from torchrl_dmwm.evaluation.videos import imagination_video

__all__ = [
    "DEFAULT_HORIZONS",
    "EVALUATION_FILE",
    "HEATMAP_FILE",
    "HELD_OUT_SEED_OFFSET",
    "MASK_KEY",
    "collect_episodes",
    "consistency_by_horizon",
    "consistency_per_episode",
    "episode_returns",
    "evaluate_run",
    "filter_posterior",
    "find_runs",
    "global_chain_diagnostic",
    "imagination_video",
    "imagine",
    "load_evaluation",
    "load_run",
    "logic_discrimination",
    "logic_heatmap",
    "observation_target",
    "open_loop_error",
    "posterior_transitions",
    "regulariser_satisfaction",
    "run_fields",
    "stack_episodes",
]
