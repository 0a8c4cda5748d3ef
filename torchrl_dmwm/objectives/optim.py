"""The optimisers of Algorithm 1, each on its own loss terms and parameters.

``DMWMLoss`` returns every term in one TensorDict; :class:`DMWMOptimizers` routes them:

- ``"model"``: System 1 (all world-model parameters), Adam lr 1e-3 eps 1e-4 (Table 3), on
  ``loss_model_*`` + ``loss_feedback_posterior``;
- ``"logic"``: LINN, SGD lr 1e-2 (DESIGN.md §2) or Adam lr 1e-3, on ``loss_logic`` +
  ``loss_logic_reg``;
- ``"transition"``: the prior MLPs and GRU, Adam, on ``loss_feedback_imagination``.

Gradients of every group are taken before any parameter moves (the transition parameters
belong to both the model and the transition group), then each group is clipped to
``grad_clip`` and stepped.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase

from torchrl_dmwm.objectives.dmwm import DMWMLoss

#: LINN optimiser class and default learning rate by name.
_LOGIC_OPTIMIZERS = {"sgd": (torch.optim.SGD, 1e-2), "adam": (torch.optim.Adam, 1e-3)}


class DMWMOptimizers:
    """Adam for System 1, SGD (or Adam) for LINN and Adam for the transition feedback (Alg. 1).

    Args:
        loss_module: the :class:`DMWMLoss` whose world model and LINN are optimised.

    Keyword Args:
        model_lr: System 1 learning rate (Table 3: 1e-3).
        model_eps: System 1 Adam epsilon (Table 3: 1e-4).
        logic_optimizer: ``"sgd"`` (the paper's) or ``"adam"`` for LINN. Measured on real
            posterior features (``benchmarks/linn_on_replay.py``), SGD at 1e-2 leaves LINN at
            chance discrimination after 1000 steps where Adam at 1e-3 learns.
        logic_lr: LINN learning rate; ``None`` is 1e-2 for SGD and 1e-3 for Adam.
        logic_weight_decay: LINN weight decay, the parameter part of Eq. 13 (β_ℓ2 = 1e-5).
            It is torch's coupled ``weight_decay`` (gradient ``β θ``, i.e. ``(β/2)‖θ‖²``, half
            of Eq. 13's ``β‖θ‖²``), added to the gradient before Adam's scaling as well.
        transition_lr: learning rate of the imagination feedback on the transition model.
        transition_eps: its Adam epsilon.
        grad_clip: gradient-norm clip of every group (Table 3: 100).

    Examples:
        >>> optim = DMWMOptimizers(loss_module)  # doctest: +SKIP
        >>> metrics = optim.step(loss_module(batch))  # doctest: +SKIP
    """

    def __init__(
        self,
        loss_module: DMWMLoss,
        *,
        model_lr: float = 1e-3,
        model_eps: float = 1e-4,
        logic_optimizer: str = "sgd",
        logic_lr: float | None = None,
        logic_weight_decay: float = 1e-5,
        transition_lr: float = 1e-3,
        transition_eps: float = 1e-4,
        grad_clip: float = 100.0,
    ):
        world_model, linn = loss_module.world_model, loss_module.linn
        self.params = {
            "model": [p for p in world_model.parameters() if p.requires_grad],
            "logic": [p for p in linn.parameters() if p.requires_grad],
            "transition": [p for p in world_model.transition_parameters() if p.requires_grad],
        }
        if logic_optimizer not in _LOGIC_OPTIMIZERS:
            raise ValueError(
                f"logic_optimizer must be one of {sorted(_LOGIC_OPTIMIZERS)}, got "
                f"{logic_optimizer!r}."
            )
        logic_class, default_lr = _LOGIC_OPTIMIZERS[logic_optimizer]
        self.optimizers = {
            "model": torch.optim.Adam(self.params["model"], lr=model_lr, eps=model_eps),
            "logic": logic_class(
                self.params["logic"],
                lr=default_lr if logic_lr is None else logic_lr,
                weight_decay=logic_weight_decay,
            ),
            "transition": torch.optim.Adam(
                self.params["transition"], lr=transition_lr, eps=transition_eps
            ),
        }
        if not 0 < grad_clip < float("inf"):
            raise ValueError(
                f"grad_clip must be a finite max norm > 0, got {grad_clip} (a norm <= 0 would "
                f"zero or flip every gradient)."
            )
        self.grad_clip = grad_clip

    @staticmethod
    def group_losses(losses: TensorDictBase) -> dict[str, torch.Tensor]:
        """Sum the loss terms of each group; groups without a term are left out."""
        names = [k for k in losses.keys() if isinstance(k, str) and k.startswith("loss_")]
        members = {
            "model": [
                n for n in names if n.startswith("loss_model_") or n == "loss_feedback_posterior"
            ],
            "logic": [n for n in names if n in ("loss_logic", "loss_logic_reg")],
            "transition": [n for n in names if n == "loss_feedback_imagination"],
        }
        return {
            group: sum(losses.get(n) for n in terms) for group, terms in members.items() if terms
        }

    def step(self, losses: TensorDictBase) -> dict[str, float]:
        """Backpropagate each group's loss into its parameters, clip, step, zero the grads.

        Returns:
            The gradient norm of each group before clipping.

        Raises:
            TypeError: ``losses`` is not a TensorDict of tensors.
            ValueError: no loss term carries a gradient (detached losses), or a group's loss
                does not reach its parameters (the losses of another :class:`DMWMLoss`).
            FloatingPointError: a group's gradient norm is not finite (nothing is stepped).
        """
        if not isinstance(losses, TensorDictBase):
            raise TypeError(
                f"DMWMOptimizers.step takes the TensorDict a DMWMLoss returns, got "
                f"{type(losses).__name__}."
            )
        grads = {}
        for group, loss in self.group_losses(losses).items():
            if not loss.requires_grad:
                continue
            grads[group] = torch.autograd.grad(
                loss, self.params[group], allow_unused=True, retain_graph=True
            )
            if all(grad is None for grad in grads[group]):
                raise ValueError(
                    f"DMWMOptimizers.step: the {group!r} loss does not depend on this "
                    f"optimiser's {group} parameters (losses of another DMWMLoss?)."
                )
        if not grads:
            raise ValueError(
                "DMWMOptimizers.step: no loss term requires grad (detached losses, or computed "
                "under torch.no_grad()): nothing to step."
            )
        total_norms = {
            group: torch.nn.utils.get_total_norm([g for g in group_grads if g is not None])
            for group, group_grads in grads.items()
        }
        if bad := [f"{g} ({float(n)})" for g, n in total_norms.items() if not n.isfinite()]:
            raise FloatingPointError(
                f"DMWMOptimizers.step: non-finite gradient norm of {', '.join(bad)}; no "
                f"parameter was moved (a finite loss whose gradient overflows, e.g. sqrt at 0)."
            )
        for group, group_grads in grads.items():
            params = self.params[group]
            for param, grad in zip(params, group_grads, strict=True):
                param.grad = grad
            torch.nn.utils.clip_grads_with_norm_(params, self.grad_clip, total_norms[group])
            self.optimizers[group].step()
            self.optimizers[group].zero_grad(set_to_none=True)
        return {group: float(norm) for group, norm in total_norms.items()}

    def state_dict(self) -> dict:
        """State of every optimiser, for checkpoints."""
        return {group: opt.state_dict() for group, opt in self.optimizers.items()}

    def load_state_dict(self, state_dict: dict) -> None:
        """Restore the optimisers from :meth:`state_dict`."""
        for group, opt in self.optimizers.items():
            opt.load_state_dict(state_dict[group])
