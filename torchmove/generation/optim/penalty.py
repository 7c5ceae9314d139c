"""The joint-limit augmented Lagrangian (PHR) shared by both optimisers.

For trajectories q (A, M, J) of requests idx and the limit constraints g = (q − high, low − q) (feasible
where <= 0) the term is ``w/(2M) Σ [max(0, ν/w + g)² − (ν/w)²]`` over instants, joints and both sides,
with a per-request weight w (B,) and multipliers ν (B, M, J, 2). :class:`LimitPenalty` holds that
per-request state and gives the value (differentiable), the value with its closed-form gradient, its
exact Hessian in the normalised weights, and the multiplier / weight updates; when to update is each
optimiser's policy.
"""
from __future__ import annotations

import math

import torch

__all__ = ["LimitPenalty", "PENALTY_INIT", "PENALTY_GROWTH", "PENALTY_MAX"]

PENALTY_INIT = 1e4     # initial weight (objective per rad^2 per instant)
PENALTY_GROWTH = 10.0  # weight growth when a multiplier update did not shrink the violation 4x
PENALTY_MAX = 1e10


class LimitPenalty:
    """Per-request PHR state for the joint limits of ``problem`` (B requests)."""

    def __init__(self, problem, B: int, init: float = PENALTY_INIT):
        M, J = problem.base.shape
        dtype, device = problem.D.dtype, problem.D.device
        self.problem = problem
        self.w = torch.full((B,), float(init), dtype=dtype, device=device)
        self.nu = torch.zeros(B, M, J, 2, dtype=dtype, device=device)
        self.nu_any = torch.zeros(B, dtype=torch.bool, device=device)   # some multiplier is non-zero
        self.last_viol = torch.full((B,), math.inf, dtype=dtype, device=device)

    def value(self, q: torch.Tensor, idx: torch.Tensor, w: torch.Tensor, nu: torch.Tensor) -> torch.Tensor:
        """The term (A,) at q (A, M, J) with weights w (A,) and multipliers nu (A, M, J, 2) (autograd)."""
        g = self.problem.constraint(q, idx)
        ww = w[:, None, None, None]
        s = nu / ww
        return (ww / 2 * ((s + g).clamp(min=0) ** 2 - s ** 2)).sum((-3, -2, -1)) / q.shape[-2]

    def value_and_grad(self, q: torch.Tensor, idx: torch.Tensor, w: torch.Tensor, nu: torch.Tensor):
        """:meth:`value` (A,) and its gradient (A, M, J) w.r.t. q, in closed form."""
        lo, hi = self.problem.low[idx], self.problem.high[idx]
        M = q.shape[-2]
        ww = w[:, None, None]
        s = nu / ww[..., None]
        up = (s[..., 0] + q - hi[:, None]).clamp(min=0)
        dn = (s[..., 1] + lo[:, None] - q).clamp(min=0)
        val = (ww / 2 * (up ** 2 + dn ** 2 - (s ** 2).sum(-1))).sum((-2, -1)) / M
        return val, ww * (up - dn) / M

    def hessian(self, g: torch.Tensor, w: torch.Tensor, nu: torch.Tensor) -> torch.Tensor:
        """Exact Hessian (A, n, n) of the term w.r.t. u: (w/M) Σ_{active (t, j, side)} D_tj D_tjᵀ, for the
        constraint values g (A, M, J, 2) with weights w (A,) and multipliers nu (A, M, J, 2)."""
        D = self.problem.D                                                 # (M, J, p)
        M, J, p = D.shape
        A = g.shape[0]
        # a row without a violated limit or a multiplier has no active term (its Hessian is exactly 0);
        # callers pass the rows that have a penalty term, so no row selection here
        act = ((nu / w[:, None, None, None] + g) > 0).to(g.dtype).sum(-1)   # (A, M, J) active sides (0-2)
        DD = D[:, :, :, None] * D[:, :, None, :]
        Hj = (act[..., None, None] * DD).sum(1) * (w / M)[:, None, None, None]   # (A, J, p, p)
        jj = torch.arange(J, device=g.device)
        Hf = torch.zeros(A, J, p, J, p, dtype=g.dtype, device=g.device)
        Hf[:, jj, :, jj, :] = Hj.permute(1, 0, 2, 3)
        return Hf.reshape(A, J * p, J * p)

    def updated_multipliers(self, g: torch.Tensor, w: torch.Tensor, nu: torch.Tensor) -> torch.Tensor:
        """The PHR first-order multiplier update ``max(0, ν + w g)`` (A, M, J, 2)."""
        return (nu + w[:, None, None, None] * g).clamp(min=0)

    @staticmethod
    def grown(w: torch.Tensor, grow: torch.Tensor) -> torch.Tensor:
        """Weights (A,) grown ``PENALTY_GROWTH``-fold (at most ``PENALTY_MAX``) where ``grow``."""
        return torch.where(grow, (w * PENALTY_GROWTH).clamp(max=PENALTY_MAX), w)
