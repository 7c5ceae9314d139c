"""The naturalness score as a differentiable loss (needs no Lightning)."""
from __future__ import annotations

import torch
from torch import nn

from ..errors import ParameterError, ShapeError

__all__ = ["NaturalnessLoss"]


class NaturalnessLoss(nn.Module):
    """``-log P(O(q) | HMM) / M`` for joint trajectories ``q`` (B, M, J) on ``robot``.

    Args:
        primitive: a :class:`torchmove.MovementPrimitive`.
        robot: the target :class:`torchmove.Robot` (default: the primitive's demonstrator).
        reduction: "mean" (a scalar), "sum", or "none" (per trajectory, (B,)).
    """

    def __init__(self, primitive, robot=None, reduction: str = "mean"):
        super().__init__()
        if reduction not in ("mean", "sum", "none"):
            raise ParameterError(f"reduction is {reduction!r}; expected 'mean', 'sum' or 'none'")
        if not (hasattr(primitive, "log_likelihood") and hasattr(primitive, "M")):
            raise ParameterError(f"primitive is {type(primitive).__name__}; expected a torchmove.MovementPrimitive")
        if robot is not None and not isinstance(robot, str) and not hasattr(robot, "task_features"):
            raise ParameterError(f"robot is {type(robot).__name__}; expected a torchmove.Robot, a bundled robot's "
                                 f"name or None (the primitive's demonstrator)")
        self.primitive = primitive
        self.robot = robot
        self.reduction = reduction

    def forward(self, q: torch.Tensor) -> torch.Tensor:
        """q (B, M, J) joint trajectories (rad) -> the loss (a scalar, or (B,) with reduction "none")."""
        if not torch.is_tensor(q):
            raise ShapeError(f"q is {type(q).__name__}; expected a (B, M, J) tensor of joint trajectories (rad)")
        if q.dim() >= 3 and q.shape[:-2].numel() == 0 and self.reduction != "none":
            raise ShapeError(f"q has shape {tuple(q.shape)}: an empty batch has no {self.reduction}; expected at "
                             f"least one trajectory (or reduction='none')")
        nll = -self.primitive.log_likelihood(q, self.robot) / q.shape[-2]
        if self.reduction == "mean":
            return nll.mean()
        if self.reduction == "sum":
            return nll.sum()
        return nll
