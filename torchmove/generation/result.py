"""The result of a generation call, and the per-request checks that fill it."""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Optional

import torch

from .problem import boundary_tol, feasibility_tol

__all__ = ["GenerationResult", "assess", "merge_histories"]


@dataclass
class GenerationResult:
    """Result of :func:`generate` (B requests, M instants, J joints, p components).

    Attributes:
        q: (B, M, J) joint trajectories at the primitive's M instants (rad).
        weights: (B, J, p + 1) basis weights (p component weights, constant offset last).
        log_likelihood: (B,) HMM log-likelihood of the hand trajectory on the request's robot.
        boundary_error: (B,) max |q(0) − q_start|, |q(1) − q_goal| (rad).
        limit_violation: (B,) max over instants and joints of the joint-limit violation (rad; 0 inside).
        feasible: (B,) bool: boundary values inside the limits, box ∩ equalities non-empty, boundary
            error and limit violation within tolerance (1e-9 / 1e-4 rad in float64).
        converged: (B,) bool: feasible, and the optimiser met its convergence test (its stopping
            rule ended the request before the step cap).
        steps: number of optimiser iterations run (the most any request needed).
        history: per-iteration mean log-likelihood over the batch (frozen requests keep their last value)
            — or the mean objective for the baseline criteria.
        request_steps: (B,) iterations each request ran before it was frozen.
        objective: (B,) final objective value (−log_likelihood / M for :func:`generate`).
    """

    q: torch.Tensor
    weights: torch.Tensor
    log_likelihood: torch.Tensor
    boundary_error: torch.Tensor
    limit_violation: torch.Tensor
    feasible: torch.Tensor
    converged: torch.Tensor
    steps: int
    history: list = field(default_factory=list)
    request_steps: Optional[torch.Tensor] = None
    objective: Optional[torch.Tensor] = None

    def __len__(self) -> int:
        return int(self.q.shape[0])

    def to_numpy(self) -> dict:
        """A dict of numpy arrays (tensors) and plain Python values (steps, history)."""
        out = {}
        for k, v in self.__dict__.items():
            out[k] = v.detach().cpu().numpy() if torch.is_tensor(v) else v
        return out


def assess(log_likelihood, q: torch.Tensor, q_start: torch.Tensor, q_goal: torch.Tensor, low: torch.Tensor,
           high: torch.Tensor, empty: Optional[torch.Tensor] = None) -> dict:
    """Per-request checks of trajectories q (B, M, J) against the requests (start / goal (B, J), limits
    low / high (B, J)): ``log_likelihood`` (B,) (NaN -> -inf), ``boundary_error``, ``limit_violation`` (rad)
    and ``feasible`` (boundary values inside the limits, constraint set not ``empty``, boundary error and
    violation within tolerance, finite log-likelihood)."""
    dtype = q.dtype
    berr = torch.maximum((q[:, 0] - q_start).abs().amax(-1), (q[:, -1] - q_goal).abs().amax(-1))
    viol = torch.maximum((q - high[:, None]).clamp(min=0), (low[:, None] - q).clamp(min=0)).amax((-2, -1))
    inside = ((q_start >= low) & (q_start <= high) & (q_goal >= low) & (q_goal <= high)).all(-1)
    feas = inside & (berr <= boundary_tol(dtype)) & (viol <= feasibility_tol(dtype)) & torch.isfinite(log_likelihood)
    if empty is not None:
        feas = feas & ~empty
    return dict(log_likelihood=torch.nan_to_num(log_likelihood, nan=-math.inf), boundary_error=berr,
                limit_violation=viol, feasible=feas)


def merge_histories(histories: list, n_steps: int) -> list:
    """One history from per-group histories [(group size, history)]: the size-weighted mean per step (a
    finished group keeps its last value)."""
    if len(histories) == 1:
        return histories[0][1]
    hist = []
    total = sum(n for n, _ in histories)
    for s in range(n_steps):
        hist.append(sum(n * (h[min(s, len(h) - 1)] if h else 0.0) for n, h in histories) / total)
    return hist
