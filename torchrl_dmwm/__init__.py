"""torchrl_dmwm: the Dual-Mind World Model (DMWM, NeurIPS 2025) for TorchRL."""

__version__ = "0.1.0"
