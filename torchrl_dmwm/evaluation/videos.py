"""Videos of a real episode next to the world model's imagination of it (issue 7, evaluation).

The imagination follows the open-loop protocol of
:func:`~torchrl_dmwm.evaluation.open_loop_error`: the posterior filters the first ``context``
real steps, then the prior *mean* is rolled forward with the episode's real actions and
decoded, so the right half of the video is what the model expects to see, given only the start
of the episode and the actions taken.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torch import Tensor

from torchrl_dmwm.evaluation.metrics import _eval_mode, filter_posterior
from torchrl_dmwm.modules.observation import postprocess_pixels
from torchrl_dmwm.modules.world_model import DMWMWorldModel

__all__ = ["imagination_video"]


@torch.no_grad()
def imagination_video(
    world_model: DMWMWorldModel, episode: TensorDictBase, *, context: int = 5
) -> Tensor:
    """Real frames (left) and the model's frames (right) of one pixel episode.

    Args:
        world_model: a pixel :class:`~torchrl_dmwm.modules.DMWMWorldModel`.
        episode: one real episode ``[T]`` (e.g. ``env.rollout(...)``) with ``"action"`` and
            ``("next", "pixels")`` as ``uint8 [T, 3, H, W]``.
        context: filtered steps, shown as the posterior's reconstructions, before the
            open-loop imagination starts (``1 <= context <= T``).

    Returns:
        ``uint8 [T, 3, H, 2 W]``: frame ``t`` shows ``("next", "pixels")[t]`` and the model's
        reconstruction (``t < context``) or open-loop prediction (``t >= context``) of it.
        Log it with a TorchRL logger's ``log_video(name, video[None], step)``.
    """
    if not world_model.from_pixels:
        raise ValueError("imagination_video needs a pixel world model (obs_key 'pixels').")
    if episode.ndim != 1:
        raise ValueError(f"imagination_video takes one [T] episode, got {episode.batch_size}.")
    steps = episode.shape[0]
    if not 1 <= context <= steps:
        raise ValueError(f"context must be in [1, T = {steps}], got {context}.")
    real = episode.get(("next", world_model.obs_key))
    with _eval_mode(world_model):
        post = filter_posterior(world_model, episode[:context].unsqueeze(0))
        state = post.get(("next", "state"))[0]
        belief = post.get(("next", "belief"))[0]
        frames = [world_model.decoder(state, belief)]  # [context, 3, H, W]
        state, belief = state[-1:], belief[-1:]
        action = episode.get("action")
        for t in range(context, steps):
            mean, _, _, belief = world_model.prior(state, belief, action[t : t + 1])
            state = mean
            frames.append(world_model.decoder(state, belief))
    imagined = postprocess_pixels(torch.cat(frames), world_model.bit_depth)
    return torch.cat([real.to(torch.uint8), imagined], dim=-1)
