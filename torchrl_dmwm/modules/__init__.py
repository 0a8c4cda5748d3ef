"""Networks: RSSM-S1 world model, LINN-S2, actor / value, and the acting policy."""

from torchrl_dmwm.modules.actor_critic import TruncatedNormalParams, make_actor, make_value
from torchrl_dmwm.modules.logic import LINN
from torchrl_dmwm.modules.observation import (
    PixelDecoder,
    PixelEncoder,
    VectorDecoder,
    VectorEncoder,
    postprocess_pixels,
    preprocess_pixels,
)
from torchrl_dmwm.modules.policy import DMWMPolicy, make_policy
from torchrl_dmwm.modules.rssm import RSSMPosteriorRollout, RSSMPriorStep, prior_step
from torchrl_dmwm.modules.world_model import DMWMWorldModel

__all__ = [
    "DMWMPolicy",
    "DMWMWorldModel",
    "LINN",
    "PixelDecoder",
    "PixelEncoder",
    "RSSMPosteriorRollout",
    "RSSMPriorStep",
    "TruncatedNormalParams",
    "VectorDecoder",
    "VectorEncoder",
    "make_actor",
    "make_policy",
    "make_value",
    "postprocess_pixels",
    "preprocess_pixels",
    "prior_step",
]
