"""Planners: DMWM-GD's gradient-based MPC."""

from torchrl_dmwm.planners.grad_mpc import GradMPCPlanner

__all__ = ["GradMPCPlanner"]
