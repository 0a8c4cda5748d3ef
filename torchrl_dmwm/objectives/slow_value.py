"""A slow copy of the value network for the λ-returns to bootstrap from: DreamerV2's target critic.

Not in the DMWM paper (Appendix B.1 bootstraps the λ-returns of Eq. 6 of Dreamer-v1 from the
value being trained). DreamerV2 bootstraps them from a target critic that trails the value; here
the copy is an exponential moving average of the value's weights (Polyak averaging,
``torch.optim.swa_utils.AveragedModel``), updated after every value step.
"""

from __future__ import annotations

from torch import nn
from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn


def make_slow_value(value: nn.Module, decay: float) -> AveragedModel:
    """An EMA of ``value``'s weights, out of every gradient, to pass where ``value`` bootstraps.

    Call ``slow.update_parameters(value)`` after each value step: the weights become
    ``decay * slow + (1 - decay) * value`` (the first call copies ``value``). Calling ``slow``
    runs the averaged copy of ``value`` (a TensorDict module: it writes the same entry), so it
    goes in as TorchRL's ``DreamerActorLoss(actor, slow, ...)`` value model, and as
    :func:`~torchrl_dmwm.objectives.replay_value_loss`'s ``bootstrap``.

    Args:
        value: the value network being trained.
        decay: the EMA's decay per update, in ``(0, 1)``; the copy lags about
            ``1 / (1 - decay)`` updates.

    Returns:
        The averaged copy, its parameters with ``requires_grad=False``.
    """
    if not 0 < decay < 1:
        raise ValueError(f"make_slow_value: decay={decay} must be in (0, 1).")
    slow = AveragedModel(value, multi_avg_fn=get_ema_multi_avg_fn(decay))
    return slow.requires_grad_(False)
