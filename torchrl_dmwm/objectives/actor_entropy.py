"""Entropy of the actor on imagined states: the regulariser DreamerV2/V3 add to Dreamer-v1.

Not in the DMWM paper (Appendix B.1 trains the Dreamer-v1 actor on the λ-return alone). At
small update budgets the tanh-Normal actor drifts to a bound and its gradient vanishes there
(``docs/results/README.md``); an entropy bonus keeps it off the bounds. TorchRL's
``DreamerActorLoss`` returns the imagined rollout detached, so the bonus re-evaluates the actor
on its imagined states.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.modules import ProbabilisticActor, TanhNormal


def imagined_actor_entropy(actor: ProbabilisticActor, imagined: TensorDictBase) -> torch.Tensor:
    """Entropy of ``π(· | s)`` at every imagined state: exact where known, else one sample.

    A distribution with a closed-form entropy (the truncated Normal of
    ``make_actor(distribution="trunc_normal")``) gives it exactly. The tanh-Normal has none: its
    action is re-sampled with the reparameterisation trick and scored on the pre-tanh value it
    came from (``TanhNormal.rsample_and_log_prob``), so the one-sample estimate ``-log π(a | s)``
    and its gradient stay finite when tanh saturates.

    Args:
        actor: an actor of :func:`~torchrl_dmwm.modules.make_actor`.
        imagined: the rollout ``DreamerActorLoss`` returns, ``[..., H]`` with the actor's
            ``in_keys``; gradients reach the actor's parameters only.

    Returns:
        The entropy (estimate) per imagined step, shape ``imagined.batch_size``.
    """
    missing = [key for key in actor.in_keys if key not in imagined.keys(True)]
    if missing:
        raise KeyError(f"imagined_actor_entropy: the rollout lacks the actor's inputs {missing}.")
    dist = actor.get_dist(imagined.select(*actor.in_keys).detach())
    if isinstance(dist, TanhNormal):
        _, log_prob = dist.rsample_and_log_prob()
        return -log_prob
    return dist.entropy()
