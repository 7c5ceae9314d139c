"""The naturalness score as a differentiable loss (needs no Lightning)."""
from __future__ import annotations

import torch
from torch import nn

from ..errors import ParameterError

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
        self.primitive = primitive
        self.robot = robot
        self.reduction = reduction

    def forward(self, q: torch.Tensor) -> torch.Tensor:
        nll = -self.primitive.log_likelihood(q, self.robot) / q.shape[-2]
        if self.reduction == "mean":
            return nll.mean()
        if self.reduction == "sum":
            return nll.sum()
        return nll
