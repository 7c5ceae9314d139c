"""The demonstrations' weight distribution: a Gaussian prior over basis weights, its ProMP-style
conditioning on boundary values, and the maximum-a-posteriori generation objective.

Weights are flattened per request to ``w = weights.reshape(K)``, ``K = J (p + 1)`` (joint-major, the constant
offset last in each joint). The training demonstrations' weights ``W_n = basis.project(q_n)`` give

* ``mean = (1/N) sum_n W_n`` and the shrunk covariance
  ``cov = (1 - s) S + s diag(S) + eps I``, ``S = (1/N) sum_n (W_n - mean)(W_n - mean)^T``: with N ~ 10
  demonstrations and K ~ 20 weights ``S`` is singular; shrinkage ``s`` towards its diagonal plus
  ``eps`` (relative to the mean diagonal) makes it positive definite.

ProMP conditioning (:func:`conditioned_weights`): the Gaussian conditioned on the linear boundary rows
``A w = b`` (q(0) = q_start, q(1) = q_goal per joint): ``mean + cov A^T (A cov A^T)^-1 (b - A mean)``.

MAP objective (:func:`map_objective`), minimised per request by
``torchmove.generation.solve(..., objective_factory=map_objective(prior, weight))``::

    f(q) = -log p_HMM(features(q)) / M + weight * 0.5 (w(q) - mean)^T cov^-1 (w(q) - mean) / M

with ``w(q) = basis.project(q)`` (linear in q). The prior term's Hessian in the weights is the constant
``weight * cov^-1 / M``.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

import torch

from .errors import ParameterError, ShapeError, require_finite

__all__ = ["WeightPrior", "weight_prior", "conditioned_weights", "map_objective"]


@dataclass
class WeightPrior:
    """Gaussian over flattened basis weights: ``mean`` (K,), ``cov`` (K, K), ``precision`` = cov^-1,
    ``shape`` = (J, p + 1) of one request's weights."""

    mean: torch.Tensor
    cov: torch.Tensor
    precision: torch.Tensor
    shape: tuple

    def mahalanobis2(self, weights: torch.Tensor) -> torch.Tensor:
        """(...,) squared Mahalanobis distance of weights (..., J, p + 1) to the mean."""
        d = weights.reshape(*weights.shape[:-2], -1) - self.mean.to(weights.dtype)
        return torch.einsum("...k,kl,...l->...", d, self.precision.to(weights.dtype), d)


def weight_prior(basis: Any, q: Any, shrinkage: float = 0.2, eps: float = 1e-4) -> WeightPrior:
    """The demonstrations' weight distribution (see the module docstring).

    Args:
        basis: a :class:`torchmove.PCABasis`.
        q: (N, M, J) training trajectories at the basis's M instants (or Demonstrations), N >= 2.
        shrinkage: s in [0, 1], the weight of the diagonal in the shrunk covariance.
        eps: ridge added to the diagonal, relative to the mean diagonal of S (> 0).
    """
    if hasattr(q, "to_tensor") and not isinstance(q, torch.Tensor):
        q = q.to_tensor()
    q = torch.as_tensor(q, dtype=torch.float64)
    if q.dim() != 3 or q.shape[0] < 2:
        raise ShapeError(f"q has shape {tuple(q.shape)}; expected (N >= 2, M, J) training trajectories")
    if not 0.0 <= float(shrinkage) <= 1.0:
        raise ParameterError(f"shrinkage = {shrinkage}; expected a number in [0, 1]")
    if not float(eps) > 0:
        raise ParameterError(f"eps = {eps}; expected a positive ridge")
    w = basis.project(q.to(basis.dtype)).to(torch.float64)
    shape = tuple(w.shape[-2:])
    W = w.reshape(w.shape[0], -1)
    mean = W.mean(0)
    D = W - mean
    S = D.T @ D / W.shape[0]
    diag = torch.diag(torch.diag(S))
    scale = float(torch.diag(S).mean().clamp_min(1e-12))
    cov = (1 - shrinkage) * S + shrinkage * diag + eps * scale * torch.eye(S.shape[0], dtype=S.dtype)
    cov = 0.5 * (cov + cov.T)
    return WeightPrior(mean, cov, torch.linalg.inv(cov), shape)


