"""What both optimisers return, and their per-request best-iterate bookkeeping."""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch

__all__ = ["OptimiseOutput", "BestIterate"]


@dataclass
class OptimiseOutput:
    u: torch.Tensor            # (B, J, p) best iterate
    objective: torch.Tensor    # (B,) objective at u (without penalty)
    violation: torch.Tensor    # (B,) at u
    empty: torch.Tensor        # (B,) constraint set empty (some joint)
    converged: torch.Tensor    # (B,)
    steps: int
    request_steps: torch.Tensor
    history: list


class BestIterate:
    """Per request the best iterate seen so far: feasible ones (violation <= ``feas_tol``, finite
    objective) first, among them the lowest objective; while none is feasible, the least violation.

    Shared by both optimisers; ``u`` (B, J, p), ``objective`` and ``violation`` (B,) hold the result."""

    def __init__(self, u0: torch.Tensor, feas_tol: float):
        B = u0.shape[0]
        self.u = u0.clone()
        self.objective = torch.full((B,), math.inf, dtype=u0.dtype, device=u0.device)
        self.violation = torch.full((B,), math.inf, dtype=u0.dtype, device=u0.device)
        self.feasible = torch.zeros(B, dtype=torch.bool, device=u0.device)
        self.feas_tol = feas_tol

    def update(self, idx: torch.Tensor, u: torch.Tensor, obj: torch.Tensor, viol: torch.Tensor) -> None:
        """Offer the iterates u (A, J, p) with objective and violation (A,) of requests idx (A,)."""
        feas_now = (viol <= self.feas_tol) & torch.isfinite(obj)
        hf = self.feasible[idx]
        better = (feas_now & (~hf | (obj < self.objective[idx]))) | (~feas_now & ~hf & (viol < self.violation[idx]))
        # masked (no data-dependent row selection, so no host synchronisation)
        self.u[idx] = torch.where(better[:, None, None], u, self.u[idx])
        self.objective[idx] = torch.where(better, obj, self.objective[idx])
        self.violation[idx] = torch.where(better, viol, self.violation[idx])
        self.feasible[idx] = hf | (better & feas_now)