def _boundary_rows(basis: Any) -> torch.Tensor:
    """(2, J, p + 1): the value of each weight's contribution to q_j(0) and q_j(1)."""
    ends = torch.tensor([0.0, 1.0], dtype=basis.dtype, device=basis.device)
    _, comp = basis.evaluate(ends)                                        # (2, J, p)
    one = torch.ones(2, basis.n_joints, 1, dtype=comp.dtype, device=comp.device)
    return torch.cat([comp, one], -1).to(torch.float64)


def _boundary_values(v: Any, name: str, J: int) -> torch.Tensor:
    """(B, J) float64 joint values from (B, J) or (J,) input, refused with ``name`` when malformed."""
    try:
        t = torch.as_tensor(v, dtype=torch.float64)
    except (TypeError, ValueError, RuntimeError) as exc:
        raise ShapeError(f"{name} could not be read as joint values ({exc}); expected (B, {J}) or ({J},) rad") from exc
    if t.dim() not in (1, 2) or t.shape[-1] != J:
        raise ShapeError(f"{name} has shape {tuple(t.shape)}; expected (B, {J}) or ({J},) joint values (rad)")
    require_finite(t, name)
    return t.reshape(-1, J)


def conditioned_weights(basis: Any, prior: WeightPrior, q_start: Any, q_goal: Any) -> torch.Tensor:
    """ProMP-style conditioned mean: weights (B, J, p + 1) of the prior conditioned on q(0) = q_start and
    q(1) = q_goal exactly (q_start, q_goal (B, J) or (J,), rad)."""
    qs, qg = (_boundary_values(v, n, basis.n_joints) for v, n in ((q_start, "q_start"), (q_goal, "q_goal")))
    if qs.shape[0] != qg.shape[0] and 1 not in (qs.shape[0], qg.shape[0]):
        raise ShapeError(f"q_start has {qs.shape[0]} requests but q_goal has {qg.shape[0]}; expected the same B")
    J, P = prior.shape
    rows = _boundary_rows(basis)                                          # (2, J, P)
    A = torch.zeros(2 * J, J * P, dtype=torch.float64)
    for e in range(2):
        for j in range(J):
            A[e * J + j, j * P:(j + 1) * P] = rows[e, j]
    mu, _ = basis.evaluate(torch.tensor([0.0, 1.0], dtype=basis.dtype, device=basis.device))
    mu = mu.to(torch.float64)                                             # (2, J)
    b = torch.cat([qs - mu[0], qg - mu[1]], -1)                           # (B, 2J)
    S = A @ prior.cov @ A.T
    gain = prior.cov @ A.T @ torch.linalg.pinv(S)                         # (K, 2J)
    w = prior.mean + (b - prior.mean @ A.T) @ gain.T
    return w.reshape(-1, J, P).to(basis.dtype)


def map_objective(prior: WeightPrior, weight: float = 1.0) -> Callable:
    """``objective_factory`` for ``torchmove.generation.solve``: the MAP objective of the module docstring,
    ``-LL(q) / M + weight * 0.5 * mahalanobis2(project(q)) / M`` per request (minimised)."""
    if not float(weight) >= 0:
        raise ParameterError(f"weight = {weight}; expected a number >= 0")

    def factory(primitive: Any, robot: Any) -> Callable:
        M = int(primitive.M)
        basis = primitive.basis

        def objective(q: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
            ll = primitive.log_likelihood(q, robot).to(q.dtype)
            w = basis.project(q)
            return (-ll + float(weight) * 0.5 * prior.mahalanobis2(w)) / M

        return objective

    return factory
